"""`fiedler run` exits non-zero on a collision, a disconnection and an incomplete log, and says
which check failed (lockstep: the distributed run reproduces the simulator's run)."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest
from e2e_support import CONFIGS, finish, start_run
from fiedler.agent.log.reader import read_log

pytestmark = [pytest.mark.e2e, pytest.mark.slow]


@pytest.mark.parametrize(("config", "failed"), [("verdict_collide.yaml", "no_collision"),
                                                ("verdict_split.yaml", "lambda2_positive")])
def test_run_exits_1_on_collision_and_disconnection(
    tmp_path: Path, config: str, failed: str
) -> None:
    run = start_run(tmp_path, CONFIGS / config, "--clock", "lockstep", "--duration", "7")
    rc = finish(run, 240)
    out = run.output()
    assert rc == 1, out
    assert f"check failed: {failed}" in out
    assert f"{failed}=False" in out
    summary = run.summary()
    assert failed in summary["safety_failed"]
    assert summary["outcome"] == "done"  # the processes were fine: the verdict failed


def test_interrupted_run_reports_an_incomplete_log(tmp_path: Path) -> None:
    run = start_run(tmp_path, CONFIGS / "runtime_three.yaml", "--clock", "lockstep",
                    "--duration", "40")
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:  # until the recorder has written a few chunks
        if run.out.exists() and run.out.stat().st_size > 200_000:
            break
        time.sleep(0.2)
    run.proc.send_signal(signal.SIGINT)
    rc = finish(run, 60)
    out = run.output()
    assert rc != 0, out
    assert "log_complete=False" in out
    assert "experiment (incomplete)" in out
    log = read_log(run.out)
    assert 0 < log.t_end < 40.0 - 1.0
