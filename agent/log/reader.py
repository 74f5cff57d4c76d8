"""The MCAP log reader: `read_log` and the series it returns (layout: agent/log/layout.py).

Reads a log written by `agent/log/writer.py` from the file alone, chunk by chunk, so a damaged
or truncated file yields everything that survived (docs/log_format.md, "Reading").
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from fiedler.agent.config import ExperimentConfig, parse_config
from fiedler.agent.log.layout import (
    COMPLETENESS_NAME,
    END_METADATA_NAME,
    METADATA_NAME,
    NS_PER_S,
    ROBOT_TOPIC,
    STATUS_TOPIC,
    TIME_ZERO_METADATA_NAME,
    gc_paused,
    quaternion_yaw,
)
from fiedler.agent.log.mcap_recover import scan

logger = logging.getLogger(__name__)



def _f(a: Iterable[Any]) -> np.ndarray:
    """Float array; None (null) becomes NaN."""
    return np.array([math.nan if v is None else float(v) for v in a], dtype=float)


@dataclass(frozen=True)
class PoseSeries:
    """Poses of one robot: t [s], x [m], y [m], theta [rad, (−π, π]] (world frame)."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray

    def __len__(self) -> int:
        return len(self.t)

    @property
    def xy(self) -> np.ndarray:
        """(n, 2) positions [m]."""
        return np.column_stack([self.x, self.y]) if len(self.t) else np.zeros((0, 2))


@dataclass(frozen=True)
class EstimatorSeries:
    """Estimator of one robot: t [s], state (n, 5) [y, z1, z2, w1, w2], λ̂2 [-], released."""

    t: np.ndarray
    state: np.ndarray
    lambda2_hat: np.ndarray
    released: np.ndarray

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True)
class CommandSeries:
    """Commands of one robot: t [s], v [m/s], omega [rad/s]."""

    t: np.ndarray
    v: np.ndarray
    omega: np.ndarray

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True)
class RobotLog:
    """Everything logged for one robot; series are empty when a channel is absent.

    `diagnostics` maps each field name to an array aligned with `diagnostics_t` [s]: float
    (NaN where null or missing) for numbers, bool when every value is a bool, (n, k) float for
    lists of numbers, object otherwise.
    """

    robot_id: int
    pose: PoseSeries
    true_pose: PoseSeries
    estimator: EstimatorSeries
    command: CommandSeries
    diagnostics_t: np.ndarray
    diagnostics: dict[str, np.ndarray]

    @property
    def best_pose(self) -> PoseSeries:
        """The simulated truth when logged, else the pose the agent used."""
        return self.true_pose if len(self.true_pose) else self.pose


@dataclass(frozen=True)
class FleetSeries:
    """Fleet ground truth: t [s], λ2 [-], det M [-], d_min [m], d_min_pair (n, 2) ids (-1: none)."""

    t: np.ndarray
    lambda2: np.ndarray
    det_m: np.ndarray
    d_min: np.ndarray
    d_min_pair: np.ndarray

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True)
class Event:
    """An `/events` message: t [s], kind, message, robot id (None: fleet-wide)."""

    t: float
    kind: str
    message: str
    robot_id: int | None


@dataclass(frozen=True)
class StatusRecord:
    """A `/processes/<process>/status` message: t [s], process name, the other fields."""

    t: float
    process: str
    fields: dict[str, Any]


@dataclass(frozen=True)
class LogData:
    """One experiment log as read from its MCAP file (times in seconds of experiment time)."""

    path: Path
    config: ExperimentConfig
    source: str
    fiedler_version: str
    metadata: dict[str, str]
    robots: dict[int, RobotLog]
    fleet: FleetSeries
    events: list[Event]
    statuses: list[StatusRecord]
    truncated: bool
    message_count: int
    topic_counts: dict[str, int] = field(default_factory=dict)
    completeness: dict[str, Any] | None = None
    """The recorder's stream accounting (None: in-process log, or a recorder that never
    closed the file)."""
    damage: dict[str, Any] | None = None
    """What a damaged file lost (agent/log/mcap_recover.py); None for an undamaged file."""

    def robot(self, robot_id: int) -> RobotLog:
        return self.robots[robot_id]

    @property
    def t_end(self) -> float:
        """[s] the latest log time of any message read (0 for an empty log)."""
        ends = [self.fleet.t[-1]] if len(self.fleet) else []
        for r in self.robots.values():
            for s in (r.pose, r.true_pose, r.estimator, r.command):
                if len(s):
                    ends.append(s.t[-1])
        return float(max(ends)) if ends else 0.0


class LogFormatError(ValueError):
    """The file is not a fiedler log (no readable `experiment` metadata record)."""


