"""Every Foxglove-typed message of a log validates against Foxglove's official JSON Schemas.

The schemas are @foxglove/schemas 2.1.0, vendored unmodified in agent/log/foxglove_schemas/ (see
PROVENANCE.md there). The MCAP is read with the stock `mcap` reader, not with fiedler's, so
what is checked is what Foxglove would see: schema name, encodings and every message body.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import uuid
from collections import Counter
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from fiedler.agent.config import load_config
from fiedler.agent.core.graph import weight_matrix
from fiedler.agent.log.reader import read_log
from fiedler.agent.log.writer import LogWriter
from mcap.reader import make_reader

REPO = Path(__file__).resolve().parents[1]
OFFICIAL = REPO / "agent" / "log" / "foxglove_schemas"
CONFIGS = Path(__file__).resolve().parent / "configs"


def official_validator(name: str) -> jsonschema.protocols.Validator:
    """Validator for `foxglove.<name>` from the vendored official schema file."""
    schema = json.loads((OFFICIAL / f"{name}.json").read_text())
    cls = jsonschema.validators.validator_for(schema, default=jsonschema.Draft202012Validator)
    cls.check_schema(schema)
    return cls(schema)


def foxglove_messages(path: Path) -> tuple[Counter[str], list[str], list[tuple[str, int, Any]]]:
    """Validate every foxglove.* message of an MCAP with the stock reader.

    Returns (messages checked per schema, every violation as text, (topic, log_time, msg) of
    every foxglove.* message).
    """
    checked: Counter[str] = Counter()
    errors: list[str] = []
    messages: list[tuple[str, int, Any]] = []
    validators: dict[str, jsonschema.protocols.Validator] = {}
    with path.open("rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if schema is None or not schema.name.startswith("foxglove."):
                continue
            name = schema.name.removeprefix("foxglove.")
            if name not in validators:
                if not (OFFICIAL / f"{name}.json").exists():
                    errors.append(f"{channel.topic}: foxglove.{name} is not a vendored schema")
                    continue
                # What the file registers must be Foxglove's own definition, with the encodings
                # Foxglove expects for JSON channels.
                if schema.encoding != "jsonschema" or channel.message_encoding != "json":
                    errors.append(f"{channel.topic}: encodings {schema.encoding}/"
                                  f"{channel.message_encoding}")
                if json.loads(schema.data) != json.loads((OFFICIAL / f"{name}.json").read_text()):
                    errors.append(f"{channel.topic}: registered schema differs from the official")
                validators[name] = official_validator(name)
            msg = json.loads(message.data)
            checked[schema.name] += 1
            messages.append((channel.topic, message.log_time, msg))
            for err in validators[name].iter_errors(msg):
                if len(errors) < 20:
                    errors.append(f"{channel.topic} @ {message.log_time} ns: "
                                  f"{'/'.join(map(str, err.absolute_path))}: {err.message}")
    return checked, errors, messages


def test_the_validator_rejects_what_the_old_writer_wrote() -> None:
    """The check can fail: an entity without the primitive arrays (the old /scene) is refused."""
    entity = {"timestamp": {"sec": 0, "nsec": 0}, "frame_id": "world", "id": "x",
              "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": [],
              "lines": []}
    errors = list(official_validator("SceneUpdate").iter_errors(
        {"deletions": [], "entities": [entity]}))
    assert any("'arrows' is a required property" in e.message for e in errors)
    assert list(official_validator("Log").iter_errors({"kind": "start", "message": "x"}))


def _simulated_log(tmp_path: Path) -> Path:
    from fiedler.agent.sim.simulator import simulate

    cfg = load_config(CONFIGS / "runtime_three.yaml").with_overrides(duration_s=2.0)
    path = tmp_path / "sim.mcap"
    with LogWriter(path, cfg, source="simulate") as log:
        log.event(0.0, "start", "conformance test")
        simulate(cfg, log=log)
        log.event(2.0, "leave", "robot 2 left", robot_id=2)
        log.event(2.0, "error", "something broke")
    return path


def test_every_foxglove_message_of_a_simulated_log_validates(tmp_path: Path) -> None:
    path = _simulated_log(tmp_path)
    checked, errors, messages = foxglove_messages(path)
    assert errors == []
    # Every Foxglove type the log uses was present and checked, not just some.
    assert checked["foxglove.PoseInFrame"] >= 2 * 3 * 200
    assert checked["foxglove.FrameTransforms"] >= 3 * 200
    assert checked["foxglove.SceneUpdate"] >= 1 + 19  # /scene + /scene/graph at 10 Hz over 2 s
    events = [m for t, _, m in messages if t == "/events"]
    assert checked["foxglove.Log"] == len(events)
    levels = {m["kind"]: m["level"] for m in events if m["kind"] != "estimate"}
    assert levels == {"start": 2, "leave": 3, "error": 4}
    # the simulator's own estimate-health events: untrusted at the first tick, then trusted
    assert {m["level"] for m in events if m["kind"] == "estimate"} <= {2, 3}
    names = [m["name"] for m in events if m["kind"] != "estimate"]
    assert names == ["fleet", "robot_2", "fleet"]
    # fiedler's reader still gets the events back from foxglove.Log.
    events = read_log(path).events
    assert [(e.kind, e.robot_id) for e in events if e.kind != "estimate"] == [
        ("start", None), ("leave", 2), ("error", None)]


def test_circles_are_frame_locked_to_each_robot_and_the_graph_follows_psi(tmp_path: Path) -> None:
    path = _simulated_log(tmp_path)
    cfg = load_config(CONFIGS / "runtime_three.yaml")
    _, _, messages = foxglove_messages(path)
    scene = [m for t, _, m in messages if t == "/scene"]
    assert len(scene) == 1
    entities = {e["id"]: e for e in scene[0]["entities"]}
    tf_frames = {tr["child_frame_id"] for t, _, m in messages if t == "/tf"
                 for tr in m["transforms"]}
    for r in cfg.robots:
        e = entities[f"robot_{r.id}"]
        assert e["frame_id"] == f"robot_{r.id}" and e["frame_locked"] is True
        assert e["frame_id"] in tf_frames  # the frame the circles ride on exists
        radii = sorted(
            round(float(np.mean([math.hypot(p["x"], p["y"]) for p in ln["points"]])), 6)
            for ln in e["lines"]
        )
        assert radii == sorted([cfg.control.r, cfg.control.R])  # centred on the robot
        assert e["texts"][0]["text"] == str(r.id)
    # Graph: at each update the lines are exactly the pairs with ψ > 0 at the true poses of
    # that frame, thicker where ψ is larger.
    log = read_log(path)
    graph = [(ns, m) for t, ns, m in messages if t == "/scene/graph"]
    assert len(graph) >= 19
    c = cfg.control
    for ns, m in graph[:: max(1, len(graph) // 5)]:
        (entity,) = m["entities"]
        xy = []
        for r in cfg.robots:
            tp = log.robots[r.id].true_pose
            k = int(np.argmin(np.abs(tp.t - ns / 1e9)))
            xy.append([tp.x[k], tp.y[k]])
        w = weight_matrix(np.array(xy), c.rho1, c.rho2)
        expect = sorted(float(w[a, b]) for a in range(3) for b in range(a + 1, 3) if w[a, b] > 0)
        assert len(entity["lines"]) == len(expect) == 3  # a triangle well inside ρ2
        thick = sorted(ln["thickness"] for ln in entity["lines"])
        assert thick == pytest.approx([0.005 + 0.03 * min(p, 1.0) for p in expect])
        meta = {kv["key"]: kv["value"] for kv in entity["metadata"]}
        assert int(meta["edges"]) == 3 and float(meta["lambda2"]) > 0


def test_metadata_says_when_where_and_which_code(tmp_path: Path) -> None:
    path = _simulated_log(tmp_path)
    with path.open("rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    exp = meta["experiment"]
    from datetime import datetime

    start = datetime.fromisoformat(exp["start_time_utc"].replace("Z", "+00:00"))
    end = datetime.fromisoformat(meta["experiment_end"]["end_time_utc"].replace("Z", "+00:00"))
    assert 0 <= (end - start).total_seconds() < 600
    assert abs(int(exp["start_time_unix_ns"]) / 1e9 - start.timestamp()) < 1e-3
    assert exp["host"]
    assert exp["fiedler_version"] not in ("", "unknown")
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True,
                          text=True, check=False)
    if head.returncode == 0:
        assert exp["git_revision"] == head.stdout.strip()
        assert exp["git_dirty"] in ("true", "false")
    else:
        assert exp["git_revision"] == "unknown"


def test_git_revision_is_unknown_without_git(monkeypatch: pytest.MonkeyPatch) -> None:
    """No git on PATH: the log is written anyway and says "unknown"."""
    from fiedler.agent.log import layout

    layout._git_revision.cache_clear()
    monkeypatch.setenv("PATH", "/nonexistent")
    try:
        prov = layout.provenance()
    finally:
        layout._git_revision.cache_clear()
    assert prov["git_revision"] == "unknown" and prov["git_dirty"] == "unknown"


@pytest.mark.e2e
def test_every_foxglove_message_of_a_recorded_log_validates(tmp_path: Path) -> None:
    """`fiedler run` (real processes, Zenoh, the recorder): the same conformance."""
    out = tmp_path / "run.mcap"
    argv = [sys.executable, "-m", "fiedler.agent.cli", "run", str(CONFIGS / "runtime_three.yaml"),
            "--out", str(out), "--fleet", f"t{uuid.uuid4().hex[:10]}", "--no-status",
            "--clock", "lockstep", "--duration", "2", "--no-report"]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    checked, errors, messages = foxglove_messages(out)
    assert errors == []
    assert checked["foxglove.PoseInFrame"] >= 0.9 * 2 * 3 * 200  # pose and true_pose
    assert checked["foxglove.FrameTransforms"] >= 0.9 * 3 * 200
    assert checked["foxglove.SceneUpdate"] >= 1 + 15
    assert checked["foxglove.Log"] >= 1  # at least the recorder's "stop"
    assert any(m["kind"] == "stop" for t, _, m in messages if t == "/events")
    # The recorder says when t = 0 was in wall-clock time: between opening and closing.
    with out.open("rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    t0 = int(meta["time_zero"]["t0_time_unix_ns"])
    assert int(meta["experiment"]["start_time_unix_ns"]) <= t0
    assert t0 <= int(meta["experiment_end"]["end_time_unix_ns"])
    assert meta["time_zero"]["t0_how"] == "publication time of frame 0"  # lockstep
    assert read_log(out).metadata["t0_time_utc"] == meta["time_zero"]["t0_time_utc"]


def test_fiedler_messages_validate_against_the_schemas_the_file_registers(tmp_path: Path) -> None:
    """Our own channels keep their promise too: each message matches its registered schema."""
    path = _simulated_log(tmp_path)
    checked: Counter[str] = Counter()
    errors: list[str] = []
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if schema is None or not schema.name.startswith("fiedler."):
                continue
            validator = jsonschema.Draft202012Validator(json.loads(schema.data))
            checked[schema.name] += 1
            errors += [f"{channel.topic}: {e.message}"
                       for e in validator.iter_errors(json.loads(message.data))][:3]
    assert errors == []
    assert {"fiedler.EstimatorState", "fiedler.Command", "fiedler.Diagnostics",
            "fiedler.FleetConnectivity"} <= set(checked)
