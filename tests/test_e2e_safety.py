"""Issue 10: watchdogs below every process that can move a robot, and no orphans.

Real `fiedler run` process trees on loopback Zenoh; each test kills or freezes one real process
and checks, from /proc and the recorded MCAP, that nothing keeps moving a robot.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from e2e_support import (
    CONFIGS,
    RecordTap,
    TruthTap,
    finish,
    fleet_pids,
    kill_fleet,
    monitor_for_run,
    true_xy,
    wait_for,
)
from fiedler.agent.config import load_config
from fiedler.agent.log.reader import read_log
from fiedler.agent.net import wire

FORMATION = CONFIGS / "runtime_three.yaml"
ORPHAN_BOUND_S = 3.0  # [s] issue 10: no child of a dead `fiedler run` survives this long


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGHUP], ids=["SIGKILL", "SIGHUP"])
def test_no_child_outlives_fiedler_run(tmp_path: Path, sig: signal.Signals) -> None:
    # --no-report: this is about orphans; the report (plots, animation) can take tens of
    # seconds on a loaded machine after the children are gone
    gen = monitor_for_run(tmp_path, FORMATION, "--duration", "60", "--no-report")
    try:
        mon, run = next(gen)
        wait_for(lambda: mon.driving(1, 1e-3), 40, "robot 1 moving")
        children = fleet_pids(run.fleet)
        assert len(children) == 8, children
        t0 = time.monotonic()
        run.proc.send_signal(sig)
        wait_for(lambda: not fleet_pids(run.fleet), ORPHAN_BOUND_S,
                 f"every child of the {sig.name}ed run to be gone")
        gone = time.monotonic() - t0
        rc = finish(run, 60)
        # the robots were zeroed on the way out: the last applied wheels of every bridge
        final = {p: mon.status(p) for p in ("bridge-1", "bridge-2", "bridge-3")}
    finally:
        gen.close()
        if "run" in locals():
            kill_fleet(run.fleet)  # orphans, if the test failed
    assert gone < ORPHAN_BOUND_S
    assert rc == (-signal.SIGKILL if sig == signal.SIGKILL else 130)
    for name, st in final.items():
        assert st.get("state") == "stopped", (name, st)
        assert st.get("applied") == [0.0, 0.0], (name, st)
    if sig == signal.SIGHUP:  # a clean stop in order: the log is finalized and has a report
        log = read_log(run.out)
        assert not log.truncated
        for rid in (1, 2, 3):
            t, _ = true_xy(log, rid)
            assert len(t) > 0
        assert run.summary()["outcome"] == "interrupted"
    assert not any(os.path.exists(f"/proc/{pid}") and _alive(pid) for pid in children.values())


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


# ----------------------------------------------------------------------------- dead bridge

BRIDGE_WATCHDOG_BOUND_S = 0.25  # [s] docs/runtime.md "Watchdogs": bridge death → wheels zero


def test_sigkill_of_a_bridge_zeroes_its_virtual_create_and_ends_the_run(tmp_path: Path) -> None:
    """The emulated Create, like a real one, keeps its last Drive Direct when its bridge dies:
    the orchestrator's watchdog must zero the wheels through the serial port within the bound,
    estop the fleet, keep the body in the world and end the run with an emergency (rc 1)."""
    gen = monitor_for_run(tmp_path, FORMATION, "--duration", "40", "--backend",
                          "virtual-create", "--no-report")
    tap = TruthTap()
    seen = RecordTap(wire.MsgType.MOCAP_POSE)  # the mocap's frames as the fleet hears them
    try:
        mon, run = next(gen)
        sub = mon.session.declare_subscriber(mon.keys.truth("*"), tap.on_sample)
        mocap_sub = mon.session.declare_subscriber(mon.keys.mocap, seen.on_sample)

        def fastest() -> tuple[int, float]:
            speeds = {rid: abs(tap.of(rid)[-1, 1]) if len(tap.of(rid)) else 0.0
                      for rid in (1, 2, 3)}
            rid = max(speeds, key=lambda r: speeds[r])
            return rid, speeds[rid]

        wait_for(lambda: fastest()[1] > 0.05, 60, "a robot driving at > 0.05 m/s")
        victim, v_before = fastest()
        pid = fleet_pids(run.fleet)[f"bridge-{victim}"]
        t_kill = time.monotonic()
        os.kill(pid, signal.SIGKILL)
        rc = finish(run, 60)
        sub.undeclare()
        mocap_sub.undeclare()
    finally:
        gen.close()
    assert rc == 1, run.output()
    summary = run.summary()
    assert summary["outcome"] == "emergency"
    [event] = summary["emergencies"]
    assert event["process"] == f"bridge-{victim}" and event["wheels_stopped"], event
    [estop] = summary["emergency_estops"]
    assert estop.startswith("estop engaged: acknowledged by bridges"), estop
    rows = tap.of(victim)
    after = rows[rows[:, 0] > t_kill]
    zero = after[(after[:, 1] == 0.0) & (after[:, 2] == 0.0)]
    assert len(zero), f"robot {victim}'s wheels never stopped after its bridge died"
    stop_s = zero[0, 0] - t_kill
    print(f"bridge-{victim} SIGKILLed at {v_before:.2f} m/s: wheels zero after "
          f"{1e3 * stop_s:.0f} ms (watchdog {event['port_stop_ms']:.1f} ms)")
    assert stop_s < BRIDGE_WATCHDOG_BOUND_S
    # and they stay zero: the emulator kept publishing its truth (the body is still there)
    later = after[after[:, 0] >= zero[0, 0]]
    assert np.all(later[:, 1] == 0.0) and np.all(later[:, 2] == 0.0)
    assert np.ptp(later[:, 3:5], axis=0).max() < 0.01
    log = read_log(run.out)
    cfg = load_config(FORMATION)
    # every safety check by true poses: the recorder's /fleet uses them when all robots have
    assert len(log.fleet) > 0 and np.nanmin(log.fleet.d_min) > cfg.control.r
    left = [e for e in log.events if e.kind == "leave" and f"bridge {victim}" in e.message]
    assert left, "the bridge's death is not in the log"
    # The body stays in the world: from its truth's staleness bound (0.1 s, decisions §30)
    # after the kill until the mocap stops, every frame shows it. Judged from the frames as
    # published (a starved recorder may log only part of the run's last second), and the
    # mocap stops after the agents and bridges, so frames do come after the bound.
    late = [rec for t, rec in seen.since(victim, t_kill + 0.1)]
    assert len(late) >= 3, f"only {len(late)} mocap frames came after the kill"
    hidden = [rec.frame for rec in late if rec.occluded]
    assert not hidden, f"the mocap hid a body whose bridge died, in frames {hidden[:10]}"
    assert any(e.kind == "estop" for e in log.events), "the emergency estop is not in the log"


# ----------------------------------------------------------------------------- stale frames


def test_a_frozen_agent_never_drives_on_stale_frames_and_is_reported(tmp_path: Path) -> None:
    """SIGSTOP an agent for 2 s while its robot drives, then SIGCONT: the mocap frames queued
    meanwhile are > 1.5 s old. No command computed from one of them may move the robot; the
    orchestrator reports the silent agent while it is frozen."""
    cfg = load_config(FORMATION)
    limit = cfg.runtime.frame_max_age_s
    gen = monitor_for_run(tmp_path, FORMATION, "--duration", "40", "--no-report")
    tap = RecordTap(wire.MsgType.COMMAND)  # robot 1's commands as they arrive here
    try:
        mon, run = next(gen)
        sub = mon.session.declare_subscriber(f"{mon.keys.ns}/agent/1/*", tap.on_sample)
        wait_for(lambda: mon.driving(1, 0.05), 40, "robot 1 driving")
        pid = fleet_pids(run.fleet)["agent-1"]
        # Whether stale frames are still queued at SIGCONT depends on who runs first then: on
        # a loaded machine Zenoh's receive thread may replace them all with fresh ones before
        # the agent's thread looks. The rule is exercised once one was queued: up to 3 tries.
        t_first_cont = None
        for _ in range(3):
            os.kill(pid, signal.SIGSTOP)
            time.sleep(2.0)  # the fault under test: a 2 s freeze (nothing is waited on here)
            t_cont = time.monotonic()
            t_first_cont = t_first_cont or t_cont
            os.kill(pid, signal.SIGCONT)
            wait_for(lambda t=t_cont: mon.status("agent-1").get("counters", {}).get("ticks", 0)
                     > 0 and len(tap.since(1, t + 1.0)) > 20, 20, "agent 1 ticking again")
            counters = mon.status("agent-1")["counters"]
            if counters["stale_frames"] > 0:
                break
        run.proc.send_signal(signal.SIGINT)
        rc = finish(run, 30)
        sub.undeclare()
    finally:
        gen.close()
    assert rc == 130
    after: list[wire.Command] = [c for _, c in tap.since(1, t_first_cont)]
    assert after, "no command after SIGCONT"
    moving = [c for c in after if c.v != 0.0 or c.omega != 0.0]
    ages = [c.t_pub - c.t_capture for c in moving]
    worst = max(ages, default=0.0)
    print(f"after SIGCONT: {len(after)} commands, {len(moving)} non-zero, oldest frame acted "
          f"on {1e3 * worst:.0f} ms; stale frames dropped {counters['stale_frames']}, "
          f"largest frame age {counters['frame_age_max_s']:.2f} s")
    assert counters["stale_frames"] > 0, "the freeze left no queued frame: the test saw nothing"
    # frames beyond the limit were queued, so the rule below was really exercised. How old the
    # oldest survivor is depends on what the sender's drop policy kept of the 2 s: 1.47–2.0 s
    # on a quiet machine, 0.49 s once with one core busy; past the limit is what the rule needs.
    assert counters["frame_age_max_s"] > limit
    # the age is checked before the tick: the command leaves up to one tick (the agent's own
    # worst, counters.tick_ms_max) and its encoding (< 10 ms) later
    margin = counters["tick_ms_max"] / 1e3 + 0.01
    assert worst <= limit + margin, f"a command was computed from a frame {worst:.2f} s old"
    stalls = [s for s in run.summary()["stalls"] if s["process"] == "agent-1"]
    assert stalls and (stalls[0]["silent_s"] or 0) > 1.5, run.summary()["stalls"]
    assert "agent-1 silent for" in run.output()


# ----------------------------------------------------------------------------- forged end


def test_a_forged_done_does_not_end_the_run(tmp_path: Path) -> None:
    """Anyone on the network can publish a mocap status saying "done" (the attack of issue 10
    ended a run at once, rc 0). The run ends on its own clock instead."""
    duration = 8.0
    gen = monitor_for_run(tmp_path, FORMATION, "--duration", str(duration), "--no-report")
    try:
        mon, run = next(gen)
        wait_for(lambda: mon.status("mocap").get("state") == "running", 40, "mocap running")
        t0 = time.monotonic()
        pub = mon.session.declare_publisher(mon.keys.status("mocap"))
        forged = wire.encode(wire.Status("mocap", {"role": "mocap", "state": "done"}))
        while time.monotonic() - t0 < 1.0:  # 1 s of forged "done" at 200 Hz
            pub.put(forged)
            time.sleep(0.005)
        pub.undeclare()
        ended_early = run.proc.poll() is not None
        rc = finish(run, 60)
    finally:
        gen.close()
    out = run.output()
    assert not ended_early, out
    assert "ignored a 'done'" in out
    summary = run.summary()
    assert summary["outcome"] == "done"
    assert summary["wall_s"] > duration, summary["wall_s"]
    assert rc == 0, out
