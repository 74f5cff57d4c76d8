"""`fiedler run` exits non-zero on a collision, a disconnection and an incomplete log, and says
which check failed (lockstep: the distributed run reproduces the simulator's run)."""

from __future__ import annotations

import json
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


def _started(run, size: int = 200_000) -> None:
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:  # until the recorder has written a few chunks
        if run.out.exists() and run.out.stat().st_size > size:
            return
        time.sleep(0.2)
    raise AssertionError("the run wrote no log within 120 s")


def _wait_file(path: Path, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert time.monotonic() < deadline, f"{path} did not appear within {timeout} s"
        time.sleep(0.2)


def test_interrupted_run_reports_an_incomplete_log(tmp_path: Path) -> None:
    """After Ctrl-C the terminal is back without waiting for the report, which a detached
    process writes (issue 18), and it shows the log incomplete."""
    run = start_run(tmp_path, CONFIGS / "runtime_three.yaml", "--clock", "lockstep",
                    "--duration", "40")
    _started(run)
    run.proc.send_signal(signal.SIGINT)
    rc = finish(run, 60)
    out = run.output()
    assert rc == 130, out
    assert "log_complete=False" in out
    assert "report: being written in the background to" in out, out
    assert not run.summary()["safety_failed"]  # a report yet to come is no failed check
    # the report comes after the terminal was released; it takes seconds of CPU, more on a
    # loaded machine, so the wait is generous: it is no timing claim
    _wait_file(run.report_dir / "index.html", 120)
    metrics = json.loads((run.report_dir / "metrics.json").read_text())
    assert metrics["checks"]["log_complete"] is False
    assert metrics["completeness"]["covers_duration"] is False
    log = read_log(run.out)
    assert 0 < log.t_end < 40.0 - 1.0


def test_second_ctrl_c_skips_the_report(tmp_path: Path) -> None:
    run = start_run(tmp_path, CONFIGS / "runtime_three.yaml", "--clock", "lockstep",
                    "--duration", "40")
    _started(run)
    run.proc.send_signal(signal.SIGINT)
    time.sleep(0.05)  # within the fleet's stop (hundreds of ms): the report is not yet begun
    run.proc.send_signal(signal.SIGINT)
    rc = finish(run, 60)
    out = run.output()
    assert rc == 130, out
    assert "report skipped (second Ctrl-C)" in out, out
    assert f"fiedler report {run.out}" in out
    time.sleep(1.0)
    assert not (run.report_dir / "index.html").exists()
    assert not (run.report_dir / "report.log").exists()
    assert read_log(run.out).t_end > 0  # the log itself is whole
