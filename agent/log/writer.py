"""The MCAP log writer the simulator and the recorder use (layout: agent/log/layout.py).

Every method of `LogWriter` takes `t` in seconds of experiment time; the layout, units and
channels are documented field by field in docs/log_format.md.

`LogWriter` is not thread-safe: it is meant to be driven from one thread (the simulator loop, or
the recorder process, which serializes its calls). Chunks are compressed (ZSTD) and small, so a
writer killed mid-run leaves a file that `read_log` reads up to the last complete chunk.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import orjson
from fiedler.agent.config import ExperimentConfig
from fiedler.agent.core.graph import weight_matrix
from fiedler.agent.log.layout import (
    COMPLETENESS_NAME,
    END_METADATA_NAME,
    GRAPH_PERIOD_S,
    LOG_FORMAT_VERSION,
    LOG_LEVEL_INFO,
    LOG_LEVELS,
    METADATA_NAME,
    NS_PER_S,
    TIME_ZERO_METADATA_NAME,
    WORLD_FRAME,
    fiedler_version,
    gc_paused,
    json_schemas,
    provenance,
    wall_clock,
    yaw_quaternion,
)
from fiedler.agent.log.mcap_writer import COMPRESSIONS, ChunkedWriter
from fiedler.agent.net.plain_json import json_bytes, json_clean
from mcap.well_known import MessageEncoding, SchemaEncoding

logger = logging.getLogger(__name__)

DEFAULT_CHUNK_SIZE = 256 * 1024
"""[bytes, uncompressed] chunk size: at 100 Hz and six robots about 1 s of data per chunk, which
bounds what a killed writer loses."""

_GRAPH_PERIOD_NS = round(GRAPH_PERIOD_S * 1e9)
_SCENE_CIRCLE_POINTS = 32  # per circle: smooth enough on screen, small enough for the file

# --------------------------------------------------------------------------------------------
# JSON and time


def _num(x: float) -> str:
    """One JSON number as orjson writes it (the shortest text that reads back as the same
    float); non-finite → null."""
    return orjson.dumps(float(x)).decode()  # orjson writes NaN and ±inf as null


def _sin(a: float) -> float:
    """math.sin, NaN for a non-finite angle (math.sin(inf) raises): a bad heading is logged
    as null, never crashes the writer."""
    return math.sin(a) if a - a == 0.0 else math.nan


def _cos(a: float) -> float:
    return math.cos(a) if a - a == 0.0 else math.nan


def _fast_json(value: Any) -> str | None:
    """Compact JSON of a flat mapping of numbers, bools, strings, None and short numeric
    sequences, byte-identical to `_dumps`; None when the value needs the general path."""
    parts = []
    keys = _JSON_KEYS
    for k, v in value.items():
        key = keys.get(k)
        if key is None:
            if not isinstance(k, str):
                return None
            key = keys[k] = orjson.dumps(k).decode() + ":"
        if v is True:
            s = "true"
        elif v is False:
            s = "false"
        elif v is None:
            s = "null"
        elif type(v) is float or isinstance(v, np.floating):
            s = _num(v)
        elif type(v) is int:
            s = str(v)
        elif isinstance(v, tuple | list | np.ndarray) and all(
            type(e) is float or isinstance(e, np.floating) for e in v
        ):
            s = "[" + ",".join(_num(e) for e in v) + "]"
        else:
            return None
        parts.append(key + s)
    return "{" + ",".join(parts) + "}"


_JSON_KEYS: dict[str, str] = {}  # key → its JSON text and ":" (diagnostics field names)


_dumps = json_bytes  # the general path: any message, numbers as `_num` writes them


def seconds_to_ns(t: float) -> int:
    """Experiment time [s, t = 0 at frame 0] to MCAP log_time [integer ns]; rejects t < 0."""
    tf = float(t)
    if not math.isfinite(tf) or tf < 0.0:
        raise ValueError(f"experiment time must be finite and >= 0 s, got {t!r}")
    return round(tf * NS_PER_S)


def log_ns(t: float) -> int:
    """`seconds_to_ns`, refusing as the file would a time beyond MCAP's 64-bit log time."""
    ns = seconds_to_ns(t)
    if ns >= 1 << 64:
        raise OverflowError(f"experiment time {t!r} s is beyond a 64-bit log time")
    return ns


