"""End to end: `fiedler run` starts real OS processes on real Zenoh sessions (issue 3).

Every test uses its own fleet namespace and free ports, and waits on conditions with
deadlines (status records seen on a test-owned Zenoh session, /proc), never on blind sleeps.
"""

from __future__ import annotations

import math
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from e2e_support import (
    CONFIGS,
    finish,
    fleet_pids,
    lockstep_deviation,
    monitor_for_run,
    start_run,
    true_xy,
    wait_for,
)
from fiedler.agent.config import load_config
from fiedler.agent.log.reader import read_log
from fiedler.agent.net import wire

pytestmark = pytest.mark.e2e

FORMATION = CONFIGS / "runtime_three.yaml"
HOLD = CONFIGS / "runtime_hold.yaml"


# ----------------------------------------------------------------------------- tests


def test_lockstep_run_reaches_the_formation_and_equals_the_simulator(tmp_path: Path) -> None:
    """From the MCAP alone: λ2 > 0 always, d_min > r, goals within 5 cm; and the distributed
    lockstep run reproduces `simulator.simulate` (same config, seed; mocap noise 0)."""
    run = start_run(tmp_path, FORMATION, "--clock", "lockstep")
    rc = finish(run, 120)
    assert rc == 0, run.output()
    cfg = load_config(FORMATION)
    log = read_log(run.out)
    assert not log.truncated and log.source == "run"
    # The recorder is a best-effort observer (Zenoh drops to a slow subscriber rather than
    # stall the robots): compare every record it has at its own frame, and require that it
    # has nearly all of them.
    assert len(log.fleet) >= 0.98 * cfg.n_ticks
    assert np.all(log.fleet.lambda2 > 0.0)
    assert np.nanmin(log.fleet.d_min) > cfg.control.r
    for r in cfg.robots:
        p = log.robots[r.id].pose
        assert math.hypot(p.x[-1] - r.goal[0], p.y[-1] - r.goal[1]) < 0.05

    assert lockstep_deviation(log, cfg) < 1e-9
    assert (run.report_dir / "metrics.json").exists()


def test_sigkill_of_an_agent_is_survived_and_reported(tmp_path: Path) -> None:
    """Real-time clock. Its bridge zeros within the deadman, its neighbours see it leave and
    stop using it, every other process keeps running, and `run` exits non-zero naming it."""
    fleet_cfg = load_config(FORMATION)
    gen = monitor_for_run(tmp_path, FORMATION, "--duration", "7", "--no-report")
    try:
        mon, run = next(gen)
        wait_for(lambda: mon.status("agent-3").get("state") == "released", 40,
                 "agent 3 released")
        pids = fleet_pids(run.fleet)
        t_kill = time.monotonic()
        os.kill(pids["agent-3"], signal.SIGKILL)
        wait_for(lambda: mon.status("bridge-3").get("state") == "deadman", 5, "bridge-3 deadman")
        t_deadman = time.monotonic() - t_kill
        # peers_alive changes when the leave is seen, peers_used at the next tick after it.
        wait_for(lambda: all(3 not in mon.status(a).get("peers_alive", [3])
                             and 3 not in mon.status(a).get("peers_used", [3])
                             for a in ("agent-1", "agent-2")), 5,
                 "agents 1 and 2 to see agent 3 leave and stop using it")
        for a in ("agent-1", "agent-2"):
            assert mon.status(a)["counters"]["peers_left"] >= 1
            assert mon.status(a)["obstacles"] >= 1  # still avoided where it stopped
        alive = fleet_pids(run.fleet)
        assert "agent-3" not in alive
        assert {"agent-1", "agent-2", "bridge-1", "bridge-2", "bridge-3", "mocap",
                "record"} <= set(alive)
        rc = finish(run, 60)
    finally:
        gen.close()
    assert rc != 0
    summary = run.summary()
    assert [d["process"] for d in summary["died"]] == ["agent-3"]
    assert summary["exit_codes"]["agent-1"] == 0 and summary["exit_codes"]["bridge-3"] == 0
    # the deadman fired within deadman_s (+ the status period and scheduling slack)
    assert t_deadman < fleet_cfg.bridge.deadman_s + 1.0 / fleet_cfg.runtime.status_hz + 0.3
    b3 = summary["final_status"]["bridge-3"]
    assert b3["counters"]["deadman_trips"] >= 1
    # robot 3 stands still in the recorded truth after the kill; 1 and 2 keep moving to goals
    log = read_log(run.out)
    leave = [e.t for e in log.events if e.kind == "leave" and e.message == "agent 3 left"]
    assert leave, [e.message for e in log.events]
    t, xy = true_xy(log, 3)
    after = xy[t > leave[0] + fleet_cfg.bridge.deadman_s + 0.1]
    assert len(after) > 10 and np.ptp(after, axis=0).max() < 1e-9
    d1 = log.robots[1].diagnostics
    t1 = log.robots[1].diagnostics_t
    assert np.all(d1["n_neighbors"][t1 > leave[0] + 0.1] <= 1)
    assert "agent-3" in run.output()


