"""Issue 18: `fiedler layout` writes a Foxglove layout whose every panel shows something.

There is no display here, so the layout JSON is checked against what a real log holds: a
`fiedler simulate` MCAP (the console entry point, in this process), read with the stock `mcap`
reader as Foxglove reads it. Every topic a panel names must be a channel of that file; every
Plot path must be a numeric field of its channel's JSON Schema and carry numbers in its
messages; the 3D panel's topics must carry the Foxglove schemas it renders, with every frame
they use reachable from `world` through /tf; the Log panel's topic must be foxglove.Log. Each
check is a function returning its findings, and test_the_checks_catch_a_broken_layout shows
each one fails on a renamed topic or field.
"""

from __future__ import annotations

import copy
import json
import re
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from fiedler.agent.cli.main import main
from fiedler.agent.config import ExperimentConfig, load_config
from fiedler.agent.log.foxglove_layout import config_layout, foxglove_layout
from mcap.reader import make_reader

REPO = Path(__file__).resolve().parents[1]
FORMATION = REPO / "configs" / "formation.yaml"
THREE = REPO / "tests" / "configs" / "runtime_three.yaml"

# Foxglove's message-path grammar (Lichtblick packages/message-path/src/grammar.ne): a topic of
# slash-separated ids, then `.field` parts. Ids are [a-zA-Z0-9_-]; anything else needs quoting.
PLOT_PATH = re.compile(r"^((?:/[A-Za-z0-9_-]+)+)((?:\.[A-Za-z0-9_-]+)+)$")
PANEL_TYPES = {"3D", "Plot", "RosOut"}  # the Log panel's type id is still "RosOut"
RENDERED_3D = {"foxglove.SceneUpdate", "foxglove.PoseInFrame", "foxglove.FrameTransforms"}


@dataclass
class Log:
    """What Foxglove sees of an MCAP: each topic's schema (name, JSON Schema) and messages."""

    schemas: dict[str, tuple[str, dict[str, Any]]] = field(default_factory=dict)
    messages: dict[str, list[dict[str, Any]]] = field(default_factory=dict)


def read(path: Path) -> Log:
    log = Log()
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            assert schema is not None and schema.encoding == "jsonschema"
            assert channel.message_encoding == "json"
            log.schemas[channel.topic] = (schema.name, json.loads(schema.data))
            log.messages.setdefault(channel.topic, []).append(json.loads(message.data))
    return log


