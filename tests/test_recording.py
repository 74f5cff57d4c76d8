"""The log writer and reader: the MCAP layout (checked with mcap's own reader) and read_log."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from fiedler.agent.config import ExperimentConfig, parse_config
from fiedler.agent.log.layout import SCHEMA_NAMES
from fiedler.agent.log.reader import read_log
from fiedler.agent.log.writer import LogWriter
from mcap.reader import make_reader

RATE_HZ = 20.0


def small_config() -> ExperimentConfig:
    return parse_config(
        {
            "name": "recording-test",
            "rate_hz": RATE_HZ,
            "duration_s": 5.0,
            "robots": [
                {"id": 1, "start": {"x": 0.0, "y": 0.0}, "goal": [1.0, 0.0]},
                {"id": 2, "start": {"x": 0.0, "y": 1.0}, "goal": [1.0, 1.0]},
                {"id": 4, "start": {"x": 0.0, "y": 2.0, "theta_deg": 90.0}},
            ],
        }
    )


def write_synthetic(
    path: Path, n_frames: int = 100, chunk_size: int = 256 * 1024
) -> ExperimentConfig:
    """Robot k at (0.01 n, k), heading 0.01 n; simple known values on every channel."""
    cfg = small_config()
    with LogWriter(path, cfg, source="simulate", chunk_size=chunk_size) as w:
        w.event(0.0, "start", "synthetic run")
        for n in range(n_frames):
            t = n / RATE_HZ
            for rid in cfg.robot_ids:
                x, y, th = 0.01 * n, float(rid), 0.01 * n
                w.pose(t, rid, x, y, th)
                w.pose(t, rid, x + 0.5, y, th, truth=True)
                w.estimator(t, rid, [0.1 * rid, 0.2, 0.3, 0.4, 0.5], 1.0 + 0.01 * n, n >= 40)
                w.command(t, rid, 0.1, -0.2)
                w.diagnostics(
                    t,
                    rid,
                    {
                        "lambda2_hat": 1.0 + 0.01 * n,
                        "beta2": 0.0,
                        "n_neighbors": 2,
                        "released": n >= 40,
                        "tau": [0.1, -0.1],
                    },
                )
            w.fleet(t, 2.0 - 0.01 * n, 10.0, 0.8, (1, 2))
            if n == 40:
                w.event(t, "release", "robot released", robot_id=1)
        w.status(0.5, "agent_1", {"state": "running", "ticks": 10})
    return cfg


@pytest.fixture(scope="module")
def log_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    write_synthetic(path, chunk_size=8 * 1024)  # several chunks, for the truncation tests
    return path


def test_schemas_channels_and_encodings(log_path: Path) -> None:
    with log_path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(SCHEMA_NAMES) <= set(schemas)
        for s in schemas.values():
            assert s.encoding == "jsonschema"
            assert isinstance(json.loads(s.data), dict)
        topic_schema = {
            c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()
        }
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        assert summary.chunk_indexes and summary.chunk_indexes[0].compression in ("zstd", "lz4")
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    expected = {
        "/robots/1/pose": "foxglove.PoseInFrame",
        "/robots/4/true_pose": "foxglove.PoseInFrame",
        "/robots/2/estimator": "fiedler.EstimatorState",
        "/robots/2/command": "fiedler.Command",
        "/robots/4/diagnostics": "fiedler.Diagnostics",
        "/fleet/connectivity": "fiedler.FleetConnectivity",
        "/tf": "foxglove.FrameTransforms",
        "/scene": "foxglove.SceneUpdate",
        "/events": "foxglove.Log",
        "/processes/agent_1/status": "fiedler.ProcessStatus",
    }
    for topic, schema in expected.items():
        assert topic_schema[topic] == schema
    exp = meta["experiment"]
    assert exp["source"] == "simulate"
    assert exp["fiedler_version"]
    assert parse_config(json.loads(exp["config"])) == small_config()


def test_log_time_order_and_units(log_path: Path) -> None:
    with log_path.open("rb") as f:
        msgs = list(make_reader(f).iter_messages(log_time_order=True))
    times = [m.log_time for _, _, m in msgs]
    assert times == sorted(times)
    assert all(m.publish_time == m.log_time for _, _, m in msgs)
    assert times[0] == 0
    assert max(times) == round(99 / RATE_HZ * 1e9)  # integer ns of experiment time
    pose = next(
        json.loads(m.data)
        for _, c, m in msgs
        if c.topic == "/robots/4/pose" and m.log_time == 500_000_000
    )
    assert pose["frame_id"] == "world"
    assert pose["timestamp"] == {"sec": 0, "nsec": 500_000_000}
    q = pose["pose"]["orientation"]
    assert q["z"] == pytest.approx(math.sin(0.05)) and q["w"] == pytest.approx(math.cos(0.05))
    tf = next(json.loads(m.data) for _, c, m in msgs if c.topic == "/tf")
    assert tf["transforms"][0]["parent_frame_id"] == "world"
    assert tf["transforms"][0]["child_frame_id"].startswith("robot_")
    scene = [json.loads(m.data) for _, c, m in msgs if c.topic == "/scene"]
    assert len(scene) == 1
    ids = [e["id"] for e in scene[0]["entities"]]
    assert ids == ["goals", "robot_1", "robot_2", "robot_4"]
    assert len(scene[0]["entities"][0]["spheres"]) == 2  # robots 1 and 2 have goals
    loops = scene[0]["entities"][1]["lines"]
    assert [ln["type"] for ln in loops] == [1, 1]
    radii = [math.hypot(ln["points"][0]["x"] - 0.0, ln["points"][0]["y"] - 0.0) for ln in loops]
    assert radii == pytest.approx([0.4, 0.7])  # r and R around robot 1's start


def test_read_log_roundtrip(log_path: Path) -> None:
    log = read_log(log_path)
    assert not log.truncated
    assert log.source == "simulate"
    assert log.config == small_config()
    assert sorted(log.robots) == [1, 2, 4]
    r4 = log.robot(4)
    n = np.arange(100)
    np.testing.assert_allclose(r4.pose.t, n / RATE_HZ)
    np.testing.assert_allclose(r4.pose.x, 0.01 * n)
    np.testing.assert_allclose(r4.pose.y, 4.0)
    np.testing.assert_allclose(r4.pose.theta, 0.01 * n, atol=1e-12)
    np.testing.assert_allclose(r4.true_pose.x, 0.01 * n + 0.5)
    assert r4.best_pose is r4.true_pose
    np.testing.assert_allclose(r4.estimator.lambda2_hat, 1.0 + 0.01 * n)
    np.testing.assert_allclose(r4.estimator.state[:, 0], 0.4)
    assert r4.estimator.state.shape == (100, 5)
    assert r4.estimator.released.dtype == bool and r4.estimator.released.sum() == 60
    np.testing.assert_allclose(r4.command.v, 0.1)
    np.testing.assert_allclose(r4.command.omega, -0.2)
    d = r4.diagnostics
    assert set(d) == {"lambda2_hat", "beta2", "n_neighbors", "released", "tau"}
    assert d["tau"].shape == (100, 2) and d["released"].dtype == bool
    np.testing.assert_allclose(log.fleet.lambda2, 2.0 - 0.01 * n)
    assert (log.fleet.d_min_pair == [1, 2]).all()
    assert [(e.kind, e.robot_id) for e in log.events] == [("start", None), ("release", 1)]
    assert log.events[1].t == pytest.approx(2.0)
    assert log.statuses[0].process == "agent_1" and log.statuses[0].fields == {
        "state": "running",
        "ticks": 10,
    }
    assert log.t_end == pytest.approx(99 / RATE_HZ)


def test_truncated_mid_chunk_still_reads(log_path: Path, tmp_path: Path) -> None:
    full = read_log(log_path)
    data = log_path.read_bytes()
    with log_path.open("rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 4
    mid = chunks[len(chunks) // 2]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: mid.chunk_start_offset + mid.chunk_length // 2])  # inside a chunk
    log = read_log(cut)
    assert log.truncated
    assert log.config == full.config
    assert 0 < log.message_count < full.message_count
    # What was read is a prefix of the run, in log-time order.
    t = log.robot(1).pose.t
    assert np.all(np.diff(t) > 0)
    np.testing.assert_allclose(t, full.robot(1).pose.t[: len(t)])
    assert log.t_end < full.t_end


def test_cut_at_any_point_never_raises(log_path: Path, tmp_path: Path) -> None:
    data = log_path.read_bytes()
    cut = tmp_path / "cut.mcap"
    header_end = 2000  # header + metadata are in the first few hundred bytes
    for frac in (0.13, 0.37, 0.61, 0.89, 0.999):
        cut.write_bytes(data[: max(header_end, int(len(data) * frac))])
        log = read_log(cut)
        assert log.truncated


def test_flushed_open_writer_is_readable(tmp_path: Path) -> None:
    """A recorder killed after flush(): no footer, but everything flushed is there."""
    cfg = small_config()
    path = tmp_path / "live.mcap"
    w = LogWriter(path, cfg, source="run")
    try:
        for n in range(10):
            w.command(n / RATE_HZ, 1, 0.1 * n, 0.0)
        w.flush()
        copy = tmp_path / "copy.mcap"
        shutil.copyfile(path, copy)
        log = read_log(copy)
        assert log.truncated and log.source == "run"
        np.testing.assert_allclose(log.robot(1).command.v, 0.1 * np.arange(10))
    finally:
        w.close()
    assert not read_log(path).truncated


def test_nan_and_inf_become_null(tmp_path: Path) -> None:
    cfg = small_config()
    path = tmp_path / "nan.mcap"
    with LogWriter(path, cfg, source="simulate") as w:
        w.diagnostics(
            0.0,
            1,
            {
                "beta2": math.nan,
                "tau": [math.inf, 1.0],
                "n_neighbors": np.int64(3),
                "x": np.float32(0.5),
            },
        )
        w.diagnostics(0.1, 1, {"beta2": -1.0, "extra": 2.0})  # keys may vary between messages
        w.fleet(0.0, math.nan, -math.inf, 0.5, None)
    with path.open("rb") as f:
        raw = {
            c.topic: json.loads(m.data)
            for _, c, m in make_reader(f).iter_messages()
            if c.topic != "/scene"
        }
    with path.open("rb") as f:
        first = next(
            json.loads(m.data)
            for _, c, m in make_reader(f).iter_messages(topics=["/robots/1/diagnostics"])
        )
    assert first == {"beta2": None, "tau": [None, 1.0], "n_neighbors": 3, "x": 0.5}
    assert raw["/fleet/connectivity"] == {
        "lambda2": None,
        "det_m": None,
        "d_min": 0.5,
        "d_min_pair": None,
    }
    log = read_log(path)
    d = log.robot(1).diagnostics
    assert np.isnan(d["beta2"][0]) and d["beta2"][1] == -1.0
    assert np.isnan(d["tau"][0, 0]) and d["tau"][0, 1] == 1.0 and np.isnan(d["tau"][1]).all()
    assert np.isnan(d["extra"][0]) and d["extra"][1] == 2.0
    assert np.isnan(log.fleet.lambda2[0]) and (log.fleet.d_min_pair[0] == -1).all()


def test_lifecycle_and_argument_checks(tmp_path: Path) -> None:
    cfg = small_config()
    path = tmp_path / "life.mcap"
    with pytest.raises(RuntimeError, match="boom"), LogWriter(path, cfg, source="simulate") as w:
        w.command(0.0, 1, 0.0, 0.0)
        raise RuntimeError("boom")
    assert w.closed
    w.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        w.command(0.1, 1, 0.0, 0.0)
    assert not read_log(path).truncated  # the failed run's log was still finished
    with LogWriter(tmp_path / "args.mcap", cfg, source="simulate") as w2:
        with pytest.raises(ValueError):
            w2.command(-0.1, 1, 0.0, 0.0)
        with pytest.raises(ValueError):
            w2.estimator(0.0, 1, [1.0, 2.0], 1.0, False)
        with pytest.raises(ValueError):
            w2.status(0.0, "agent_1", {"process": "other"})


def test_diagnostics_accepts_a_dataclass_with_numpy_fields(tmp_path: Path) -> None:
    """core.tick.Diagnostics is a dataclass; the simulator may pass it without converting."""

    @dataclasses.dataclass(frozen=True)
    class Diag:
        lambda2_hat: float
        tau: np.ndarray
        released: np.bool_

    path = tmp_path / "dc.mcap"
    with LogWriter(path, small_config(), source="simulate") as w:
        w.diagnostics(0.0, 2, Diag(1.25, np.array([0.1, np.nan]), np.bool_(True)))
    d = read_log(path).robot(2).diagnostics
    assert d["lambda2_hat"][0] == 1.25 and d["released"][0]
    assert d["tau"][0, 0] == 0.1 and np.isnan(d["tau"][0, 1])


def _random_block(rng: np.random.Generator, n_t: int, ids: list[int]):
    """A TickBlock with awkward values: non-finite, −0.0, huge and tiny numbers."""
    from fiedler.agent.log.writer import TickBlock

    n = len(ids)

    def floats(*shape):
        a = rng.normal(0.0, 3.0, shape) * 10.0 ** rng.integers(-8, 8, shape)
        a.ravel()[rng.random(a.size) < 0.05] = np.nan
        a.ravel()[rng.random(a.size) < 0.02] = np.inf
        a.ravel()[rng.random(a.size) < 0.02] = -0.0
        return a

    pair = rng.choice(ids, (n_t, 2))
    pair[rng.random(n_t) < 0.2] = -1
    return TickBlock(
        t=np.sort(rng.random(n_t) * 50.0), ids=ids, pose=floats(n_t, n, 3),
        true_pose=floats(n_t, n, 3), est=floats(n_t, n, 5), lambda2_hat=floats(n_t, n),
        released=rng.random((n_t, n)) < 0.5, v=floats(n_t, n), omega=floats(n_t, n),
        diagnostics={"lambda2_hat": floats(n_t, n), "n_neighbors": rng.integers(0, 9, (n_t, n)),
                     "released": rng.random((n_t, n)) < 0.5, "tau": floats(n_t, n, 2),
                     "health": rng.integers(0, 64, (n_t, n))},
        lambda2=floats(n_t), det_m=floats(n_t), d_min=np.abs(floats(n_t)), d_min_pair=pair)


@pytest.mark.parametrize("seed", range(3))
def test_a_block_of_ticks_writes_what_the_per_robot_calls_write(tmp_path: Path, seed) -> None:
    """LogWriter.ticks (the simulator's batched path) against the per-message methods fed the
    same values: the same messages, bytes, sequence numbers and order on every channel."""
    from fiedler.agent.log.mcap_recover import scan

    rng = np.random.default_rng(seed)
    cfg = small_config()
    ids = cfg.robot_ids
    blocks = [_random_block(rng, int(rng.integers(1, 40)), ids) for _ in range(3)]
    shift = 0.0
    for b in blocks:  # consecutive blocks, times increasing
        b.t[:] += shift
        shift = float(b.t[-1]) + 0.01
    with LogWriter(tmp_path / "batch.mcap", cfg, source="simulate", chunk_size=4096) as w:
        for b in blocks:
            w.ticks(b)
    with LogWriter(tmp_path / "calls.mcap", cfg, source="simulate", chunk_size=4096) as w:
        for b in blocks:
            for i, t in enumerate(b.t.tolist()):
                for k, rid in enumerate(ids):
                    w.pose(t, rid, *b.pose[i, k].tolist())
                    w.pose(t, rid, *b.true_pose[i, k].tolist(), truth=True)
                    w.estimator(t, rid, b.est[i, k].tolist(), float(b.lambda2_hat[i, k]),
                                bool(b.released[i, k]))
                    w.command(t, rid, float(b.v[i, k]), float(b.omega[i, k]))
                    w.diagnostics(t, rid, {
                        key: (tuple(col[i, k].tolist()) if col.ndim == 3 else col[i, k].item())
                        for key, col in b.diagnostics.items()})
                pair = None if b.d_min_pair[i, 0] < 0 else tuple(b.d_min_pair[i].tolist())
                w.fleet(t, float(b.lambda2[i]), float(b.det_m[i]), float(b.d_min[i]), pair,
                        positions={rid: tuple(b.true_pose[i, k, :2].tolist())
                                   for k, rid in enumerate(ids)})

    def messages(path):
        s = scan(path.read_bytes())
        assert not s.damaged
        return [(s.channels[m.channel_id].topic, m.log_time, m.sequence, m.data)
                for m in s.messages]

    batch, calls = messages(tmp_path / "batch.mcap"), messages(tmp_path / "calls.mcap")
    assert len(batch) == len(calls) > 0
    assert batch == calls
    assert any(b"null" in m[3] for m in batch) and any(b"-0.0" in m[3] for m in batch)


@pytest.mark.parametrize("payload", [
    b'{"a":1.5,"b":[1,2],"c":null,"d":true}', b'{"x":NaN,"y":-Infinity}', b' {"w": 1} ',
    b"[1,2]", b'"s"', b'{"a":1e-07,"b":-0.0}', b'{"dup":1,"dup":2}'])
def test_log_json_decoding_equals_json_loads(payload: bytes) -> None:
    """read_log decodes with orjson and falls back to json for what only json accepts."""
    from fiedler.agent.log.reader import _loads

    got, want = _loads(payload), json.loads(payload)
    assert json.dumps(got) == json.dumps(want)  # NaN-safe equality, types included


def test_an_integer_beyond_64_bits_is_read_as_the_nearest_float() -> None:
    """The one documented difference from json.loads (docs/decisions.md): same value, float."""
    from fiedler.agent.log.reader import _loads

    big = 10**30 + 1
    assert _loads(b'{"n":%d}' % big) == {"n": float(big)}
    assert _loads(b'{"n":%d}' % (2**63 - 1)) == {"n": 2**63 - 1}  # 64-bit ints stay exact


@pytest.mark.parametrize("payload", [b"{", b"\xff\xfe", b"", b'{"a":}', b"1 2"])
def test_log_json_decoding_refuses_what_json_refuses(payload: bytes) -> None:
    from fiedler.agent.log.reader import _loads

    with pytest.raises((json.JSONDecodeError, UnicodeDecodeError)):
        json.loads(payload)
    with pytest.raises((json.JSONDecodeError, UnicodeDecodeError)):
        _loads(payload)