_Raw = tuple[int, int, bytes]  # log_time [ns], position in the file, JSON payload


def read_log(path: str | Path) -> LogData:
    """Read an experiment log written by `LogWriter`, from the MCAP file alone.

    Every chunk is read and CRC-checked on its own (agent/log/mcap_recover.py): a damaged chunk
    costs its own messages only (`damage` names it, with its time range), a damaged record
    length is skipped by the chunk index or a forward scan, and a file without a footer (a
    writer killed mid-run) yields every complete chunk, with `truncated=True`. Messages are
    returned in log-time order.

    Raises FileNotFoundError, LogFormatError (no `experiment` metadata) and ConfigError (the
    stored config does not validate).
    """
    p = Path(path)
    data = p.read_bytes()  # logs are tens of MB at most; one read makes both passes cheap
    with gc_paused():
        return _read(p, data)


def _read(p: Path, data: bytes) -> LogData:
    s = scan(data)
    metadata = {m.name: dict(m.metadata) for m in s.metadata}
    by_channel: dict[int, list[_Raw]] = {cid: [] for cid in s.channels}
    for i, m in enumerate(s.messages):
        by_channel[m.channel_id].append((m.log_time, i, m.data))
    topics: dict[str, list[_Raw]] = {}
    for cid, rows in by_channel.items():
        if rows:
            topics.setdefault(s.channels[cid].topic, []).extend(rows)
    for rows in topics.values():
        rows.sort()  # by time, ties in file order (positions are unique: data never compared)
    truncated = not s.footer
    if s.damaged or truncated:
        lost = [r for r in s.lost if r.reason.startswith("chunk")]
        logger.warning(
            "%s: %s; read %d messages from %d chunks, %d damaged chunks skipped%s", p,
            "damaged" if s.damaged else "truncated (no footer)", len(s.messages),
            s.chunks_read, len(lost), "".join(
                f"; lost {r.t_start_ns / 1e9:.2f}-{r.t_end_ns / 1e9:.2f} s"
                for r in lost[:5] if r.t_start_ns is not None and r.t_end_ns is not None))
    log = _assemble(p, metadata, topics, truncated)
    if s.damaged:
        log = dataclasses.replace(log, damage=s.damage())
    return log


def _loads(payload: bytes) -> Any:
    """json.loads(payload), by orjson (3× faster on these float-heavy messages); what orjson
    refuses and json accepts (NaN and Infinity literals) goes through json.loads. One
    difference stays (docs/decisions.md): an integer beyond 64 bits is read as a float."""
    try:
        return orjson.loads(payload)
    except orjson.JSONDecodeError:
        return json.loads(payload)


def _decode(rows: list[_Raw]) -> tuple[list[float], list[int], list[dict[str, Any]], int]:
    """(t [s], file positions, JSON objects, how many were not a JSON object) of a topic."""
    try:
        objs = [_loads(r[2]) for r in rows]
        if all(type(o) is dict for o in objs):
            return [r[0] / NS_PER_S for r in rows], [r[1] for r in rows], objs, 0
    except (json.JSONDecodeError, UnicodeDecodeError):
        pass
    t: list[float] = []
    at: list[int] = []
    good: list[dict[str, Any]] = []
    for ns, i, payload in rows:
        try:
            o = _loads(payload)
        except (json.JSONDecodeError, UnicodeDecodeError):
            continue
        if isinstance(o, dict):
            t.append(ns / NS_PER_S)
            at.append(i)
            good.append(o)
    return t, at, good, len(rows) - len(good)


def _pose_rows(t: list[float], msgs: list[dict[str, Any]]) -> PoseSeries:
    try:  # the shape LogWriter writes: one pass per field
        pose = [m["pose"] for m in msgs]
        pos = [p["position"] for p in pose]
        ori = [p["orientation"] for p in pose]
        x, y = _f(p["x"] for p in pos), _f(p["y"] for p in pos)
        q = [_f(o[k] for o in ori).tolist() for k in ("x", "y", "z", "w")]
    except (KeyError, TypeError, AttributeError):
        return _pose_series([(ti, *_pose_fields(m)) for ti, m in zip(t, msgs, strict=True)])
    # quaternion_yaw, one list per component
    theta = list(map(math.atan2, [2.0 * (w * z + a * b) for a, b, z, w in zip(*q, strict=True)],
                     [1.0 - 2.0 * (b * b + z * z) for _, b, z, _ in zip(*q, strict=True)]))
    return PoseSeries(t=_f(t), x=x, y=y, theta=np.array(theta, dtype=float))


def _pose_fields(msg: dict[str, Any]) -> tuple[Any, Any, float]:
    pose = msg.get("pose") or {}
    pos = pose.get("position") or {}
    return pos.get("x"), pos.get("y"), quaternion_yaw(pose.get("orientation") or {})


