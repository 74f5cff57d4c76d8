"""The verdict of one experiment log: safety checks with tolerances that mean something, how
complete the log is, and the exit code of `simulate`, `run` and `report`.

A run is a clean result only when every check in `VERDICT_CHECKS` holds:

* ``lambda2_positive``: the true λ2 (Section II, the algebraic connectivity of the weighted
  graph of eq. II.2) stayed above `LAMBDA2_MIN` at every logged frame. The eigen-solver's
  round-off on a 6..20-robot Laplacian with weights ≤ 1 is ~1e-15, so a "λ2" of 1.9e-16 is a
  split graph, not a connected one.
* ``no_collision``: the closest pair stayed farther apart than r (Assumption 2).
* ``released``: every robot with a goal (and not pinned) was released to move. One that was
  not fails it when the log is long enough that it should have been (release.hold_s +
  `RELEASE_GRACE_S`), and leaves it unshown (None) in a shorter log.
* ``log_complete``: the log is not truncated, covers the experiment's duration (to
  `DURATION_TOLERANCE_S`) and every stream holds at least `COMPLETENESS_MIN` of what was
  expected: by the publishers' sequence numbers when the recorder accounted for them
  (agent/net/streams.py), else by frames after the start-up span (agent.report.completeness,
  the figure the summary, the page and health.png show too). A stream the config's robots owe
  and the recorder never heard holds 0 and fails it, named in `verdict.reasons`.

A check that cannot be computed (no fleet data at all) is ``None`` and fails the verdict too:
a log that cannot show the fleet was safe is not a clean result.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from fiedler.agent.report import numbers
from fiedler.agent.report.completeness import NEVER_HEARD, headline, rows_of

LAMBDA2_MIN = 1e-6
"""[-] smallest true λ2 that counts as connected (far above round-off, far below any λ2 the
paper's formations reach: 2.0 for the hexagon of configs/formation.yaml)."""
RELEASE_GRACE_S = 10.0
"""[s] after release.hold_s within which a robot should have been released (the estimator
settling on a loaded machine)."""

VERDICT_CHECKS = ("lambda2_positive", "no_collision", "released", "log_complete")

EXIT_OK = 0
EXIT_FAILED = 1


def lambda2_ok(lambda2_min: float | None) -> bool | None:
    """True λ2 > LAMBDA2_MIN (None: no λ2 was logged)."""
    if lambda2_min is None or not math.isfinite(lambda2_min):
        return None
    return bool(lambda2_min > LAMBDA2_MIN)


def released_check(log: Any, releases: dict[str, float | None]) -> bool | None:
    """Every robot with a goal (not pinned) released. A robot not released fails the check
    when the log is long enough to expect its release, and leaves it unshown (None, which
    fails the verdict too) when it is not: a run that ended before the hold moved nobody, and
    that is no clean result (issue 18)."""
    cfg = log.config
    movers = cfg.mover_ids
    if all(releases.get(str(rid)) is not None for rid in movers):
        return True  # every robot released (or nobody to release)
    return False if release_expected(log) else None


def release_expected(log: Any) -> bool:
    """The log is long enough that every robot should have been released."""
    return bool(log.t_end >= log.config.hold_s + RELEASE_GRACE_S)


def failure_reasons(log: Any, checks: dict[str, Any],
                    comp: dict[str, Any] | None = None) -> dict[str, str]:
    """Why a check that could not be shown was not, or failed for a reason no number of the
    terminal's shows (a stream never heard): what the terminal prints beside it."""
    out: dict[str, str] = {}
    if checks.get("released") is None:
        out["released"] = (f"the log ends at {log.t_end:.1f} s, before the release hold of "
                           f"{log.config.hold_s:g} s + {RELEASE_GRACE_S:g} s, and not "
                           "every robot was released")
    never = (comp or {}).get("never_heard") or []
    if checks.get("log_complete") is not True and never:
        out["log_complete"] = (f"never heard: {', '.join(never)} (owed by the config's robots; "
                               "no record of them arrived)")
    return out


def failed_checks(checks: dict[str, Any]) -> list[str]:
    """The verdict checks that are not True (False, or None: could not be shown)."""
    return [k for k in VERDICT_CHECKS if k in checks and checks[k] is not True]


def never_released(log: Any, releases: dict[str, float | None]) -> list[int]:
    """Ids of robots with a goal that were never released."""
    return [rid for rid in log.config.mover_ids if releases.get(str(rid)) is None]


def missing_sn_text(ranges: list[Any], most: int) -> str:
    """[[17, 17], [19, 23]] → "17, 19-23", the first `most` ranges and how many more."""
    shown = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in ranges[:most])
    more = len(ranges) - most
    return shown + (f" and {more} more ranges" if more > 0 else "")


def finite_min(a: np.ndarray) -> float | None:
    return float(np.nanmin(a)) if len(a) and np.isfinite(a).any() else None


def completeness_lines(comp: dict[str, Any] | None) -> list[str]:
    """What `run` and `report` print about the log's completeness: the headline the summary
    and the page open with, then every stream that lost anything."""
    if not comp:
        return []
    head = headline(comp)
    lines = [f"  {head}" if head else f"  log: {comp.get('method')}, no records"]
    for row in rows_of(comp):
        if row.get("note") == NEVER_HEARD:
            lines.append(f"    {row['topic']}: never heard (0 records of its publisher)")
            continue
        if row["missing"] or row["fraction"] < comp["threshold"]:
            held = f"    {row['topic']}: {row['recorded']}/{row['expected']} " \
                f"({numbers.percent(row['fraction'])})"
            if comp.get("basis") == "frames":
                lines.append(f"{held}, {row['missing']} frames without a record")
                continue
            sns = missing_sn_text(row.get("missing_sn", []), 8)
            lines.append(f"{held}, {row['recovered']} recovered, missing sn {sns or '-'}")
    if not comp.get("covers_duration", True):
        lines.append(f"  log ends at {comp['t_end_s']:.2f} s of a {comp['duration_s']:.2f} s "
                     "experiment (incomplete)")
    dmg = comp.get("damage")
    if dmg:
        lost = [r for r in dmg["lost"]]
        lines.append(f"  log damaged: {dmg['chunks_lost']} chunk(s) lost, "
                     f"{dmg['chunks_read']} read, {dmg['orphan_messages']} orphan messages")
        for r in lost[:10]:
            when = "" if r["t_start_s"] is None else \
                f", t {r['t_start_s']:.2f}-{r['t_end_s']:.2f} s"
            lines.append(f"    offset {r['offset']} ({r['length']} B): {r['reason']}{when}")
    if comp.get("truncated"):
        lines.append("  log truncated (no summary/footer): see `fiedler log repair`")
    return lines
