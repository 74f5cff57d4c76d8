"""Honest verdicts: a collision, a disconnection, an incomplete log or a start state outside the
paper's assumptions is never reported as a clean result, and the exit code says so."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml
from fiedler.agent.cli.main import app
from fiedler.agent.config import ConfigError, parse_config
from fiedler.agent.log.reader import read_log
from fiedler.agent.log.writer import LogWriter
from fiedler.agent.report.metrics import compute_metrics
from typer.testing import CliRunner

FIEDLER = [sys.executable, "-m", "fiedler.agent.cli"]

COLLIDE: dict[str, Any] = {
    "name": "collide",
    "description": "two robots swap places head-on with the avoidance term off (k_a = 0)",
    "robots": [
        {"id": 1, "start": {"x": 0.0, "y": 0.0, "theta_deg": 0}, "goal": [1.6, 0.0]},
        {"id": 2, "start": {"x": 1.6, "y": 0.0, "theta_deg": 180}, "goal": [0.0, 0.0]},
    ],
    "control": {"k_c": 1.0, "k_f": 1.0, "k_a": 0.0, "rho1": 0.7, "rho2": 2.3, "R": 0.7, "r": 0.4},
    "release": {"hold_s": 0.5},
    "duration_s": 8.0,
}
SPLIT: dict[str, Any] = {
    "name": "split",
    "description": "two robots drive apart with the connectivity term off (k_c = 0)",
    "robots": [
        {"id": 1, "start": {"x": 0.0, "y": 0.0, "theta_deg": 180}, "goal": [-2.0, 0.0]},
        {"id": 2, "start": {"x": 1.0, "y": 0.0, "theta_deg": 0}, "goal": [3.0, 0.0]},
    ],
    "control": {"k_c": 0.0, "k_f": 1.0, "k_a": 0.1, "rho1": 0.7, "rho2": 2.3, "R": 0.7, "r": 0.4},
    "release": {"hold_s": 0.5},
    "duration_s": 12.0,
}


def write_yaml(path: Path, data: dict[str, Any]) -> Path:
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


def three(**over: Any) -> dict[str, Any]:
    robots = [
        {"id": 1, "start": {"x": 0.0, "y": 0.0}},
        {"id": 2, "start": {"x": 1.0, "y": 0.0}},
        {"id": 3, "start": {"x": 2.0, "y": 0.0}},
    ]
    data: dict[str, Any] = {"name": "t", "robots": robots}
    data.update(over)
    return data


# -- config load refuses start states outside the paper's assumptions ----------------------


def test_config_refuses_two_robots_closer_than_r() -> None:
    data = three()
    data["robots"][2]["start"] = {"x": 1.1, "y": 0.2}  # 0.224 m from robot 2, r = 0.4 m
    with pytest.raises(ConfigError, match=r"robots 2 and 3 start 0\.224 m apart.*r = 0\.4"):
        parse_config(data)
    data["robots"][2]["start"] = {"x": 1.0, "y": 0.0}  # the same point
    with pytest.raises(ConfigError, match=r"robots 2 and 3 start 0\.000 m apart"):
        parse_config(data)


def test_config_refuses_a_disconnected_start_graph() -> None:
    data = three()
    data["robots"][2]["start"] = {"x": 4.0, "y": 0.0}  # 3 m from robot 2, rho2 = 2.3 m
    with pytest.raises(ConfigError, match=r"disconnected.*robots \[1, 2\] cannot reach .*\[3\]"):
        parse_config(data)
    data["robots"][2]["start"] = {"x": 3.2, "y": 0.0}  # 2.2 m < rho2: one chain, connected
    assert parse_config(data).robot_ids == [1, 2, 3]


def test_config_refuses_R_at_or_beyond_rho2() -> None:
    with pytest.raises(ConfigError, match=r"R \(2\.3\) must be < rho2 \(2\.3\)"):
        parse_config(three(control={"R": 2.3, "rho2": 2.3, "rho1": 0.7, "r": 0.4}))


def test_cli_names_the_robots_and_exits_2(tmp_path: Path) -> None:
    data = three()
    data["robots"][1]["start"] = {"x": 0.1, "y": 0.0}
    cfg = write_yaml(tmp_path / "bad.yaml", data)
    res = subprocess.run([*FIEDLER, "simulate", str(cfg), "--no-report"], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2
    assert "robots 1 and 2 start 0.100 m apart" in res.stderr
    assert "Traceback" not in res.stderr


# -- simulate / report exit non-zero on a failed check -------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize(("data", "failed"), [(COLLIDE, "no_collision"),
                                              (SPLIT, "lambda2_positive")])
def test_simulate_and_report_exit_1_on_collision_and_disconnection(
    tmp_path: Path, data: dict[str, Any], failed: str
) -> None:
    cfg = write_yaml(tmp_path / "c.yaml", data)
    out = tmp_path / "c.mcap"
    runner = CliRunner()
    res = runner.invoke(app, ["simulate", str(cfg), "--out", str(out), "--no-report"])
    assert res.exit_code == 1, res.output
    assert failed in res.output
    res = runner.invoke(app, ["report", str(out)])
    assert res.exit_code == 1, res.output
    assert f"{failed}: False" in res.output


def test_a_clean_simulation_exits_0(tmp_path: Path) -> None:
    cfg = write_yaml(tmp_path / "ok.yaml", {**COLLIDE, "control": {**COLLIDE["control"],
                                                                   "k_a": 0.1}})
    res = CliRunner().invoke(app, ["simulate", str(cfg), "--out", str(tmp_path / "ok.mcap"),
                                   "--no-report", "--duration", "3"])
    assert res.exit_code == 0, res.output


def synthetic_log(path: Path, *, frames: int, duration_s: float, lam: float = 2.0) -> None:
    cfg = parse_config({**COLLIDE, "duration_s": duration_s})
    with LogWriter(path, cfg, source="simulate") as w:
        for n in range(frames):
            t = n * cfg.dt
            for rid in (1, 2):
                w.pose(t, rid, 0.8 * (rid - 1), 0.0, 0.0)
                w.estimator(t, rid, [0.0] * 5, 2.0, True)
            w.fleet(t, lam, 1.0, 0.8, (1, 2))


def test_report_exits_1_on_a_log_that_covers_1_s_of_40_s(tmp_path: Path) -> None:
    log = tmp_path / "short.mcap"
    synthetic_log(log, frames=100, duration_s=40.0)
    m = compute_metrics(read_log(log))
    assert m["checks"]["log_complete"] is False
    assert m["completeness"]["covers_duration"] is False
    res = CliRunner().invoke(app, ["report", str(log)])
    assert res.exit_code == 1
    assert "log ends at 0.99 s of a 40.00 s experiment" in res.output
    full = tmp_path / "full.mcap"
    synthetic_log(full, frames=400, duration_s=4.0)
    assert CliRunner().invoke(app, ["report", str(full)]).exit_code == 0


def test_report_exits_1_on_a_truncated_log(tmp_path: Path) -> None:
    log = tmp_path / "full.mcap"
    synthetic_log(log, frames=400, duration_s=4.0)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log.read_bytes()[:-200])  # summary and footer gone: a killed writer
    res = CliRunner().invoke(app, ["report", str(cut)])
    assert res.exit_code == 1
    assert "truncated: True" in res.output


def test_lambda2_of_round_off_size_is_not_positive(tmp_path: Path) -> None:
    log = tmp_path / "split.mcap"
    synthetic_log(log, frames=400, duration_s=4.0, lam=1.9e-16)
    m = compute_metrics(read_log(log))
    assert m["checks"]["lambda2_positive"] is False
    assert m["verdict"]["clean"] is False
