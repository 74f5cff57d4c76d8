"""What `fiedler run` does once its fleet has stopped: the report, and the terminal's summary.

The report takes seconds of CPU (decode the log, draw, animate). A user who pressed Ctrl-C
wants the terminal back, so (issue 18):
- a run that ends on its own writes the report in the foreground, on a worker thread, so a
  Ctrl-C during it still answers;
- after one Ctrl-C (during the run or during that report) the report is written by a
  detached process in its own session, which the terminal's next Ctrl-C or hang-up does not
  reach, and the terminal says where;
- after a second Ctrl-C no report is written, and the terminal says which command writes it.
"""

from __future__ import annotations

import logging
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

from fiedler.agent.report import verdict
from fiedler.agent.runtime.signals import StopFlag
from rich.console import Console

log = logging.getLogger(__name__)

REPORT_LOG = "report.log"
"""The background report's own output, in the report directory."""
POLL_S = 0.1  # [s] how often the foreground report's wait looks at the stop flag


def report_after_run(out: Path, report_dir: Path, stop: StopFlag
                     ) -> tuple[dict[str, Any] | None, str | None, str | None]:
    """(metrics or None, a line for the terminal or None, an error or None); see module doc."""
    if stop.is_set():
        return None, _elsewhere(out, report_dir, stop), None
    result: dict[str, Any] = {}

    def work() -> None:
        from fiedler.agent.report.write import write_report

        try:
            result["metrics"] = write_report(out, report_dir)
        except Exception as err:  # a broken report must not hide the run's outcome
            log.error("report failed: %s", err)
            result["error"] = str(err)

    worker = threading.Thread(target=work, name="report", daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(POLL_S)
        if stop.is_set() and worker.is_alive():
            # the half-written report dies with this process; a fresh one takes over
            return None, _elsewhere(out, report_dir, stop), None
    return result.get("metrics"), None, result.get("error")


def report_in_background(out: Path, report_dir: Path) -> str:
    """Start `fiedler report` detached from the terminal; the line that says where it writes."""
    report_dir.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "fiedler.agent.cli", "report", str(out), "--out",
           str(report_dir), "--quiet"]
    try:
        with open(report_dir / REPORT_LOG, "wb") as sink:
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=sink,
                                    stderr=subprocess.STDOUT, start_new_session=True,
                                    close_fds=True)
    except OSError as err:
        return f"report not written ({err}): `fiedler report {out} --out {report_dir}` writes it"
    return (f"report: being written in the background to {report_dir}/index.html "
            f"(pid {proc.pid}, a few seconds; its output in {report_dir / REPORT_LOG})")


def _elsewhere(out: Path, report_dir: Path, stop: StopFlag) -> str:
    """After Ctrl-C: the report in the background, or after a second one none at all."""
    if stop.count < 2:
        return report_in_background(out, report_dir)
    return (f"report skipped (second Ctrl-C): `fiedler report {out} --out {report_dir}` "
            "writes it")


def print_summary(console: Console, summary: dict[str, Any], report_dir: Path) -> None:
    """The run's last lines: outcome, deaths, emergencies, completeness and the checks."""
    console.print(f"run {summary['outcome']} in {summary['wall_s']:.1f} s; "
                  f"log {summary['mcap']}; report {report_dir}", markup=False)
    for d in summary["died"]:
        console.print(f"[red]  died: {d['process']} (exit code {d['rc']})[/]")
    for e in summary.get("emergencies", []):
        console.print(f"[red]  emergency: {e['process']} died, wheels "
                      f"{'zeroed' if e['wheels_stopped'] else 'NOT zeroed'} "
                      f"({e['port_stop_ms']:.0f} ms after its death), fleet estopped[/]")
    for name in summary["unclean_stop"]:
        console.print(f"[red]  did not stop cleanly: {name}[/]")
    for line in verdict.completeness_lines(summary.get("completeness")):
        console.print(line, markup=False, highlight=False)
    for k in summary["safety_failed"]:
        why = summary.get("verdict_reasons", {}).get(k)
        console.print(f"[red]  check failed: {k}{f' ({why})' if why else ''}[/]",
                      soft_wrap=True)
    checks = summary.get("checks") or {}
    if checks:
        console.print("  checks: " + ", ".join(f"{k}={v}" for k, v in checks.items()),
                      markup=False)
    elif summary.get("interrupted"):
        console.print("  log_complete=False: the run was interrupted before the end of its "
                      "experiment", markup=False)
    if summary.get("report_note"):
        console.print(summary["report_note"], markup=False, soft_wrap=True)