def _garbage(keys: wire.KeySpace) -> list[tuple[str, bytes]]:
    head = {t: wire.HEADER.pack(wire.MAGIC, wire.VERSION, int(t)) for t in wire.MsgType}
    nan_pose = head[wire.MsgType.MOCAP_POSE] + (
        b"\x01\x00" + b"\x00" + (5).to_bytes(8, "little") + b"\x00" * 16 + b"\x00\x00\xf8\x7f" * 6)
    nan_cmd = head[wire.MsgType.COMMAND] + b"\x01\x00\x00" + b"\x00" * 16 + b"\x00" * 16 + (
        b"\x00\x00\x00\x00\x00\x00\xf8\x7f" * 2)
    junk = [b"", b"\x00", os.urandom(64), b"FD\x01", b"FD\x07\x01" + os.urandom(40),
            b"\xff" * 70_000, nan_pose, nan_cmd]
    out: list[tuple[str, bytes]] = []
    out += [(keys.mocap, j) for j in junk]
    for rid in ("1", "2", "3", "42", "0", "abc", "-1"):
        for key in (keys.out(rid), keys.cmd(rid), keys.truth(rid)):
            out += [(key, j) for j in junk]
    # well-formed records in the wrong place: wrong id in the body, unknown ids, wrong type
    cmd2 = wire.encode(wire.Command(2, 1, 1, 0.0, 0.0, 0.3, 1.0))
    pose5 = wire.encode(wire.MocapPose(1, 99, 0.0, 0.0, 5.0, 5.0, 0.0))
    out += [(keys.out(1), wire.encode_output(cmd2)),
            (keys.out(1), wire.encode(wire.Command(1, 1, 1, 0.0, 0.0, 0.3, 1.0))),  # bare
            (keys.out(1), wire.encode_output(
                wire.encode(wire.MocapPose(1, 1, 0.0, 0.0, 5.0, 5.0, 0.0)))),
            (keys.out(1), wire.encode_output(cmd2, cmd2)),
            (keys.mocap, wire.encode(wire.MocapPose(1, 99, 0.0, 0.0, 5.0, 5.0, 0.0))),  # bare
            (keys.mocap, wire.encode_mocap_frame([pose5, pose5])),  # robot 1 twice
            (keys.mocap, wire.encode_mocap_frame([nan_pose])),  # NaN, not flagged occluded
            (keys.mocap, wire.encode_mocap_frame([pose5])[:-1]),  # cut short
            (keys.mocap, wire.encode_mocap_frame([wire.encode(wire.MocapPose(
                42, 99, 0.0, 0.0, 5.0, 5.0, 0.0))])),  # no such robot
            (keys.out(9), b"x" * 10)]
    for proc in ("agent-1", "bridge-1", "mocap", "recorder", "zzz"):
        out += [(keys.status(proc), j) for j in junk]
    out += [(keys.estop, j) for j in junk]
    out += [(keys.ns + "/unknown/key", b"junk"), (keys.ns + "/mocap/1/extra", b"junk")]
    return out


def test_foreign_garbage_on_every_key_is_rejected_and_moves_nothing(tmp_path: Path) -> None:
    gen = monitor_for_run(tmp_path, HOLD, "--no-report")
    try:
        mon, run = next(gen)
        wait_for(lambda: mon.status("mocap").get("frame", -1) > 50, 40, "the run to start")
        messages = _garbage(mon.keys)
        for _ in range(20):
            for key, payload in messages:
                mon.session.put(key, payload)
            time.sleep(0.02)  # pace the flood over ~0.5 s of frames, not a wait-for-condition
        wait_for(lambda: all(mon.status(f"agent-{i}").get("rejects_total", 0) > 0
                             and mon.status(f"bridge-{i}").get("rejects_total", 0) > 0
                             for i in (1, 2, 3)), 10, "rejects counted by agents and bridges")
        rc = finish(run, 60)
    finally:
        gen.close()
    assert rc == 0, run.output()
    summary = run.summary()
    assert not summary["died"]
    assert summary["final_status"]["recorder"]["rejects_total"] > 0
    log = read_log(run.out)
    cfg = load_config(HOLD)
    for r in cfg.robots:
        _, xy = true_xy(log, r.id)
        drift = np.hypot(xy[:, 0] - r.start.x, xy[:, 1] - r.start.y).max()
        assert drift < 0.01, f"robot {r.id} moved {drift:.3f} m"
    assert np.all(log.fleet.lambda2 > 0)