def _assemble(
    path: Path, metadata: dict[str, dict[str, str]], topics: dict[str, list[_Raw]],
    truncated: bool
) -> LogData:
    """LogData from each topic's messages (log-time order)."""
    exp, config = _experiment(path, metadata)
    poses: dict[tuple[int, str], PoseSeries] = {}
    est: dict[int, EstimatorSeries] = {}
    cmd: dict[int, CommandSeries] = {}
    diag: dict[int, tuple[np.ndarray, dict[str, np.ndarray]]] = {}
    fleet = _fleet_rows([], [])
    events: list[Event] = []
    statuses: list[tuple[float, int, StatusRecord]] = []
    counts = {topic: len(rows) for topic, rows in topics.items()}
    bad = 0
    ids: set[int] = set(config.robot_ids)

    for topic, rows in topics.items():
        if topic in ("/tf", "/scene", "/scene/graph"):
            continue
        t, at, msgs, n_bad = _decode(rows)
        bad += n_bad
        if not msgs:
            continue
        m = ROBOT_TOPIC.fullmatch(topic)
        if m:
            rid, kind = int(m.group(1)), m.group(2)
            ids.add(rid)
            if kind in ("pose", "true_pose"):
                poses[(rid, kind)] = _pose_rows(t, msgs)
            elif kind == "estimator":
                est[rid] = _estimator_rows(t, msgs)
            elif kind == "command":
                cmd[rid] = _command_rows(t, msgs)
            else:
                diag[rid] = (_f(t), _diag_arrays(msgs))
        elif topic == "/fleet/connectivity":
            fleet = _fleet_rows(t, msgs)
        elif topic == "/events":
            events.extend(_event_rows(t, msgs))
        elif sm := STATUS_TOPIC.fullmatch(topic):
            statuses.extend(_status_rows(t, at, msgs, sm.group(1)))
    if bad:
        logger.warning("%s: skipped %d undecodable messages", path, bad)
    statuses.sort(key=lambda r: (r[0], r[1]))  # across processes: time, then file order

    empty_pose = _pose_series([])
    robots = {
        rid: RobotLog(
            robot_id=rid,
            pose=poses.get((rid, "pose"), empty_pose),
            true_pose=poses.get((rid, "true_pose"), empty_pose),
            estimator=est.get(rid) or _estimator_series([]),
            command=cmd.get(rid) or CommandSeries(t=_f([]), v=_f([]), omega=_f([])),
            diagnostics_t=diag[rid][0] if rid in diag else _f([]),
            diagnostics=diag[rid][1] if rid in diag else _diag_arrays([]),
        )
        for rid in sorted(ids)
    }
    return LogData(
        path=path,
        config=config,
        source=exp.get("source", ""),
        fiedler_version=exp.get("fiedler_version", "unknown"),
        # The experiment record, plus the wall-clock records written later (distinct keys).
        metadata={
            **metadata.get(TIME_ZERO_METADATA_NAME, {}),
            **metadata.get(END_METADATA_NAME, {}),
            **exp,
        },
        robots=robots,
        fleet=fleet,
        events=events,
        statuses=[r[2] for r in statuses],
        truncated=truncated,
        message_count=sum(counts.values()),
        topic_counts=counts,
        completeness=_completeness_record(metadata),
    )


def _experiment(
    path: Path, metadata: Mapping[str, dict[str, str]]
) -> tuple[dict[str, str], ExperimentConfig]:
    """The `experiment` metadata record and the config stored in it."""
    exp = metadata.get(METADATA_NAME)
    if exp is None or "config" not in exp:
        raise LogFormatError(f"{path}: no '{METADATA_NAME}' metadata record with a config")
    try:
        config_data = json.loads(exp["config"])
    except json.JSONDecodeError as err:
        raise LogFormatError(f"{path}: experiment config is not JSON ({err})") from None
    return exp, parse_config(config_data, f"{path} (experiment metadata)")


def _estimator_rows(t: list[float], msgs: list[dict[str, Any]]) -> EstimatorSeries:
    state = np.array([[msg.get(k) for k in ("y", "z1", "z2", "w1", "w2")]
                      for msg in msgs], dtype=float).reshape(len(msgs), 5)
    return EstimatorSeries(
        t=_f(t), state=state, lambda2_hat=_f(msg.get("lambda2_hat") for msg in msgs),
        released=np.array([bool(msg.get("released")) for msg in msgs], dtype=bool))


def _command_rows(t: list[float], msgs: list[dict[str, Any]]) -> CommandSeries:
    return CommandSeries(t=_f(t), v=_f(msg.get("v") for msg in msgs),
                         omega=_f(msg.get("omega") for msg in msgs))


