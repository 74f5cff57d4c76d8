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
  `DURATION_TOLERANCE_S`) and every recorded stream holds at least `COMPLETENESS_MIN` of what
  its publisher sent (by the publishers' sequence numbers, agent/net/streams.py).

A check that cannot be computed (no fleet data at all) is ``None`` and fails the verdict too:
a log that cannot show the fleet was safe is not a clean result.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

LAMBDA2_MIN = 1e-6
"""[-] smallest true λ2 that counts as connected (far above round-off, far below any λ2 the
paper's formations reach: 2.0 for the hexagon of configs/formation.yaml)."""
COMPLETENESS_MIN = 0.999
"""[-] fraction of every published stream the log must hold for a clean result."""
RELEASE_GRACE_S = 10.0
"""[s] after release.hold_s within which a robot should have been released (the estimator
settling on a loaded machine)."""
DURATION_TOLERANCE_S = 0.5
"""[s] a log may end this much before duration_s and still cover the experiment."""

VERDICT_CHECKS = ("lambda2_positive", "no_collision", "released", "log_complete")

EXIT_OK = 0
EXIT_FAILED = 1


def lambda2_ok(lambda2_min: float | None) -> bool | None:
    """True λ2 > LAMBDA2_MIN (None: no λ2 was logged)."""
    if lambda2_min is None or not math.isfinite(lambda2_min):
        return None
    return bool(lambda2_min > LAMBDA2_MIN)


def completeness(log: Any) -> dict[str, Any]:
    """How complete the log is: per channel and robot expected / recorded / recovered / missing.

    A `fiedler run` log carries the recorder's accounting by sequence numbers (the
    `completeness` metadata record); an in-process `fiedler simulate` log was written by the
    simulator itself, record by record, so nothing could be lost on the way.
    """
    cfg = log.config
    duration_ok = log.t_end >= cfg.duration_s - max(DURATION_TOLERANCE_S, 2 * cfg.dt)
    out: dict[str, Any] = {
        "threshold": COMPLETENESS_MIN,
        "duration_s": cfg.duration_s,
        "t_end_s": log.t_end,
        "covers_duration": bool(duration_ok),
        "truncated": bool(log.truncated),
        "damage": getattr(log, "damage", None),
    }
    rec = log.completeness
    if rec is None:
        in_process = log.source == "simulate"
        out.update(method="in-process writer" if in_process else "none (no recorder accounting)",
                   channels={}, streams_below_threshold=[], min_fraction=None,
                   accounted=in_process)
        out["complete"] = bool(duration_ok and not log.truncated and in_process
                               and out["damage"] is None)
        return out
    channels: dict[str, dict[str, Any]] = {}
    below: list[str] = []
    fractions: list[float] = []
    totals = {"expected": 0, "recorded": 0, "recovered": 0, "missing": 0}
    for key, s in (rec.get("streams") or {}).items():
        topic = s.get("topic")
        if topic is None:
            continue
        expected = int(s.get("expected") or 0)
        recorded = int(s.get("recorded") or 0)
        frac = 1.0 if expected <= 0 else min(1.0, recorded / expected)
        kind, who = _channel_of(topic)
        row = {
            "key": key, "topic": topic, "expected": expected, "recorded": recorded,
            "recovered": int(s.get("recovered") or 0), "missing": int(s.get("missing") or 0),
            "fraction": frac, "missing_sn": s.get("missing_sn") or [],
        }
        channels.setdefault(kind, {})[who] = row
        for k in totals:
            totals[k] += row[k]
        fractions.append(frac)
        if frac < COMPLETENESS_MIN:
            below.append(topic)
    out.update(method=rec.get("method", "sequence numbers"), channels=channels,
               totals=totals, streams_below_threshold=sorted(below),
               min_fraction=min(fractions) if fractions else None, accounted=True)
    out["complete"] = bool(duration_ok and not log.truncated and not below and fractions
                           and out["damage"] is None)
    return out


def _channel_of(topic: str) -> tuple[str, str]:
    """/robots/3/pose → ("pose", "3"); /processes/mocap/status → ("status", "mocap")."""
    parts = topic.strip("/").split("/")
    if len(parts) == 3 and parts[0] == "robots":
        return parts[2], parts[1]
    if len(parts) == 3 and parts[0] == "processes":
        return "status", parts[1]
    return topic, ""


def released_check(log: Any, releases: dict[str, float | None]) -> bool | None:
    """Every robot with a goal (not pinned) released. A robot not released fails the check
    when the log is long enough to expect its release, and leaves it unshown (None, which
    fails the verdict too) when it is not: a run that ended before the hold moved nobody, and
    that is no clean result (issue 18)."""
    cfg = log.config
    movers = [r.id for r in cfg.robots if r.goal is not None and not r.pinned]
    if all(releases.get(str(rid)) is not None for rid in movers):
        return True  # every robot released (or nobody to release)
    return False if release_expected(log) else None


def release_expected(log: Any) -> bool:
    """The log is long enough that every robot should have been released."""
    return bool(log.t_end >= log.config.hold_s + RELEASE_GRACE_S)


def failure_reasons(log: Any, checks: dict[str, Any]) -> dict[str, str]:
    """Why a check that could not be shown was not: what the terminal prints beside it."""
    out: dict[str, str] = {}
    if checks.get("released") is None:
        out["released"] = (f"the log ends at {log.t_end:.1f} s, before the release hold of "
                           f"{log.config.hold_s:g} s + {RELEASE_GRACE_S:g} s, and not "
                           "every robot was released")
    return out


def failed_checks(checks: dict[str, Any]) -> list[str]:
    """The verdict checks that are not True (False, or None: could not be shown)."""
    return [k for k in VERDICT_CHECKS if k in checks and checks[k] is not True]


def never_released(log: Any, releases: dict[str, float | None]) -> list[int]:
    """Ids of robots with a goal that were never released."""
    return [r.id for r in log.config.robots
            if r.goal is not None and not r.pinned and releases.get(str(r.id)) is None]


def finite_min(a: np.ndarray) -> float | None:
    return float(np.nanmin(a)) if len(a) and np.isfinite(a).any() else None


def completeness_lines(comp: dict[str, Any] | None) -> list[str]:
    """What `run` and `report` print about the log's completeness (agent/report/verdict.py)."""
    if not comp:
        return []
    lines = []
    tot = comp.get("totals")
    if tot:
        exp = max(int(tot["expected"]), 1)
        lines.append(f"  log: {tot['recorded']}/{tot['expected']} published records "
                     f"({100.0 * tot['recorded'] / exp:.2f} %), {tot['recovered']} recovered "
                     "(dropped on the way and re-fetched from the publisher's cache), "
                     f"{tot['missing']} missing; threshold {100 * comp['threshold']:.1f} % "
                     "per stream")
    else:
        lines.append(f"  log: {comp.get('method')}")
    rows = [row for per in (comp.get("channels") or {}).values() for row in per.values()]
    for row in sorted(rows, key=lambda r: r["topic"]):
        if row["missing"] or row["fraction"] < comp["threshold"]:
            sns = ", ".join(f"{a}" if a == b else f"{a}-{b}"
                            for a, b in row.get("missing_sn", [])[:8])
            lines.append(f"    {row['topic']}: {row['recorded']}/{row['expected']} "
                         f"({100 * row['fraction']:.2f} %), missing sn {sns or '-'}")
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
