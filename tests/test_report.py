"""fiedler.agent.report: metrics from a synthetic log whose answers are known, and the PNGs.

Synthetic run at 10 Hz for 10 s (frames t = n/10, n = 0..100), ᾱ = 1, r = 0.4:
  robot 1: goal (1, 0); x = 0.2 (t − 2) on [2, 7], else clamped → error 1 − 0.2 (t − 2);
           within 5 cm from t = 6.8 s, final error 0; λ̂ = λ2 exactly.
  robot 2: goal (1, 1.1); same x, y = 1 → final error 0.1, never within 5 cm; λ̂ = 1.1 λ2.
  robot 3: no goal; still at (0, 2) until t = 6, then y = 2 + 0.03 (t − 6); λ̂ = 1.5 on
           t ∈ [4, 7), else λ2.
  λ2 = max(2 − 0.25 t, 0.5): < ᾱ first at t = 4.1, min 0.5 first at t = 6.0.
  d_min = 1.0 except 0.6 (robots 1–2) at t = 3.0. Everyone released at t = 2.0.
  The mocap pose is offset by +0.01 m in x from the logged truth: metrics must use the truth.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import pytest
from fiedler.agent.config import ExperimentConfig, parse_config
from fiedler.agent.log.reader import read_log
from fiedler.agent.log.writer import LogWriter
from fiedler.agent.report.write import write_report

RATE = 10.0
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def config() -> ExperimentConfig:
    return parse_config(
        {
            "name": "report-test",
            "rate_hz": RATE,
            "duration_s": 10.0,
            "control": {"alpha_bar": 1.0, "r": 0.4, "R": 0.7},
            "robots": [
                {"id": 1, "start": {"x": 0.0, "y": 0.0}, "goal": [1.0, 0.0]},
                {"id": 2, "start": {"x": 0.0, "y": 1.0}, "goal": [1.0, 1.1]},
                {"id": 3, "start": {"x": 0.0, "y": 2.0}},
            ],
        }
    )


def lambda2(t: float) -> float:
    return max(2.0 - 0.25 * t, 0.5)


def write_log(path: Path, d_dip: float = 0.6, n_frames: int = 101) -> None:
    cfg = config()
    with LogWriter(path, cfg, source="simulate", chunk_size=16 * 1024) as w:
        for n in range(n_frames):
            t = n / RATE
            lam = lambda2(t)
            released = t >= 2.0
            xs = min(max(0.2 * (t - 2.0), 0.0), 1.0)
            moving = 2.0 <= t < 7.0
            pos = {1: (xs, 0.0), 2: (xs, 1.0), 3: (0.0, 2.0 + 0.03 * max(t - 6.0, 0.0))}
            hat = {1: lam, 2: 1.1 * lam, 3: 1.5 if 4.0 <= t < 7.0 else lam}
            v = {1: 0.2 if moving else 0.0, 2: 0.2 if moving else 0.0, 3: 0.03 if t >= 6.0 else 0.0}
            for rid in (1, 2, 3):
                x, y = pos[rid]
                w.pose(t, rid, x, y, 0.0, truth=True)
                w.pose(t, rid, x + 0.01, y, 0.0)
                w.estimator(t, rid, [0.0, 0.0, 0.0, 0.0, 0.0], hat[rid], released)
                w.command(t, rid, v[rid], 0.0)
                w.diagnostics(
                    t,
                    rid,
                    {
                        "lambda2_hat": hat[rid],
                        "released": released,
                        "beta2": -0.1 * rid * lam,
                        "n_neighbors": 2 if n < 50 else 1,
                    },
                )
            w.fleet(t, lam, 5.0, d_dip if n == 30 else 1.0, (1, 2))


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    base = tmp_path_factory.mktemp("report")
    write_log(base / "run.mcap")
    out = base / "out"
    return out, write_report(base / "run.mcap", out)


def test_metrics_lambda2_and_distance(report: tuple[Path, dict[str, Any]]) -> None:
    _, m = report
    assert m["lambda2"]["min"] == pytest.approx(0.5)
    assert m["lambda2"]["t_min"] == pytest.approx(6.0)
    assert m["lambda2"]["initial"] == pytest.approx(2.0)
    assert m["lambda2"]["final"] == pytest.approx(0.5)
    assert m["lambda2"]["t_first_below_alpha_bar"] == pytest.approx(4.1)
    assert m["d_min"]["min_m"] == pytest.approx(0.6)
    assert m["d_min"]["pair"] == [1, 2]
    assert m["d_min"]["t"] == pytest.approx(3.0)
    assert m["d_min"]["r_m"] == 0.4
    assert m["checks"] == {
        "lambda2_positive": True,
        "no_collision": True,
        "released": True,
        "log_complete": True,  # in-process writer, covers duration_s
        "estimator_overestimate_within_2s": False,  # robot 3: 3 s with λ̂ > ᾱ ≥ λ2
        "truncated": False,
    }


def test_metrics_formation(report: tuple[Path, dict[str, Any]]) -> None:
    _, m = report
    f = m["formation"]
    assert f["pose_source"] == "true_pose"
    r1, r2 = f["per_robot"]["1"], f["per_robot"]["2"]
    assert r1["final_error_m"] == pytest.approx(0.0, abs=1e-12)  # truth, not the offset mocap
    assert r1["max_error_m"] == pytest.approx(1.0)
    assert r1["time_within_5cm_s"] == pytest.approx(6.8)
    assert r2["final_error_m"] == pytest.approx(0.1)
    assert r2["max_error_m"] == pytest.approx((1.0 + 0.01) ** 0.5)
    assert r2["time_within_5cm_s"] is None
    assert "3" not in f["per_robot"]
    assert f["mean_final_error_m"] == pytest.approx(0.05)
    assert f["max_final_error_m"] == pytest.approx(0.1)
    assert f["time_all_within_5cm_s"] is None


def test_metrics_release_and_estimator(report: tuple[Path, dict[str, Any]]) -> None:
    _, m = report
    assert m["release_s"] == {
        "1": pytest.approx(2.0),
        "2": pytest.approx(2.0),
        "3": pytest.approx(2.0),
    }
    e = m["estimator"]
    assert e["motion_window_s"] == [pytest.approx(2.0), pytest.approx(10.0)]
    r1, r2, r3 = (e["per_robot"][k] for k in "123")
    assert r1["p95_rel_error_moving"] == pytest.approx(0.0, abs=1e-12)
    assert r2["p95_rel_error_moving"] == pytest.approx(0.1)
    assert r2["abs_error_at_release"] == pytest.approx(0.15)  # 0.1 · λ2(2) = 0.1 · 1.5
    assert r2["rel_error_at_release"] == pytest.approx(0.1)
    # robot 2: 1.1 λ2 > 1 ≥ λ2 for λ2 ∈ (1/1.1, 1], i.e. samples t = 4.0 .. 4.3
    assert r2["time_overestimate_s"] == pytest.approx(0.4)
    assert not r2["overestimate_flag"]
    assert r3["time_overestimate_s"] == pytest.approx(3.0)  # t = 4.0 .. 6.9
    assert r3["overestimate_flag"]
    assert e["any_overestimate_flag"]


def test_metrics_no_goal_robot(report: tuple[Path, dict[str, Any]]) -> None:
    _, m = report
    assert list(m["no_goal_robots"]) == ["3"]
    r3 = m["no_goal_robots"]["3"]
    assert r3["t_lambda2_below_alpha_bar"] == pytest.approx(4.1)
    assert r3["t_estimate_below_alpha_bar"] == pytest.approx(7.0)
    assert r3["displacement_before_m"] == pytest.approx(0.0)
    assert r3["t_first_moves_s"] == pytest.approx(6.4)  # 0.03 (t − 6) > 1 cm
    assert r3["reaction_lag_s"] == pytest.approx(2.3)
    assert r3["final_displacement_m"] == pytest.approx(0.12)
    assert r3["path_length_m"] == pytest.approx(0.12)
    assert r3["start_position"] == [0.0, 2.0]


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def test_pngs_and_metrics_json(report: tuple[Path, dict[str, Any]]) -> None:
    out, m = report
    expected = [
        "trajectories.png",
        "lambda2.png",
        "estimator_error.png",
        "min_distance.png",
        "formation_error.png",
        "commands.png",
        "beta2_neighbors.png",
        "graph_snapshots.png",
        "health.png",
        "no_goal_robot_3.png",
    ]
    assert m["plots"] == expected
    for name in expected:
        path = out / name
        width, height = png_size(path)
        assert width >= 600 and height >= 400
        assert path.stat().st_size > 15_000  # a plot with content, not an empty canvas
    on_disk = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert on_disk == m


def test_collision_and_truncated_flags(tmp_path: Path) -> None:
    path = tmp_path / "crash.mcap"
    write_log(path, d_dip=0.3)
    data = path.read_bytes()
    # Cut inside the data (the summary repeats the ~25 kB of official schemas at the end).
    (tmp_path / "cut.mcap").write_bytes(data[: int(len(data) * 0.5)])
    log = read_log(tmp_path / "cut.mcap")
    assert log.truncated
    m = write_report(log, tmp_path / "out")
    assert m["checks"]["no_collision"] is False
    assert m["checks"]["truncated"] is True
    assert m["truncated"] is True
    assert m["t_end_s"] < 10.0
    assert (tmp_path / "out" / "metrics.json").is_file()