def _fleet_rows(t: list[float], msgs: list[dict[str, Any]]) -> FleetSeries:
    pairs = np.full((len(msgs), 2), -1, dtype=int)
    for i, msg in enumerate(msgs):
        pair = msg.get("d_min_pair")
        if isinstance(pair, list) and len(pair) == 2 and all(isinstance(v, int) for v in pair):
            pairs[i] = pair
    return FleetSeries(
        t=_f(t),
        lambda2=_f(msg.get("lambda2") for msg in msgs),
        det_m=_f(msg.get("det_m") for msg in msgs),
        d_min=_f(msg.get("d_min") for msg in msgs),
        d_min_pair=pairs,
    )


def _event_rows(t: list[float], msgs: list[dict[str, Any]]) -> list[Event]:
    """foxglove.Log with the extra fields kind and robot_id (fiedler.Event before)."""
    events = []
    for ti, msg in zip(t, msgs, strict=True):
        rid = msg.get("robot_id")
        events.append(Event(
            ti,
            str(msg.get("kind", msg.get("name", ""))),
            str(msg.get("message", "")),
            rid if isinstance(rid, int) and not isinstance(rid, bool) else None,
        ))
    return events


def _status_rows(
    t: list[float], at: list[int], msgs: list[dict[str, Any]], process: str
) -> list[tuple[float, int, StatusRecord]]:
    """(t, file position, record) of one process's status messages."""
    rows = []
    for ti, i, msg in zip(t, at, msgs, strict=True):
        fields = {k: v for k, v in msg.items() if k != "process"}
        rows.append((ti, i, StatusRecord(ti, str(msg.get("process", process)), fields)))
    return rows


def _completeness_record(metadata: Mapping[str, Mapping[str, str]]) -> dict[str, Any] | None:
    rec = metadata.get(COMPLETENESS_NAME)
    if rec is None or "json" not in rec:
        return None
    try:
        obj = json.loads(rec["json"])
    except json.JSONDecodeError:
        return None
    return obj if isinstance(obj, dict) else None


def _pose_series(rows: list[tuple[float, Any, Any, float]]) -> PoseSeries:
    return PoseSeries(
        t=_f(r[0] for r in rows),
        x=_f(r[1] for r in rows),
        y=_f(r[2] for r in rows),
        theta=_f(r[3] for r in rows),
    )


def _estimator_series(rows: list[tuple[float, list[Any], Any, bool]]) -> EstimatorSeries:
    state = np.array(
        [[math.nan if v is None else float(v) for v in r[1]] for r in rows], dtype=float
    )
    return EstimatorSeries(
        t=_f(r[0] for r in rows),
        state=state.reshape(len(rows), 5),
        lambda2_hat=_f(r[2] for r in rows),
        released=np.array([r[3] for r in rows], dtype=bool),
    )


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _uniform_column(values: list[Any]) -> np.ndarray | None:
    """The column `_diag_arrays` makes when every value has one plain type (all bools, all
    numbers, all equally long lists of numbers), found by numpy in one pass; else None."""
    if not values:
        return None
    first = type(values[0])
    if first not in (bool, int, float, list) or not all(type(v) is first for v in values):
        return None
    try:
        arr = np.array(values)
    except ValueError:  # lists of different lengths
        return None
    if first is bool:
        return arr
    if arr.dtype.kind not in "if" or arr.ndim != (2 if first is list else 1):
        return None  # e.g. lists holding null or bools
    return arr.astype(float)


def _diag_arrays(rows: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """Column arrays from diagnostics messages whose keys may vary (missing → NaN/None)."""
    keys: dict[str, None] = {}
    for row in rows:
        keys.update(dict.fromkeys(row))
    out: dict[str, np.ndarray] = {}
    for key in keys:
        values = [row.get(key) for row in rows]
        fast = _uniform_column(values)
        if fast is not None:
            out[key] = fast
            continue
        present = [v for v in values if v is not None]
        if present and len(present) == len(values) and all(isinstance(v, bool) for v in present):
            out[key] = np.array(values, dtype=bool)
        elif all(_is_number(v) or isinstance(v, bool) for v in present):
            out[key] = _f(values)
        elif all(
            isinstance(v, list) and all(x is None or _is_number(x) for x in v) for v in present
        ):
            width = max(len(v) for v in present)
            arr = np.full((len(values), width), math.nan)
            for i, v in enumerate(values):
                if v is not None:
                    arr[i, : len(v)] = [math.nan if x is None else float(x) for x in v]
            out[key] = arr
        else:
            out[key] = np.array(values, dtype=object)
    return out
