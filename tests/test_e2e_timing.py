"""End to end under real timing (issue 7): real processes, real Zenoh, injected faults.

- A real-time `fiedler run configs/formation.yaml` releases every robot within 2 s of
  `fiedler simulate`'s release time (issue 18: it moves at once) and reaches the hexagon;
  the same with 30 ms ± 15 ms of delay and 20 % loss injected on every peer link
  (runtime.faults, applied on receipt).
- A lockstep run whose agent is frozen (SIGSTOP) for 2 s resumes, completes, and still equals
  the simulator to 1e-9.
"""

from __future__ import annotations

import math
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from e2e_support import CONFIGS, finish, fleet_pids, lockstep_deviation, monitor_for_run, wait_for
from fiedler.agent.config import load_config
from fiedler.agent.log.reader import read_log
from fiedler.agent.sim.simulator import simulate

pytestmark = pytest.mark.e2e

REPO_CONFIGS = Path(__file__).resolve().parents[1] / "configs"
FORMATION = REPO_CONFIGS / "formation.yaml"
THREE = CONFIGS / "runtime_three.yaml"
RUN_S = 14.0  # released at 0.01 s, within 5 cm by 6.4 s in the simulator: twice that
# [s] a real-time view is complete once a state from every peer is in (20 ms apart, 30 ms
# more with the injected delay, a few lost), and the first frames are the slowest of a run:
# the "moves within 2 s of its first frame"
RELEASE_SLACK_S = 2.0


@pytest.mark.parametrize(
    "faults",
    [(), ("--net-delay", "0.03", "--net-jitter", "0.015", "--net-loss", "0.2")],
    ids=["no faults", "30±15 ms, 20 % loss"],
)
def test_real_time_formation_releases_like_the_simulator(tmp_path: Path, faults) -> None:
    cfg = load_config(FORMATION)
    sim = simulate(cfg.with_overrides(duration_s=12.0))
    sim_release = float(sim.released.argmax(0).max() * cfg.dt)
    gen = monitor_for_run(tmp_path, FORMATION, "--duration", str(RUN_S), "--no-report", *faults)
    try:
        mon, run = next(gen)
        seen: dict[str, dict] = {}
        wait_for(lambda: bool(seen.update(mon.status("agent-1")) or seen.get("faults")), 60,
                 "agent 1's status")
        rc = finish(run, 150)
        final = mon.status("agent-1")
    finally:
        gen.close()
    assert rc == 0, run.output()
    if faults:  # the faults really were injected, on every agent's receipt
        assert final["faults"]["dropped"] > 0 and final["faults"]["delayed"] > 0, final
    log = read_log(run.out)
    released_at = {}
    for r in cfg.robots:
        est = log.robots[r.id].estimator
        assert est.released.any(), f"robot {r.id} never released"
        released_at[r.id] = float(est.t[np.argmax(est.released)])
        tp = log.robots[r.id].true_pose
        err = math.hypot(tp.x[-1] - r.goal[0], tp.y[-1] - r.goal[1])
        assert err < 0.05, f"robot {r.id} ended {err:.3f} m from its goal"
    assert max(released_at.values()) <= sim_release + RELEASE_SLACK_S, (released_at, sim_release)
    assert np.all(log.fleet.lambda2 > 0.0)
    assert np.nanmin(log.fleet.d_min) > cfg.control.r
    print(f"released at {released_at} (simulate: {sim_release:.2f} s)")


def test_lockstep_survives_a_frozen_agent_and_still_equals_the_simulator(tmp_path: Path) -> None:
    cfg = load_config(THREE)
    gen = monitor_for_run(tmp_path, THREE, "--clock", "lockstep", "--no-report")
    try:
        mon, run = next(gen)
        wait_for(lambda: (mon.status("mocap").get("frame") or 0) > 150, 90, "the run to move")
        pid = fleet_pids(run.fleet)["agent-2"]
        os.kill(pid, signal.SIGSTOP)
        # status records come at 4 Hz: after 1 s the mocap's status shows the stalled frame
        time.sleep(1.0)
        frozen_at = mon.status("mocap").get("frame")
        time.sleep(1.0)
        stalled_at = mon.status("mocap").get("frame")
        os.kill(pid, signal.SIGCONT)
        rc = finish(run, 180)
    finally:
        gen.close()
    assert rc == 0, run.output()
    # lockstep waits for the frozen agent: no frame goes by while it is stopped
    assert stalled_at == frozen_at, (frozen_at, stalled_at)
    log = read_log(run.out)
    assert not log.truncated
    assert lockstep_deviation(log, cfg) < 1e-9
