"""How complete a log is, as one figure per stream that every place shows: the summary line, the
terminal, health.png, the page's table and the `log_complete` check (agent.report.verdict).

Two ways to count, by what the log can tell:

* sequence numbers, when the log carries the recorder's `completeness` record (`fiedler run`,
  `fiedler record`): per publisher, expected = its numbers from the first to the last the
  recorder received, so each stream counts from the moment its publisher started; a stream the
  config's fleet owes (agent.net.streams.expected_keys) of which nothing arrived is a row of
  its own, "never heard", held 0: numbers alone cannot see a publisher that never published;
* frames, for a log without one (`fiedler simulate` writes in-process; a recorder that never
  closed the file wrote none): per robot and channel, one record a frame (a run's states one
  every `state_every` frames) over the counted span, from the end of the start-up span to the
  log's last frame.

The start-up span is named either way: from the log's first record to the moment every channel
had published its first one. A process that had not started yet did not lose the frames before
it; counting them as missing made an older report say "worst channel holds 71.5 %" of a log its
recorder had seen whole (issue 18). Imports numpy only: the runtime loads it with the verdict.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from fiedler.agent.report import numbers

COMPLETENESS_MIN = 0.999
"""[-] fraction of every stream the log must hold for a clean result."""
DURATION_TOLERANCE_S = 0.5
"""[s] a log may end this much before duration_s and still cover the experiment."""
FRAME_CHANNELS = ("pose", "true_pose", "estimator", "command")
"""Per-robot channels counted by frames (diagnostics come at diag_hz, not every frame)."""
FLEET_TOPIC = "/fleet/connectivity"
NEVER_HEARD = "never heard"
"""A row's note: the run owed the stream (the config's fleet) and no record of it arrived."""


def frame_period(log: Any) -> float:
    """[s] between two logged frames: `simulate` logs every sim.log_every-th tick."""
    cfg = log.config
    return float(cfg.dt * (cfg.sim.log_every if log.source == "simulate" else 1))


def _series(log: Any) -> list[tuple[str, str, str, np.ndarray]]:
    """(kind, who, topic, times) of every frame-stamped series the log holds records of."""
    out = []
    for rid, r in sorted(log.robots.items()):
        for name in FRAME_CHANNELS:
            s = getattr(r, name)
            if len(s):
                out.append((name, str(rid), f"/robots/{rid}/{name}", s.t))
    if len(log.fleet):
        out.append(("connectivity", "fleet", FLEET_TOPIC, log.fleet.t))
    return out


def startup_span(log: Any) -> dict[str, Any]:
    """[s] from the first record of any channel to the first record of the last channel to
    publish, and which one that was (None without records)."""
    firsts = [(float(t[0]), topic) for _, _, topic, t in _series(log)]
    if not firsts:
        return {"t_start_s": None, "t_all_published_s": None, "duration_s": None, "last": None}
    t_start = min(f[0] for f in firsts)
    t_all, last = max(firsts)
    return {"t_start_s": t_start, "t_all_published_s": t_all, "duration_s": t_all - t_start,
            "last": last}


def _row(key: str, topic: str, who: str, expected: int, recorded: int, recovered: int = 0,
         missing: int | None = None, missing_sn: list[Any] | None = None,
         note: str | None = None) -> dict[str, Any]:
    """One stream's row; `note` NEVER_HEARD: a stream the run owed and that left no record,
    held 0 (its publisher's count is unknown, and 0/0 must not read as whole)."""
    return {
        "key": key, "topic": topic, "robot": who, "expected": expected, "recorded": recorded,
        "recovered": recovered,
        "missing": max(expected - recorded, 0) if missing is None else missing,
        "fraction": 0.0 if note == NEVER_HEARD else
        1.0 if expected <= 0 else min(1.0, recorded / expected),
        "missing_sn": missing_sn or [],
        "note": note,
    }


def _frame_rows(log: Any, span: tuple[float, float] | None) -> list[tuple[str, dict[str, Any]]]:
    """Frames expected and recorded per robot and channel over `span` (both ends included)."""
    if span is None:
        return []
    step = frame_period(log)
    n_frames = int(round((span[1] - span[0]) / step)) + 1
    # A run logs the states the agents sent: one every state_every frames.
    every = {"estimator": log.config.state_every if log.source != "simulate" else 1}
    logged = {kind for kind, _, _, _ in _series(log)}
    rows = []
    for rid in sorted(log.robots):
        for name in FRAME_CHANNELS:
            # A channel no robot has is not part of this writer's layout (no truth on
            # hardware, no commands in a pose-only log), not a loss.
            if name not in logged:
                continue
            t = getattr(log.robots[rid], name).t
            got = int(np.count_nonzero((t >= span[0] - step / 2) & (t <= span[1] + step / 2)))
            want = -(-n_frames // every.get(name, 1))
            rows.append((name, _row(f"/robots/{rid}/{name}", f"/robots/{rid}/{name}", str(rid),
                                    want, got)))
    if "connectivity" in logged:
        t = log.fleet.t
        got = int(np.count_nonzero((t >= span[0] - step / 2) & (t <= span[1] + step / 2)))
        rows.append(("connectivity", _row(FLEET_TOPIC, FLEET_TOPIC, "fleet", n_frames, got)))
    return rows


def _heard(s: dict[str, Any]) -> bool:
    """A record of the stream arrived (older recorders wrote no `heard`)."""
    heard = s.get("heard")
    if isinstance(heard, bool):
        return heard
    return int(s.get("recorded") or 0) + int(s.get("unsequenced") or 0) > 0


def owed_streams(log: Any, streams: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Never-heard rows of the streams the config's fleet owes (agent.net.streams.expected_keys)
    that the recorder's accounting lacks: a recorder older than that rule listed only what it
    heard, so an agent that never published left no trace in it. Empty when the record names
    no key (no fleet namespace to name the keys in) and for a record that has them all."""
    prefix = next((k.split("/")[:2] for k in streams if k.startswith("fiedler/")), None)
    fleet = prefix[1] if prefix and len(prefix) == 2 else log.config.runtime.fleet
    if not fleet:
        return {}
    # zenoh-free for everything else: only a recorder's log needs the key space
    from fiedler.agent.net import streams as net_streams
    from fiedler.agent.net import wire

    keys = wire.KeySpace(fleet)
    heard = {k for k, s in streams.items() if _heard(s)}
    joined = {e.message.rsplit(" ", 1)[0].replace(" ", "/", 1) for e in log.events
              if e.kind == "join" and e.message.endswith(" joined")}
    due = net_streams.expected_keys(keys, log.config.robot_ids, heard, joined)
    return {k: net_streams.never_heard_row(keys, k) for k in due if k not in streams}


def _sequence_rows(log: Any, rec: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """The recorder's accounting, one row per publisher's stream the log has a topic for, and
    one per owed stream it lacks."""
    streams = dict(rec.get("streams") or {})
    streams.update(owed_streams(log, streams))
    rows = []
    for key, s in streams.items():
        topic = s.get("topic")
        if topic is None:
            continue
        kind, who = channel_of(topic)
        rows.append((kind, _row(key, topic, who, int(s.get("expected") or 0),
                                int(s.get("recorded") or 0), int(s.get("recovered") or 0),
                                int(s.get("missing") or 0), s.get("missing_sn") or [],
                                None if _heard(s) else NEVER_HEARD)))
    return rows


def channel_of(topic: str) -> tuple[str, str]:
    """/robots/3/pose → ("pose", "3"); /processes/mocap/status → ("status", "mocap")."""
    parts = topic.strip("/").split("/")
    if len(parts) == 3 and parts[0] == "robots":
        return parts[2], parts[1]
    if len(parts) == 3 and parts[0] == "processes":
        return "status", parts[1]
    return topic, ""


def completeness(log: Any) -> dict[str, Any]:
    """How complete the log is: per channel and robot (or process) expected / recorded /
    recovered / missing and the fraction held, the start-up span, and whether it is complete
    (not truncated or damaged, covers the duration, every stream ≥ COMPLETENESS_MIN)."""
    cfg = log.config
    duration_ok = log.t_end >= cfg.duration_s - max(DURATION_TOLERANCE_S, 2 * cfg.dt)
    startup = startup_span(log)
    ends = [float(t[-1]) for _, _, _, t in _series(log)]
    span = (startup["t_all_published_s"], max(ends)) if ends else None
    rec = log.completeness
    in_process = log.source == "simulate"
    if rec is not None:
        basis, method, accounted = "sequence numbers", rec.get("method", "sequence numbers"), True
        rows = _sequence_rows(log, rec)
    else:
        basis, accounted = "frames", in_process
        method = "frames (in-process writer)" if in_process else \
            "frames (no recorder accounting)"
        rows = _frame_rows(log, span)
    rows.sort(key=lambda kr: _natural(kr[1]["topic"]))
    channels: dict[str, dict[str, Any]] = {}
    totals = {"expected": 0, "recorded": 0, "recovered": 0, "missing": 0}
    for kind, row in rows:
        channels.setdefault(kind, {})[row["robot"]] = row
        for k in totals:
            totals[k] += row[k]
    below = sorted(row["topic"] for _, row in rows if row["fraction"] < COMPLETENESS_MIN)
    never = [row["topic"] for _, row in rows if row["note"] == NEVER_HEARD]
    worst = min((row for _, row in rows), key=lambda r: r["fraction"], default=None)
    damage = getattr(log, "damage", None)
    return {
        "threshold": COMPLETENESS_MIN,
        "duration_s": cfg.duration_s,
        "t_end_s": log.t_end,
        "covers_duration": bool(duration_ok),
        "truncated": bool(log.truncated),
        "damage": damage,
        "method": method,
        "basis": basis,
        "frame_period_s": frame_period(log),
        "startup": startup,
        "counted_span_s": list(span) if span is not None and basis == "frames" else None,
        "channels": channels,
        "totals": totals,
        "streams_below_threshold": below,
        "never_heard": never,
        "min_fraction": worst["fraction"] if worst else None,
        "worst": worst["topic"] if worst else None,
        "accounted": accounted,
        "complete": bool(duration_ok and not log.truncated and accounted and rows and not below
                         and damage is None),
    }


def _natural(topic: str) -> tuple[Any, ...]:
    """/robots/2/… before /robots/10/…"""
    return tuple((0, int(p), "") if p.isdigit() else (1, 0, p) for p in topic.split("/"))


def rows_of(comp: dict[str, Any] | None) -> list[dict[str, Any]]:
    """Every stream's row, in topic order."""
    rows = [row for per in ((comp or {}).get("channels") or {}).values() for row in per.values()]
    return sorted(rows, key=lambda r: _natural(r["topic"]))


def basis_phrase(comp: dict[str, Any]) -> str:
    if comp.get("basis") == "sequence numbers":
        return "published records (by the publishers' sequence numbers)"
    span = comp.get("counted_span_s")
    where = f", {span[0]:.2f}–{span[1]:.2f} s" if span else ""
    return f"expected records (one a frame{where})"


def startup_phrase(comp: dict[str, Any]) -> str:
    """The start-up span: named, and said whether the count left it out."""
    s = comp.get("startup") or {}
    if s.get("duration_s") is None:
        return "no records"
    if s["duration_s"] < 0.5 * float(comp.get("frame_period_s") or 0.0) + 1e-9:
        return "no start-up (every channel from the first frame)"
    counted = "; not counted" if comp.get("basis") == "frames" else ""
    return (f"start-up {s['t_start_s']:.2f}–{s['t_all_published_s']:.2f} s (last to publish: "
            f"{s['last']}{counted})")


def headline(comp: dict[str, Any] | None) -> str | None:
    """The one sentence every place opens with: how much of what was expected the log holds,
    the worst stream, the start-up span and the verdict, from `completeness` alone."""
    if not comp or not comp.get("channels"):
        return None
    tot = comp["totals"]
    frac = tot["recorded"] / tot["expected"] if tot["expected"] else 1.0
    low = comp["min_fraction"]
    worst = f"every stream {numbers.percent(low)}" if low >= 1.0 else \
        f"worst {comp['worst']} {numbers.percent(low)}"
    # a stream never heard adds nothing to the totals, so the sentence must name it
    never = comp.get("never_heard") or []
    more = f" and {len(never) - 3} more" if len(never) > 3 else ""
    unheard = f"never heard: {', '.join(never[:3])}{more}; " if never else ""
    verdict = "complete" if comp.get("complete") else "NOT complete"
    return (f"log: {numbers.percent(min(frac, 1.0))} of {numbers.count(tot['expected'])} "
            f"{basis_phrase(comp)}; {worst} (threshold {numbers.percent(comp['threshold'])}); "
            f"{unheard}{startup_phrase(comp)}; {verdict}")