def test_ctrl_c_stops_every_child_within_3_s_with_robots_zeroed(tmp_path: Path) -> None:
    gen = monitor_for_run(tmp_path, FORMATION, "--duration", "60")
    try:
        mon, run = next(gen)
        wait_for(lambda: mon.driving(1, 1e-3), 40, "robot 1 moving")
        children = fleet_pids(run.fleet)
        assert len(children) == 8
        t0 = time.monotonic()
        run.proc.send_signal(signal.SIGINT)
        wait_for(lambda: not fleet_pids(run.fleet), 3.0, "every child process to be gone")
        gone = time.monotonic() - t0
        rc = finish(run, 30)
    finally:
        gen.close()
    assert rc == 130
    assert gone < 3.0
    summary = run.summary()
    assert not summary["died"] and not summary["unclean_stop"], summary
    log = read_log(run.out)
    assert not log.truncated
    for rid in (1, 2, 3):
        cmd = log.robots[rid].command
        assert cmd.v[-1] == 0.0 and cmd.omega[-1] == 0.0
        assert summary["final_status"][f"bridge-{rid}"]["applied"] == [0.0, 0.0]


def test_lockstep_with_robots_out_of_reach_skips_their_views_and_equals_the_simulator(
    tmp_path: Path
) -> None:
    """A line of four, 1.6 m apart (ends 4.8 m): robot 1 stands beyond its reach
    max(ρ2, R) + 0.5 m = 2.8 m (+ 0.25 m) of robots 3 and 4, so its agent leaves their link-state
    views unparsed (issue 9), and the run still equals `simulate` to 1e-9."""
    import json

    import yaml

    robots = [{"id": i + 1, "start": {"x": 1.6 * i, "y": 0.0, "theta_deg": 90.0},
               "goal": [1.6 * i, 0.3]} for i in range(4)]
    data = {"name": "line_reach", "description": "four in a line, ends out of reach",
            "robots": robots, "rate_hz": 100, "duration_s": 4, "seed": 5,
            "release": {"hold_s": 1.0, "window_s": 1.0}}
    config = tmp_path / "line_reach.yaml"
    config.write_text(yaml.safe_dump(data, sort_keys=False))
    run = start_run(tmp_path, config, "--clock", "lockstep", "--no-report")
    rc = finish(run, 120)
    assert rc == 0, run.output()
    cfg = load_config(config)
    log = read_log(run.out)
    assert lockstep_deviation(log, cfg) < 1e-9
    status = json.loads((run.report_dir / "run.json").read_text())["final_status"]
    skipped = {r: status[f"agent-{r}"]["counters"]["views_skipped"] for r in (1, 2, 3, 4)}
    # At the start the ends have two peers out of reach (1: robots 3 and 4), the middle ones
    # one (2: robot 4); the connectivity term then draws the line together, so fewer later.
    assert skipped[1] > 0.5 * cfg.n_ticks and skipped[4] > 0.5 * cfg.n_ticks, skipped
    assert skipped[2] > 0 and skipped[3] > 0, skipped


def test_lockstep_with_states_every_third_frame_equals_the_simulator(tmp_path: Path) -> None:
    """state_every 3: agents send their states on frames 0, 3, 6, … and command on every
    frame; the lockstep run still equals `simulate` to 1e-9 (each agent waits for, and uses,
    its peers' state of the last sending frame), and each agent's Output stream carried a
    state on a third of its frames only (from the log: estimator records per robot)."""
    import yaml

    data = yaml.safe_load(FORMATION.read_text())
    data.update(name="every_third", state_every=3, duration_s=4)
    config = tmp_path / "every_third.yaml"
    config.write_text(yaml.safe_dump(data, sort_keys=False))
    run = start_run(tmp_path, config, "--clock", "lockstep", "--no-report")
    rc = finish(run, 120)
    assert rc == 0, run.output()
    cfg = load_config(config)
    log = read_log(run.out)
    assert lockstep_deviation(log, cfg) < 1e-9
    for rid in cfg.robot_ids:
        est, cmd = log.robots[rid].estimator, log.robots[rid].command
        assert len(cmd) >= 0.98 * cfg.n_ticks
        assert abs(len(est) - len(cmd) / 3) <= 2, (len(est), len(cmd))