def _stamp(ns: int) -> dict[str, int]:
    sec, nsec = divmod(ns, NS_PER_S)
    return {"sec": sec, "nsec": nsec}


# --------------------------------------------------------------------------------------------
# The writer


def _texts(a: np.ndarray) -> list[str]:
    """Each entry of `a`, flattened, as `_dumps` writes it: floats as orjson (non-finite: null),
    integers in decimal, bools as true/false; a trailing axis of length 2 as [a,b]."""
    if a.ndim == 3:
        first, second = _texts(a[..., 0]), _texts(a[..., 1])
        return [f"[{x},{y}]" for x, y in zip(first, second, strict=True)]
    flat = a.ravel()
    if flat.dtype.kind == "b":
        return ["true" if b else "false" for b in flat.tolist()]
    if flat.dtype.kind in "iu":
        return list(map(str, flat.tolist()))
    if flat.size == 0:
        return []
    # One C call for the whole array (NaN and ±inf as null): a repr per float was a third
    # of the simulator's log path.
    text = orjson.dumps(np.ascontiguousarray(flat, dtype=np.float64),
                        option=orjson.OPT_SERIALIZE_NUMPY)
    return text[1:-1].decode().split(",")


# The fixed-shape messages, written as text (not through json_clean: this is the hottest path
# of the writer) by the per-robot methods and by `LogWriter.ticks` alike; same bytes as
# _dumps of the message. Fields: stamp, then x, y, and the yaw quaternion's z and w.
_STAMP = '{"sec":%d,"nsec":%d}'
_POSE = ('{"timestamp":%s,"frame_id":"' + WORLD_FRAME + '","pose":{"position":'
         '{"x":%s,"y":%s,"z":0.0},"orientation":{"x":0.0,"y":0.0,"z":%s,"w":%s}}}')
_TF = ('{"transforms":[{"timestamp":%s,"parent_frame_id":"' + WORLD_FRAME + '",'
       '"child_frame_id":"robot_%d","translation":{"x":%s,"y":%s,"z":0.0},'
       '"rotation":{"x":0.0,"y":0.0,"z":%s,"w":%s}}]}')
_ESTIMATOR = '{"y":%s,"z1":%s,"z2":%s,"w1":%s,"w2":%s,"lambda2_hat":%s,"released":%s}'
_COMMAND = '{"v":%s,"omega":%s}'
_FLEET = '{"lambda2":%s,"det_m":%s,"d_min":%s,"d_min_pair":%s}'


def _pose_texts(pose: np.ndarray) -> tuple[list[str], list[str], list[str], list[str]]:
    """x, y and the yaw quaternion's z, w of (T, N, 3) poses, flattened, as JSON texts."""
    half = (0.5 * pose[:, :, 2]).ravel().tolist()
    return (_texts(pose[:, :, 0]), _texts(pose[:, :, 1]),
            _texts(np.array(list(map(_sin, half)))), _texts(np.array(list(map(_cos, half)))))


@dataclass(frozen=True)
class TickBlock:
    """T consecutive logged ticks of a fleet of N robots, for `LogWriter.ticks`."""

    t: np.ndarray  # (T,) experiment time [s]
    ids: Sequence[int]  # (N,) robot ids
    pose: np.ndarray  # (T, N, 3) the pose each agent used (mocap) [m, m, rad]
    true_pose: np.ndarray  # (T, N, 3) the simulated true pose
    est: np.ndarray  # (T, N, 5) estimator state [y, z1, z2, w1, w2]
    lambda2_hat: np.ndarray  # (T, N)
    released: np.ndarray  # (T, N) bool
    v: np.ndarray  # (T, N) [m/s] command after saturation
    omega: np.ndarray  # (T, N) [rad/s]
    diagnostics: Mapping[str, np.ndarray]  # field → (T, N) or (T, N, 2), in message order
    lambda2: np.ndarray  # (T,) true λ2 of the fleet
    det_m: np.ndarray  # (T,)
    d_min: np.ndarray  # (T,) [m]
    d_min_pair: np.ndarray  # (T, 2) robot ids of the closest pair (−1: none)


