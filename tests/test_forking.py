"""Children forked from `fiedler run` (agent/runtime/forking.py, docs/decisions.md §26).

Real forks and real runs: the Popen surface the orchestrator relies on (poll, wait with and
without a deadline, from two threads at once), and a run whose children are forked against one
whose children are exec'd (FIEDLER_CHILDREN=exec), both on the same config and both checked
the same way.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from fiedler.agent.log.reader import read_log
from fiedler.agent.runtime.forking import ForkedChild

THREE = Path(__file__).parent / "configs" / "runtime_three.yaml"


def _fork_exiting(code: int, after_s: float) -> ForkedChild:
    pid = os.fork()
    if pid == 0:
        time.sleep(after_s)
        os._exit(code)
    return ForkedChild(pid)


def test_a_forked_child_polls_waits_and_times_out_like_popen() -> None:
    child = _fork_exiting(3, 0.5)
    assert child.poll() is None
    with pytest.raises(subprocess.TimeoutExpired):
        child.wait(0.05)
    codes: list[int] = []
    blocker = threading.Thread(target=lambda: codes.append(child.wait()))
    blocker.start()  # one thread blocked in waitpid, as the bridge watchdog is
    assert child.wait(30) == 3  # another waits with a deadline meanwhile
    blocker.join(30)
    assert codes == [3] and child.poll() == 3 and child.returncode == 3
    killed = _fork_exiting(0, 60)
    killed.kill()
    assert killed.wait(30) == -9  # like Popen: minus the signal number


def test_a_forked_child_survives_a_write_to_a_socket_whose_peer_left() -> None:
    """As an exec'd interpreter does: EPIPE, not death by SIGPIPE (a forked agent of a secured
    run died of it, exit -13, when a TLS peer left)."""
    import signal
    import socket

    from fiedler.agent.runtime.forking import reset_signals

    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # whatever the parent had, the child resets
    try:
        pid = os.fork()
        if pid == 0:
            code = 3
            try:
                reset_signals()
                a, b = socket.socketpair()
                b.close()
                try:
                    for _ in range(4):
                        a.send(b"x" * 65536)
                except BrokenPipeError:
                    code = 0
            finally:
                os._exit(code)
        child = ForkedChild(pid)
        assert child.wait(30) == 0
    finally:
        signal.signal(signal.SIGPIPE, signal.SIG_IGN)


@pytest.mark.e2e
@pytest.mark.parametrize("children", ["fork", "exec"])
def test_a_run_with_forked_or_execd_children_completes_the_same(tmp_path: Path,
                                                                children: str) -> None:
    out = tmp_path / "run.mcap"
    env = {**os.environ, "FIEDLER_CHILDREN": children}
    p = subprocess.run(
        [sys.executable, "-m", "fiedler.agent.cli", "run", str(THREE), "--duration", "3",
         "--no-status", "--no-report", "--out", str(out), "--fleet", f"fk{children}{os.getpid()}"],
        env=env, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "Traceback" not in p.stdout + p.stderr
    logs = tmp_path / "run_report" / "logs"
    roster = json.loads((logs / "children.json").read_text())
    names = sorted(r["name"] for r in roster)
    assert names == sorted(["recorder", "mocap", *(f"{r}-{i}" for r in ("agent", "bridge")
                                                    for i in (1, 2, 3))])
    for row in roster:
        text = (logs / f"{row['name']}.log").read_text()
        assert "Traceback" not in text, (row["name"], text)
    log = read_log(out)
    assert not log.truncated
    for rid in (1, 2, 3):
        assert len(log.robots[rid].command.t) > 100  # every agent commanded for seconds


def test_what_is_loaded_before_the_bridges_mocap_and_recorder_fork_holds_no_numba() -> None:
    """`fiedler run` checks the config (preflight) and preloads every child's modules before
    it forks the bridges, the mocap and the recorder; none of that may load numba and its
    LLVM, or every one of those children carries them (a bridge's RSS 78 MB instead of 59)."""
    code = (
        "import sys\n"
        "from fiedler.agent.cli import main\n"
        "from fiedler.agent.cli.common import load_experiment, preflight\n"
        "from fiedler.agent.runtime import forking\n"
        "for name in ('formation', 'table_v1_exp1'):\n"
        "    path, cfg = load_experiment(name)\n"
        "    preflight(cfg, path)\n"
        "    preflight(cfg.with_overrides(estimator={'kind': 'yang'}, state_every=1), path)\n"
        "forking.preload()\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('numba', 'llvmlite')))\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "[]", p.stdout
