"""On an onboard computer's budget (issue 16): each agent held to 1 ms of CPU per 20 ms by a
cgroup v1 `cpu` quota, set once it runs, as bench/onboard.py does for the README experiment.

An agent needs more than that today (≈ 1.2 ms per 10 ms frame at six robots: the benchmark's
target of commands on ≥ 99 % of frames is missed, README "What a robot costs"). What must hold
whatever the budget is that the fleet degrades safely: every robot released, no collision, λ2
above zero, every process alive and stopping cleanly, a complete log; and the quota really
bit (fewer commands than frames). Skips where cgroup v1 `cpu` is not writable (not root, or
cgroup v2 only).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np
import pytest
from e2e_support import CONFIGS, finish, fleet_pids, monitor_for_run, wait_for
from fiedler.agent.config import load_config
from fiedler.agent.log.reader import read_log

pytestmark = [pytest.mark.e2e]

CGROUP = Path("/sys/fs/cgroup/cpu")
QUOTA_US, PERIOD_US = 1000, 20000
THREE = CONFIGS / "runtime_three.yaml"


def _cgroup_problem() -> str | None:
    if os.geteuid() != 0:
        return "cgroups need root"
    probe = CGROUP / f"fiedler-probe-{os.getpid()}"
    try:
        probe.mkdir(exist_ok=True)
        (probe / "cpu.cfs_quota_us").write_text("-1")
    except OSError as err:
        return f"cgroup v1 cpu not writable ({err})"
    finally:
        with contextlib.suppress(OSError):
            probe.rmdir()
    return None


PROBLEM = _cgroup_problem()


def _limit(pid: int, tag: str) -> Path:
    g = CGROUP / f"fiedler-test-{tag}-{pid}"
    g.mkdir(exist_ok=True)
    (g / "cpu.cfs_period_us").write_text(str(PERIOD_US))
    (g / "cpu.cfs_quota_us").write_text(str(QUOTA_US))
    (g / "cgroup.procs").write_text(str(pid))
    return g


@pytest.mark.skipif(PROBLEM is not None, reason=f"no cgroup quota: {PROBLEM}")
def test_agents_on_an_onboard_budget_stay_safe_and_the_quota_bites(tmp_path: Path) -> None:
    cfg = load_config(THREE)
    groups: list[Path] = []
    gen = monitor_for_run(tmp_path, THREE, "--duration", "12", "--no-report")
    try:
        mon, run = next(gen)
        wait_for(lambda: all(mon.status(f"agent-{r}").get("state") == "released"
                             for r in cfg.robot_ids), 60, "every agent released")
        pids = fleet_pids(run.fleet)
        groups = [_limit(pids[f"agent-{r}"], run.fleet) for r in cfg.robot_ids]
        rc = finish(run, 120)
    finally:
        gen.close()
        for g in groups:  # empty once its process exited
            with contextlib.suppress(OSError):
                g.rmdir()
    assert rc == 0, run.output()
    summary = run.summary()
    assert not summary["died"] and not summary["unclean_stop"], summary
    log = read_log(run.out)
    assert not log.truncated
    assert np.all(log.fleet.lambda2 > 0.0)
    assert np.nanmin(log.fleet.d_min) > cfg.control.r
    frames = len(log.fleet)
    shares = {}
    for r in cfg.robot_ids:
        n_cmd = len(log.robots[r].command)
        assert n_cmd > 0.2 * frames, (r, n_cmd, frames)  # held, not stopped
        shares[r] = n_cmd / frames
    # at 1 ms per 20 ms an agent cannot tick every 10 ms frame: the budget was really applied
    assert min(shares.values()) < 0.99, shares
    print(f"commands per frame under {QUOTA_US} µs per {PERIOD_US} µs: {shares}")