def simulate(config: Path, out: Path) -> Log:
    """A short `fiedler simulate CONFIG` through the console entry point."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sys, "argv", ["fiedler", "simulate", str(config), "--duration", "2",
                                 "--no-report", "--out", str(out), "-q"])
        with pytest.raises(SystemExit) as exc:
            main()
    # 1 would be a verdict on a 2 s run; the log is written either way
    assert exc.value.code in (0, 1) and out.is_file()
    return read(out)


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Log]:
    tmp = tmp_path_factory.mktemp("layout_logs")
    return {"formation": simulate(FORMATION, tmp / "formation.mcap"),
            "three": simulate(THREE, tmp / "three.mcap")}


@pytest.fixture(scope="module")
def configs() -> dict[str, ExperimentConfig]:
    return {"formation": load_config(FORMATION), "three": load_config(THREE)}


# --------------------------------------------------------------------------- reading a layout
def is_reference_line(value: str) -> bool:
    """A numeric path is a constant, drawn as a horizontal line (Plot's reference lines)."""
    try:
        float(value)
    except ValueError:
        return False
    return True


def panels(layout: dict[str, Any], kind: str) -> dict[str, dict[str, Any]]:
    return {k: v for k, v in layout["configById"].items() if k.split("!", 1)[0] == kind}


def plot_paths(layout: dict[str, Any]) -> Iterator[tuple[str, str]]:
    """(panel id, path) of every Plot series that reads a topic."""
    for pid, cfg in panels(layout, "Plot").items():
        for p in cfg["paths"]:
            if not is_reference_line(p["value"]):
                yield pid, p["value"]


def topics_named(layout: dict[str, Any]) -> dict[str, str]:
    """Every topic a panel reads → the first panel naming it."""
    named: dict[str, str] = {}
    for pid, cfg in panels(layout, "3D").items():
        for topic in cfg["topics"]:
            named.setdefault(topic, pid)
    for pid, path in plot_paths(layout):
        m = PLOT_PATH.match(path)
        named.setdefault(m.group(1) if m else path, pid)
    for pid, cfg in panels(layout, "RosOut").items():
        named.setdefault(cfg["topicToRender"], pid)
    return named


def leaves(node: Any) -> Iterator[str]:
    if isinstance(node, str):
        yield node
        return
    assert set(node) <= {"first", "second", "direction", "splitPercentage"}, node
    assert node["direction"] in ("row", "column") and 0 < node["splitPercentage"] < 100
    yield from leaves(node["first"])
    yield from leaves(node["second"])


# --------------------------------------------------------------------------- the checks
def missing_topics(layout: dict[str, Any], log: Log) -> list[str]:
    return [f"{pid}: {topic} is not in the log" for topic, pid in topics_named(layout).items()
            if topic not in log.schemas]


def plot_field_problems(layout: dict[str, Any], log: Log) -> list[str]:
    """Each Plot path must parse, name a numeric field of its topic's schema, and that field
    must hold a number in the log's messages (not only nulls)."""
    out = []
    for pid, path in plot_paths(layout):
        m = PLOT_PATH.match(path)
        if not m:
            out.append(f"{pid}: {path} is not a plain message path")
            continue
        topic, fields = m.group(1), m.group(2).lstrip(".").split(".")
        if topic not in log.schemas:
            out.append(f"{pid}: {path}: no topic {topic}")
            continue
        node: dict[str, Any] | None = log.schemas[topic][1]
        for name in fields:
            node = (node or {}).get("properties", {}).get(name)
        types = (node or {}).get("type", [])
        if not {"number", "integer"} & set([types] if isinstance(types, str) else types):
            out.append(f"{pid}: {path}: no numeric field in schema {log.schemas[topic][0]}")
            continue
        values = []
        for msg in log.messages[topic]:
            value: Any = msg
            for name in fields:
                value = value.get(name) if isinstance(value, dict) else None
            values.append(value)
        if not any(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
            out.append(f"{pid}: {path}: no message of {topic} holds a number there")
    return out


def three_d_problems(layout: dict[str, Any], log: Log) -> list[str]:
    """The 3D panel follows `world`; each topic carries a schema it renders and is visible;
    every frame those messages use is `world` or a frame /tf hangs on `world`."""
    out = []
    tf_children = {t["child_frame_id"] for topic, (name, _) in log.schemas.items()
                   if name == "foxglove.FrameTransforms" for msg in log.messages[topic]
                   for t in msg["transforms"] if t["parent_frame_id"] == "world"}
    for pid, cfg in panels(layout, "3D").items():
        if cfg["followTf"] != "world":
            out.append(f"{pid}: follows {cfg['followTf']!r}, not the world frame")
        for topic, settings in cfg["topics"].items():
            if topic not in log.schemas:
                continue  # missing_topics names it
            name = log.schemas[topic][0]
            if name not in RENDERED_3D:
                out.append(f"{pid}: {topic} carries {name}, which the 3D panel does not draw")
            if not settings.get("visible"):
                out.append(f"{pid}: {topic} is hidden (both apps default a topic to hidden)")
            for msg in log.messages[topic]:
                frames = [e["frame_id"] for e in msg.get("entities", [])]
                frames += [msg["frame_id"]] if "frame_id" in msg else []
                for frame in set(frames) - tf_children - {"world"}:
                    out.append(f"{pid}: {topic} draws in frame {frame!r}, which /tf lacks")
                    break
    return out


def scene_problems(layout: dict[str, Any], log: Log, robot_ids: list[int]) -> list[str]:
    """The 3D panel shows every robot's pose, its r/R circles and the communication graph."""
    shown = {t for cfg in panels(layout, "3D").values() for t in cfg["topics"] if t in log.schemas}
    entities = {(e["id"], e["frame_id"], e["frame_locked"], len(e["lines"]))
                for t in shown for msg in log.messages[t] for e in msg.get("entities", [])}
    out = [f"robot {rid}: no r/R circles shown" for rid in robot_ids
           if (f"robot_{rid}", f"robot_{rid}", True, 2) not in entities]
    if not any(e[0] == "graph" for e in entities):
        out.append("no communication graph shown")
    poses = {t for t in shown if log.schemas[t][0] == "foxglove.PoseInFrame"}
    out += [f"robot {rid}: pose not shown" for rid in robot_ids
            if f"/robots/{rid}/pose" not in poses]
    return out


def log_panel_problems(layout: dict[str, Any], log: Log) -> list[str]:
    out = []
    logs_ = panels(layout, "RosOut")
    if len(logs_) != 1:
        out.append(f"{len(logs_)} Log panels")
    for pid, cfg in logs_.items():
        topic = cfg["topicToRender"]
        name = log.schemas.get(topic, ("absent", {}))[0]
        if name != "foxglove.Log":
            out.append(f"{pid}: {topic} is {name}, not foxglove.Log")
        elif not log.messages[topic]:
            out.append(f"{pid}: {topic} holds no event")
    return out


def series_per_robot(layout: dict[str, Any], panel: str, kind: str) -> list[int]:
    """Robot ids of the series of `panel` reading /robots/<id>/<kind>, in order."""
    out = []
    for p in layout["configById"][panel]["paths"]:
        m = re.match(rf"^/robots/(\d+)/{kind}\.", p["value"])
        if m:
            out.append(int(m.group(1)))
    return out


# --------------------------------------------------------------------------- tests
@pytest.mark.parametrize("name", ["formation", "three"])
def test_the_layout_is_foxglove_layout_json(configs: dict[str, ExperimentConfig],
                                            name: str) -> None:
    layout = json.loads(json.dumps(config_layout(configs[name]), allow_nan=False))
    assert {"configById", "globalVariables", "userNodes", "playbackConfig", "layout"} <= \
        set(layout)
    assert sorted(leaves(layout["layout"])) == sorted(layout["configById"])
    assert {pid.split("!", 1)[0] for pid in layout["configById"]} == PANEL_TYPES
    assert len(panels(layout, "Plot")) == 4 and len(panels(layout, "3D")) == 1
    for cfg in panels(layout, "Plot").values():
        assert cfg["xAxisVal"] == "timestamp" and cfg["paths"]
        for p in cfg["paths"]:
            assert p["enabled"] is True and p["timestampMethod"] == "receiveTime", p


@pytest.mark.parametrize("name", ["formation", "three"])
def test_every_topic_the_layout_names_is_in_a_simulated_log(
        logs: dict[str, Log], configs: dict[str, ExperimentConfig], name: str) -> None:
    layout = config_layout(configs[name])
    assert missing_topics(layout, logs[name]) == []
    assert len(topics_named(layout)) >= 4 + 3 * len(configs[name].robots)


@pytest.mark.parametrize("name", ["formation", "three"])
def test_every_plot_path_is_a_numeric_field_of_its_schema_and_messages(
        logs: dict[str, Log], configs: dict[str, ExperimentConfig], name: str) -> None:
    layout = config_layout(configs[name])
    assert plot_field_problems(layout, logs[name]) == []
    paths = {p for _, p in plot_paths(layout)}
    assert {"/fleet/connectivity.lambda2", "/fleet/connectivity.d_min"} <= paths


def test_the_3d_panel_shows_foxglove_topics_in_frames_tf_provides(
        logs: dict[str, Log], configs: dict[str, ExperimentConfig]) -> None:
    layout = config_layout(configs["formation"])
    log = logs["formation"]
    assert three_d_problems(layout, log) == []
    assert scene_problems(layout, log, configs["formation"].robot_ids) == []
    shown = panels(layout, "3D")["3D!fleet"]["topics"]
    assert {log.schemas[t][0] for t in shown} == {"foxglove.SceneUpdate", "foxglove.PoseInFrame"}


def test_the_log_panel_reads_the_foxglove_log_topic(
        logs: dict[str, Log], configs: dict[str, ExperimentConfig]) -> None:
    layout = config_layout(configs["formation"])
    assert log_panel_problems(layout, logs["formation"]) == []
    assert panels(layout, "RosOut")["RosOut!events"]["minLogLevel"] == 1  # every level shown


@pytest.mark.parametrize("name", ["formation", "three"])
def test_one_series_per_robot_of_the_config(logs: dict[str, Log],
                                            configs: dict[str, ExperimentConfig],
                                            name: str) -> None:
    cfg = configs[name]
    layout = config_layout(cfg)
    ids = cfg.robot_ids
    assert len(ids) == {"formation": 6, "three": 3}[name]
    assert series_per_robot(layout, "Plot!lambda2", "estimator") == ids
    assert series_per_robot(layout, "Plot!v", "command") == ids
    assert series_per_robot(layout, "Plot!omega", "command") == ids
    poses = [t for t in layout["configById"]["3D!fleet"]["topics"] if t.endswith("/pose")]
    assert poses == [f"/robots/{i}/pose" for i in ids]
    assert scene_problems(layout, logs[name], ids) == []
    # a robot keeps one colour in every panel
    colour = {}
    for pid in ("Plot!lambda2", "Plot!v", "Plot!omega"):
        for p in layout["configById"][pid]["paths"]:
            m = re.match(r"^/robots/(\d+)/", p["value"])
            if m:
                assert colour.setdefault(int(m.group(1)), p["color"]) == p["color"]
    arrows = {int(t.split("/")[2]): s["color"]
              for t, s in layout["configById"]["3D!fleet"]["topics"].items() if "pose" in t}
    assert arrows == colour


def test_reference_lines_are_the_config_limits(configs: dict[str, ExperimentConfig]) -> None:
    cfg = configs["formation"]
    layout = config_layout(cfg)

    def lines(pid: str) -> list[float]:
        return [float(p["value"]) for p in layout["configById"][pid]["paths"]
                if is_reference_line(p["value"])]

    assert lines("Plot!lambda2") == [cfg.control.alpha_bar]
    assert lines("Plot!d_min") == [cfg.control.r, cfg.control.R]
    assert lines("Plot!v") == [cfg.limits.v_max, -cfg.limits.v_max]
    assert lines("Plot!omega") == [cfg.limits.omega_max, -cfg.limits.omega_max]
    bare = foxglove_layout([1, 2])  # no limit given, no line drawn
    assert all(not lines_ for lines_ in (
        [p for p in c["paths"] if is_reference_line(p["value"])]
        for c in panels(bare, "Plot").values()))


def test_the_3d_view_holds_the_arena(configs: dict[str, ExperimentConfig]) -> None:
    cfg = configs["three"]
    cam = config_layout(cfg)["configById"]["3D!fleet"]["cameraState"]
    xs = [v for r in cfg.robots for v in (r.start.x, r.goal[0])]  # type: ignore[index]
    ys = [v for r in cfg.robots for v in (r.start.y, r.goal[1])]  # type: ignore[index]
    cx, cy, _ = cam["targetOffset"]
    half = cam["distance"] / 2  # orthographic: the view's height in metres
    assert cam["perspective"] is False and cam["phi"] == 0
    assert all(abs(x - cx) + cfg.control.R <= half for x in xs)
    assert all(abs(y - cy) + cfg.control.R <= half for y in ys)


def test_bad_robot_ids_are_refused() -> None:
    for ids in ([], [1, 1], [0, 1]):
        with pytest.raises(ValueError, match="robot id"):
            foxglove_layout(ids)


def test_the_checks_catch_a_broken_layout(logs: dict[str, Log],
                                          configs: dict[str, ExperimentConfig]) -> None:
    """Each check fails when a topic or field is renamed: none of them passes vacuously."""
    log, good = logs["formation"], config_layout(configs["formation"])

    def broken(edit: Any) -> dict[str, Any]:
        layout = copy.deepcopy(good)
        edit(layout["configById"])
        return layout

    def rename_path(old: str, new: str) -> Any:
        def edit(c: dict[str, Any]) -> None:
            for cfg in c.values():
                for p in cfg.get("paths", []):
                    p["value"] = p["value"].replace(old, new)
        return edit

    def move_topic(pid: str, old: str, new: str) -> Any:
        def edit(c: dict[str, Any]) -> None:
            c[pid]["topics"][new] = c[pid]["topics"].pop(old)
        return edit

    lam = broken(rename_path("/fleet/connectivity.lambda2", "/fleet/connectivity.lambda_2"))
    assert plot_field_problems(lam, log) == [
        "Plot!lambda2: /fleet/connectivity.lambda_2: no numeric field in schema "
        "fiedler.FleetConnectivity"]
    cmd = broken(rename_path("/robots/3/command", "/robots/3/cmd"))
    assert missing_topics(cmd, log) == ["Plot!v: /robots/3/cmd is not in the log"]
    pair = broken(rename_path(".d_min", ".d_min_pair"))  # an array, not a number
    assert len(plot_field_problems(pair, log)) == 1
    quoted = broken(rename_path("/robots/1/estimator", "/robots/1/estimator state"))
    assert "not a plain message path" in plot_field_problems(quoted, log)[0]
    scene = broken(move_topic("3D!fleet", "/scene", "/robots/1/estimator"))
    assert three_d_problems(scene, log) == [
        "3D!fleet: /robots/1/estimator carries fiedler.EstimatorState, which the 3D panel "
        "does not draw"]
    assert scene_problems(scene, log, [1, 2, 3, 4, 5, 6])[:2] == [
        "robot 1: no r/R circles shown", "robot 2: no r/R circles shown"]
    graph = broken(lambda c: c["3D!fleet"]["topics"].pop("/scene/graph"))
    assert scene_problems(graph, log, [1, 2, 3, 4, 5, 6]) == ["no communication graph shown"]
    hidden = broken(lambda c: c["3D!fleet"]["topics"]["/scene"].update(visible=False))
    assert len(three_d_problems(hidden, log)) == 1
    frame = broken(lambda c: c["3D!fleet"].update(followTf="map"))
    assert "not the world frame" in three_d_problems(frame, log)[0]
    events = broken(lambda c: c["RosOut!events"].update(topicToRender="/fleet/connectivity"))
    assert log_panel_problems(events, log) == [
        "RosOut!events: /fleet/connectivity is fiedler.FleetConnectivity, not foxglove.Log"]
    untf = copy.deepcopy(log)
    for msg in untf.messages["/tf"]:
        msg["transforms"] = [t for t in msg["transforms"] if t["child_frame_id"] != "robot_2"]
    assert three_d_problems(good, untf) == [
        "3D!fleet: /scene draws in frame 'robot_2', which /tf lacks"]


# --------------------------------------------------------------------------- the command
@pytest.fixture
def run_cli(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
            tmp_path: Path):
    """fiedler ARGS through the console entry point, in tmp_path: (exit code, stdout, stderr)."""
    monkeypatch.chdir(tmp_path)

    def run(*args: str) -> tuple[int, str, str]:
        monkeypatch.setattr(sys, "argv", ["fiedler", *args])
        with pytest.raises(SystemExit) as exc:
            main()
        out, err = capsys.readouterr()
        code = exc.value.code
        return (code if isinstance(code, int) else 1), out, err

    return run


def test_layout_out_writes_the_json_of_the_config(run_cli, tmp_path: Path,
                                                  configs: dict[str, ExperimentConfig]) -> None:
    code, out, err = run_cli("layout", "--out", "views/fleet.json")
    assert code == 0 and err == ""
    written = json.loads((tmp_path / "views" / "fleet.json").read_text(encoding="utf-8"))
    assert written == config_layout(configs["formation"])  # default: configs/formation.yaml
    assert out.startswith("wrote views/fleet.json: Foxglove layout for formation (6 robots")
    assert "Import from file" in out

    code, out, _ = run_cli("layout", str(THREE), "-o", "-")
    assert code == 0
    assert json.loads(out) == config_layout(configs["three"])


def test_layout_default_file_and_quiet(run_cli, tmp_path: Path) -> None:
    code, out, err = run_cli("layout", "formation", "-q")
    assert (code, out, err) == (0, "", "")
    layout = json.loads((tmp_path / "fiedler-layout.json").read_text(encoding="utf-8"))
    assert series_per_robot(layout, "Plot!v", "command") == [1, 2, 3, 4, 5, 6]


@pytest.mark.parametrize("args, fragments", [
    (("layout", "nope.yaml"), ("nope.yaml: no such file", "fiedler config list")),
    (("layout", "bad.yaml"), ("bad.yaml",)),
    (("layout", "--out", "."), ("--out .: is a directory",)),
])
def test_layout_bad_input_is_one_line(run_cli, tmp_path: Path, args: tuple[str, ...],
                                      fragments: tuple[str, ...]) -> None:
    (tmp_path / "bad.yaml").write_text("name: x\nrobots: [{id: 1}]\n", encoding="utf-8")
    code, out, err = run_cli(*args)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and out == "" and len(lines) == 1, err
    assert lines[0].startswith("error: ") and "Traceback" not in err
    for f in fragments:
        assert f in lines[0], lines[0]
    assert not (tmp_path / "fiedler-layout.json").exists()


def test_layout_help_reads_well(run_cli) -> None:
    code, out, _ = run_cli("layout", "--help")
    assert code == 0
    text = " ".join(out.split())
    assert text.startswith("Usage: fiedler layout [OPTIONS] [CONFIG]")
    for needed in ("Foxglove and Lichtblick", '"Layouts → Import from file"', "MCAP log",
                   "--live 8765", "ws://127.0.0.1:8765", "-o, --out FILE.json",
                   "default: fiedler-layout.json", "default: formation", "-q, --quiet"):
        assert needed in text, needed
    body = [p for p in out.split("Arguments:")[0].split("\n\n")[1:] if p.strip()]
    assert len(body) == 2 and all(p.strip().endswith(".") for p in body), body
    code, out, _ = run_cli("--help")  # the command list: its whole sentence, not cut short
    assert "layout Write a Foxglove layout for CONFIG's robots, which Foxglove and Lichtblick " \
        "import." in " ".join(out.replace("│", " ").split())