class LogWriter:
    """Write one experiment to an MCAP file (layout: docs/log_format.md).

    `LogWriter(path, config, source="simulate")` creates (truncates) `path`, writes the header,
    the `experiment` metadata record, every schema and the `/scene` message at t = 0. Each method
    takes `t` [s] of experiment time (t = 0 at frame 0, must be ≥ 0); log_time = publish_time =
    round(t · 1e9) ns. Use as a context manager or call `close()` (idempotent), which writes the
    summary and footer. Not thread-safe: call from one thread.
    """

    def __init__(
        self,
        path: str | Path,
        config: ExperimentConfig,
        *,
        source: str,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
        live: Any = None,
    ) -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be zstd, lz4 or none, got {compression!r}")
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be > 0 bytes, got {chunk_size}")
        self.path = Path(path)
        self.config = config
        self.source = source
        self.live = live  # agent.live.LiveView (or any .publish(topic, schema, data, ns, msg))
        self._closed = False
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._channel_schema: dict[int, str] = {}
        self._channel_topic: dict[int, str] = {}
        self._next_graph_ns = 0  # log time [ns] from which the next /scene/graph is due
        self._file = self.path.open("wb")
        try:
            self._writer = ChunkedWriter(self._file, chunk_size=chunk_size, compression=compression)
            version = fiedler_version()
            self._writer.start(profile="", library=f"fiedler {version}")
            self._writer.add_metadata(
                METADATA_NAME,
                {
                    "config": json.dumps(config.model_dump(mode="json")),
                    "source": source,
                    "fiedler_version": version,
                    "log_format_version": LOG_FORMAT_VERSION,
                    **provenance(),
                },
            )
            self._schema_json = {name: _dumps(schema) for name, schema in json_schemas().items()}
            self._schema_ids = {
                name: self._writer.register_schema(
                    name=name, encoding=SchemaEncoding.JSONSchema, data=data
                )
                for name, data in self._schema_json.items()
            }
            self._write_scene()
        except BaseException:
            self._file.close()
            raise

    # -- lifecycle ------------------------------------------------------------------------

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        # Finish the file even when the experiment raised: a complete log of a failed run is
        # the most useful artefact there is.
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def flush(self) -> None:
        """Close the open chunk and push everything written so far to the OS."""
        self._check_open()
        self._writer.flush()
        self._file.flush()

    def close(self) -> None:
        """Write summary and footer and close the file; calling it again does nothing."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.add_metadata(END_METADATA_NAME, wall_clock("end"))
            self._writer.finish()
        finally:
            self._file.close()

    def time_zero(self, wall_time_s: float, how: str) -> None:
        """Metadata record `time_zero`: the wall clock [Unix s] at experiment time t = 0, for
        lining the log up with video or a VICON capture (`how` says where it came from)."""
        self._check_open()
        if not math.isfinite(float(wall_time_s)) or float(wall_time_s) <= 0.0:
            logger.warning("time_zero: no usable wall-clock time (%r); not written", wall_time_s)
            return
        ns = round(float(wall_time_s) * 1e9)
        stamp = datetime.fromtimestamp(ns / 1e9, tz=UTC).isoformat(timespec="microseconds")
        self._writer.add_metadata(
            TIME_ZERO_METADATA_NAME,
            {
                "t0_time_utc": stamp.replace("+00:00", "Z"),
                "t0_time_unix_ns": str(ns),
                "t0_how": str(how),
            },
        )

    # -- channels -------------------------------------------------------------------------

    def pose(
        self, t: float, robot_id: int, x: float, y: float, theta: float, *, truth: bool = False
    ) -> None:
        """Pose [m, m, rad; world frame] of robot `robot_id` at experiment time t [s].

        truth=False: the pose the agent used (mocap) on `/robots/<id>/pose`, plus the
        world → robot_<id> transform on `/tf`. truth=True: the simulated true pose on
        `/robots/<id>/true_pose` (no transform).
        """
        ns = seconds_to_ns(t)
        rid = int(robot_id)
        half = 0.5 * float(theta)
        stamp = _STAMP % divmod(ns, NS_PER_S)
        xyzw = (_num(x), _num(y), _num(_sin(half)), _num(_cos(half)))
        kind = "true_pose" if truth else "pose"
        self._write_raw(f"/robots/{rid}/{kind}", "foxglove.PoseInFrame", ns,
                        (_POSE % (stamp, *xyzw)).encode(), rid)
        if not truth:
            self._write_raw("/tf", "foxglove.FrameTransforms", ns,
                            (_TF % (stamp, rid, *xyzw)).encode())

    def poses(self, rows: Sequence[tuple[int, int, float, float, float]], *, truth: bool
              ) -> None:
        """`pose` of each (log time [ns], robot id, x, y, θ) row, in order: the same messages,
        each channel's in the same order, with the numbers encoded column by column as `ticks`
        does (the recorder's drain pass; the caller has checked each ns with `log_ns`)."""
        self._check_open()
        if not rows:
            return
        ns, rids, xs, ys, ths = zip(*rows, strict=True)
        px, py, qz, qw = _pose_texts(np.array([xs, ys, ths], dtype=float).T[None])
        kind = "true_pose" if truth else "pose"
        get, chan, seq = self._channels.get, self._channel, self._sequence
        out: list[tuple[int, int, int, bytes]] = []
        for j, (t_ns, rid) in enumerate(zip(ns, rids, strict=True)):
            stamp = _STAMP % divmod(t_ns, NS_PER_S)
            topic = f"/robots/{rid}/{kind}"
            cid = get(topic) or chan(topic, "foxglove.PoseInFrame", rid)
            xyzw = (px[j], py[j], qz[j], qw[j])
            out.append((cid, seq[cid], t_ns, (_POSE % (stamp, *xyzw)).encode()))
            seq[cid] += 1
            if not truth:
                cid = get("/tf") or chan("/tf", "foxglove.FrameTransforms", None)
                out.append((cid, seq[cid], t_ns, (_TF % (stamp, rid, *xyzw)).encode()))
                seq[cid] += 1
        self._writer.add_messages(out)
        self._publish_live(out)

    def estimator(
        self,
        t: float,
        robot_id: int,
        est: Sequence[float],
        lambda2_hat: float,
        released: bool,
    ) -> None:
        """Estimator state est = [y, z1, z2, w1, w2], its λ2 estimate [-] and the release flag."""
        values = [_num(v) for v in est]
        if len(values) != 5:
            raise ValueError(
                f"estimator state must have 5 entries [y,z1,z2,w1,w2], got {len(values)}"
            )
        msg = _ESTIMATOR % (*values, _num(lambda2_hat), "true" if released else "false")
        rid = int(robot_id)
        self._write_raw(
            f"/robots/{rid}/estimator", "fiedler.EstimatorState", seconds_to_ns(t), msg.encode(),
            rid,
        )

    def command(self, t: float, robot_id: int, v: float, omega: float) -> None:
        """Command sent to the robot: v [m/s], omega [rad/s] (after saturation)."""
        rid = int(robot_id)
        msg = (_COMMAND % (_num(v), _num(omega))).encode()
        self._write_raw(f"/robots/{rid}/command", "fiedler.Command", seconds_to_ns(t), msg, rid)

    def diagnostics(self, t: float, robot_id: int, diag: Mapping[str, Any] | Any) -> None:
        """Per-tick diagnostics: any mapping (or dataclass) of JSON-able values, written as is.

        Typical fields: lambda2_hat, beta2, n_neighbors, released, tau_c, tau_f, tau_a, tau
        ([x, y] in m/s), e_theta [rad], v [m/s], omega [rad/s]. NaN/inf are written as null.
        """
        ns = seconds_to_ns(t)
        rid = int(robot_id)
        if dataclasses.is_dataclass(diag) and not isinstance(diag, type):
            diag = {f.name: getattr(diag, f.name) for f in dataclasses.fields(diag)}
        fast = _fast_json(diag) if isinstance(diag, Mapping) else None
        if fast is not None:
            self._write_raw(f"/robots/{rid}/diagnostics", "fiedler.Diagnostics", ns,
                            fast.encode(), rid)
            return
        data = json_clean(diag)
        if not isinstance(data, dict):
            raise TypeError(
                f"diagnostics must be a mapping or dataclass, got {type(diag).__name__}"
            )
        self._write(f"/robots/{rid}/diagnostics", "fiedler.Diagnostics", ns, data, rid)

    def fleet(
        self,
        t: float,
        lambda2: float,
        det_m: float,
        d_min: float,
        d_min_pair: Sequence[int] | None,
        *,
        positions: Mapping[int, Sequence[float]] | None = None,
    ) -> None:
        """Ground truth over all robots: λ2 [-], det M [-], min distance d_min [m], its id pair.

        With `positions` ({robot id: (x, y) [m]}, the poses λ2 was computed from) the
        communication graph is also drawn on `/scene/graph`, at most every GRAPH_PERIOD_S of
        experiment time.
        """
        ns = seconds_to_ns(t)
        pair = "null" if d_min_pair is None else \
            "[" + ",".join(str(int(i)) for i in d_min_pair) + "]"
        msg = _FLEET % (_num(lambda2), _num(det_m), _num(d_min), pair)
        self._write_raw("/fleet/connectivity", "fiedler.FleetConnectivity", ns, msg.encode())
        if positions is not None and ns >= self._next_graph_ns:
            self._next_graph_ns = ns + _GRAPH_PERIOD_NS
            self._write_graph(ns, positions, float(lambda2))

    def event(self, t: float, kind: str, message: str, robot_id: int | None = None) -> None:
        """A discrete event on `/events` as a `foxglove.Log` (Foxglove's Log panel shows it).

        kind (e.g. "release", "stop", "error") sets the level (LOG_LEVELS) and is kept in the
        extra field `kind`; `name` is "robot_<id>" or "fleet", `robot_id` is kept as well.
        """
        ns = seconds_to_ns(t)
        rid = None if robot_id is None else int(robot_id)
        msg = {
            "timestamp": _stamp(ns),
            "level": LOG_LEVELS.get(str(kind), LOG_LEVEL_INFO),
            "message": str(message),
            "name": "fleet" if rid is None else f"robot_{rid}",
            "file": "",
            "line": 0,
            "kind": str(kind),
            "robot_id": rid,
        }
        self._write("/events", "foxglove.Log", ns, msg)

    def status(self, t: float, process: str, mapping: Mapping[str, Any]) -> None:
        """Status of a runtime process on `/processes/<process>/status` (free-form fields)."""
        fields = json_clean(mapping)
        if not isinstance(fields, dict):
            raise TypeError(f"status must be a mapping, got {type(mapping).__name__}")
        if fields.get("process", process) != process:
            raise ValueError("status mapping may not contain a different 'process' key")
        msg = {"process": str(process), **fields}
        # cleaned once above: the recorder writes every process's status four times a second,
        # and `_write` would clean it again
        data = json_bytes(msg, cleaned=True)
        self._write_raw(f"/processes/{process}/status", "fiedler.ProcessStatus",
                        seconds_to_ns(t), data)

    def completeness(self, summary: Mapping[str, Any]) -> None:
        """The `completeness` metadata record (docs/log_format.md, "Completeness"): per
        published stream expected / recorded / recovered / missing, by sequence numbers."""
        self._check_open()
        self._writer.add_metadata(COMPLETENESS_NAME, {"json": _dumps(summary).decode()})

    def ticks(self, block: TickBlock) -> None:
        """Every per-tick channel of a block of ticks of the whole fleet, in one call.

        The same messages, bytes and order within each tick as calling pose (mocap and
        truth), estimator, command and diagnostics per robot and then fleet (with the true
        positions) for every tick, but each channel is encoded for the whole block at once:
        the simulator's full-rate log costs ~1 µs a message instead of ~12
        (tests/test_recording.py compares both ways).
        """
        self._check_open()
        if len(block.t) == 0:
            return
        with gc_paused():  # ~40,000 short-lived acyclic strings, tuples and lists a block
            self._ticks(block)

    def _ticks(self, block: TickBlock) -> None:
        n_t, ids = len(block.t), [int(i) for i in block.ids]
        ns = [seconds_to_ns(t) for t in block.t.tolist()]
        stamps = [_STAMP % divmod(x, NS_PER_S) for x in ns]
        px, py, qz, qw = _pose_texts(block.pose)
        tx, ty, tz, tw = _pose_texts(block.true_pose)
        est = [_texts(block.est[:, :, c]) for c in range(5)]
        lam, rel = _texts(block.lambda2_hat), _texts(block.released)
        v, om = _texts(block.v), _texts(block.omega)
        diag_keys = list(block.diagnostics)
        diag_cols = [_texts(block.diagnostics[k]) for k in diag_keys]
        diag_tmpl = "{" + ",".join(f"{orjson.dumps(k).decode()}:%s" for k in diag_keys) + "}"
        chan = self._channel
        c_pose = [chan(f"/robots/{r}/pose", "foxglove.PoseInFrame", r) for r in ids]
        c_tf = chan("/tf", "foxglove.FrameTransforms", None)
        c_true = [chan(f"/robots/{r}/true_pose", "foxglove.PoseInFrame", r) for r in ids]
        c_est = [chan(f"/robots/{r}/estimator", "fiedler.EstimatorState", r) for r in ids]
        c_cmd = [chan(f"/robots/{r}/command", "fiedler.Command", r) for r in ids]
        c_diag = [chan(f"/robots/{r}/diagnostics", "fiedler.Diagnostics", r) for r in ids] \
            if diag_keys else []
        c_fleet = chan("/fleet/connectivity", "fiedler.FleetConnectivity", None)
        l2, dm, dmin = _texts(block.lambda2), _texts(block.det_m), _texts(block.d_min)
        pairs = ["null" if a < 0 else f"[{a},{b}]" for a, b in block.d_min_pair.tolist()]
        n = len(ids)
        stamp_j = [st for st in stamps for _ in range(n)]  # message j = tick i, robot k
        rid_j = ids * n_t
        pose_m = list(map(_POSE.__mod__, zip(stamp_j, px, py, qz, qw, strict=True)))
        tf_m = list(map(_TF.__mod__, zip(stamp_j, rid_j, px, py, qz, qw, strict=True)))
        true_m = list(map(_POSE.__mod__, zip(stamp_j, tx, ty, tz, tw, strict=True)))
        est_m = list(map(_ESTIMATOR.__mod__, zip(*est, lam, rel, strict=True)))
        cmd_m = list(map(_COMMAND.__mod__, zip(v, om, strict=True)))
        diag_m = list(map(diag_tmpl.__mod__, zip(*diag_cols, strict=True))) if diag_keys \
            else []
        fleet_m = list(map(_FLEET.__mod__, zip(l2, dm, dmin, pairs, strict=True)))
        per_robot = [(c_pose, pose_m), (None, tf_m), (c_true, true_m), (c_est, est_m),
                     (c_cmd, cmd_m)] + ([(c_diag, diag_m)] if diag_keys else [])
        seq = self._sequence
        out: list[tuple[int, int, int, bytes]] = []
        add = out.append
        for i in range(n_t):
            t_ns = ns[i]
            for k in range(n):
                j = i * n + k
                for cids, msgs in per_robot:
                    cid = c_tf if cids is None else cids[k]
                    add((cid, seq[cid], t_ns, msgs[j].encode()))
                    seq[cid] += 1
            add((c_fleet, seq[c_fleet], t_ns, fleet_m[i].encode()))
            seq[c_fleet] += 1
            if t_ns >= self._next_graph_ns:
                self._next_graph_ns = t_ns + _GRAPH_PERIOD_NS
                xy = block.true_pose[i, :, :2].tolist()
                cid = chan("/scene/graph", "foxglove.SceneUpdate", None)
                add((cid, seq[cid], t_ns, self._graph_message(
                    t_ns, dict(zip(ids, xy, strict=True)), float(block.lambda2[i]))))
                seq[cid] += 1
        self._writer.add_messages(out)
        self._publish_live(out)

    # -- internals ------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"LogWriter for {self.path} is closed")

    def _channel(self, topic: str, schema: str, robot_id: int | None) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            meta = {} if robot_id is None else {"robot_id": str(robot_id)}
            cid = self._writer.register_channel(
                topic=topic,
                message_encoding=MessageEncoding.JSON,
                schema_id=self._schema_ids[schema],
                metadata=meta,
            )
            self._channels[topic] = cid
            self._channel_schema[cid] = schema
            self._channel_topic[cid] = topic
            self._sequence[cid] = 0
        return cid

    def _write(
        self, topic: str, schema: str, ns: int, msg: Mapping[str, Any], robot_id: int | None = None
    ) -> None:
        self._write_raw(topic, schema, ns, _dumps(msg), robot_id)

    def _write_raw(
        self, topic: str, schema: str, ns: int, data: bytes, robot_id: int | None = None
    ) -> None:
        """Write one already-encoded JSON message (the fast channel methods)."""
        if self._closed:
            self._check_open()
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._channel(topic, schema, robot_id)
        seq = self._sequence[cid]
        self._sequence[cid] = seq + 1
        self._writer.add_message(
            channel_id=cid, log_time=ns, publish_time=ns, data=data, sequence=seq
        )
        if self.live is not None:
            self.live.publish(topic, schema, self._schema_json[schema], ns, data)

    def _publish_live(self, messages: list[tuple[int, int, int, bytes]]) -> None:
        """Serve (channel, sequence, ns, data) messages just written to the live view too."""
        if self.live is None:
            return
        for cid, _, t_ns, data in messages:
            schema = self._channel_schema[cid]
            self.live.publish(self._channel_topic[cid], schema, self._schema_json[schema],
                              t_ns, data)

    def _write_scene(self) -> None:
        """`/scene` at t = 0, lifetime 0 (stays): goal spheres in `world`; per robot the r and R
        circles and its id, frame-locked to `robot_<id>` so they move with the robot's /tf frame."""
        cfg = self.config
        stamp = _stamp(0)
        entities: list[dict[str, Any]] = []
        goals = [r.goal for r in cfg.robots if r.goal is not None]
        if goals:
            spheres = [
                {
                    "pose": _pose(g[0], g[1]),
                    "size": {"x": 0.1, "y": 0.1, "z": 0.1},
                    "color": {"r": 0.1, "g": 0.7, "b": 0.2, "a": 0.9},
                }
                for g in goals
            ]
            entities.append(_entity("goals", WORLD_FRAME, stamp, spheres=spheres))
        for robot in cfg.robots:
            lines = [
                _line(1, _circle(0.0, 0.0, radius), 0.01, color)  # 1: LINE_LOOP
                for radius, color in (
                    (cfg.control.r, {"r": 0.9, "g": 0.1, "b": 0.1, "a": 0.8}),
                    (cfg.control.R, {"r": 0.9, "g": 0.6, "b": 0.1, "a": 0.6}),
                )
            ]
            label = {
                "pose": _pose(0.0, 0.0, 0.3),
                "billboard": True,
                "font_size": 0.15,
                "scale_invariant": False,
                "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
                "text": str(robot.id),
            }
            entities.append(
                _entity(
                    f"robot_{robot.id}",
                    f"robot_{robot.id}",
                    stamp,
                    frame_locked=True,
                    lines=lines,
                    texts=[label],
                )
            )
        self._write("/scene", "foxglove.SceneUpdate", 0, {"deletions": [], "entities": entities})

    def _write_graph(
        self, ns: int, positions: Mapping[int, Sequence[float]], lambda2: float
    ) -> None:
        self._write_raw("/scene/graph", "foxglove.SceneUpdate", ns,
                        self._graph_message(ns, positions, lambda2))

    def _graph_message(
        self, ns: int, positions: Mapping[int, Sequence[float]], lambda2: float
    ) -> bytes:
        """`/scene/graph`: one line per edge of the communication graph, thickness and opacity
        growing with its weight ψ(d_ij) (II.1); replaces the previous graph (same entity id)."""
        c = self.config.control
        ids = sorted(positions)
        xy = np.array([[float(positions[i][0]), float(positions[i][1])] for i in ids])
        if len(ids) >= 2 and np.isfinite(xy).all():
            w = weight_matrix(xy, c.rho1, c.rho2)
        else:
            w = np.zeros((len(ids), len(ids)))
        lines = []
        pts = [{"x": x, "y": y, "z": 0.02} for x, y in xy.tolist()]
        for a, row in enumerate(w.tolist()):
            for b in range(a + 1, len(ids)):
                psi = row[b]
                if psi <= 0.0:
                    continue
                color = {"r": 0.2, "g": 0.5, "b": 1.0, "a": 0.25 + 0.75 * min(psi, 1.0)}
                lines.append(_line(0, [pts[a], pts[b]], 0.005 + 0.03 * min(psi, 1.0),
                                   color))  # LINE_STRIP
        meta = [
            {"key": "lambda2", "value": f"{lambda2:.6g}"},
            {"key": "edges", "value": str(len(lines))},
        ]
        entity = _entity("graph", WORLD_FRAME, _stamp(ns), lines=lines, metadata=meta)
        # Python floats, ints, bools and str only: orjson as is (the log's numbers, NaN as
        # null), ~10× the json module at the recorder's 10 graphs a second
        return orjson.dumps({"deletions": [], "entities": [entity]})


def _pose(x: float, y: float, z: float = 0.0) -> dict[str, Any]:
    return {
        "position": {"x": float(x), "y": float(y), "z": float(z)},
        "orientation": yaw_quaternion(0.0),
    }


def _line(
    kind: int, points: list[dict[str, float]], thickness: float, color: dict[str, float]
) -> dict[str, Any]:
    """A foxglove.LinePrimitive (kind 0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST) in metres."""
    return {
        "type": kind,
        "pose": _pose(0.0, 0.0),
        "thickness": thickness,
        "scale_invariant": False,
        "points": points,
        "color": color,
        "colors": [],
        "indices": [],
    }


def _circle(cx: float, cy: float, radius: float) -> list[dict[str, float]]:
    angles = np.linspace(0.0, 2.0 * math.pi, _SCENE_CIRCLE_POINTS, endpoint=False)
    return [
        {"x": cx + radius * math.cos(a), "y": cy + radius * math.sin(a), "z": 0.0} for a in angles
    ]


_PRIMITIVES = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")


def _entity(
    eid: str,
    frame_id: str,
    stamp: dict[str, int],
    *,
    frame_locked: bool = False,
    metadata: list[dict[str, str]] | None = None,
    **primitives: list[dict[str, Any]],
) -> dict[str, Any]:
    """A foxglove.SceneEntity with every primitive array the schema requires (empty if unused)."""
    unknown = set(primitives) - set(_PRIMITIVES)
    if unknown:
        raise ValueError(f"unknown scene primitives {sorted(unknown)}")
    return {
        "timestamp": stamp,
        "frame_id": frame_id,
        "id": eid,
        "lifetime": {"sec": 0, "nsec": 0},  # zero: stays until replaced
        "frame_locked": frame_locked,
        "metadata": metadata or [],
        **{k: primitives.get(k, []) for k in _PRIMITIVES},
    }

