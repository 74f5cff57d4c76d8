"""Issue 10: watchdogs below every process that can move a robot, and no orphans.

Real `fiedler run` process trees on loopback Zenoh; each test kills or freezes one real process
and checks, from /proc and the recorded MCAP, that nothing keeps moving a robot.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest
from e2e_support import CONFIGS, finish, fleet_pids, monitor_for_run, true_xy, wait_for
from fiedler.agent.recording import read_log

FORMATION = CONFIGS / "runtime_three.yaml"
ORPHAN_BOUND_S = 3.0  # [s] issue 10: no child of a dead `fiedler run` survives this long


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGHUP], ids=["SIGKILL", "SIGHUP"])
def test_no_child_outlives_fiedler_run(tmp_path: Path, sig: signal.Signals) -> None:
    gen = monitor_for_run(tmp_path, FORMATION, "--duration", "60")
    try:
        mon, run = next(gen)
        wait_for(lambda: mon.status("agent-1").get("state") == "released"
                 and abs(mon.status("agent-1").get("v", 0.0)) > 1e-3, 40, "robot 1 moving")
        children = fleet_pids(run.fleet)
        assert len(children) == 8, children
        t0 = time.monotonic()
        run.proc.send_signal(sig)
        wait_for(lambda: not fleet_pids(run.fleet), ORPHAN_BOUND_S,
                 f"every child of the {sig.name}ed run to be gone")
        gone = time.monotonic() - t0
        rc = finish(run, 30)
        # the robots were zeroed on the way out: the last applied wheels of every bridge
        final = {p: mon.status(p) for p in ("bridge-1", "bridge-2", "bridge-3")}
    finally:
        gen.close()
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
