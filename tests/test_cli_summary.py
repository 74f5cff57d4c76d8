"""Units stay visible: --help keeps bracketed units and defaults, the summary table keeps its
column units, and `report` prints the same table as `simulate` (one function for both)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

CONFIGS = Path(__file__).resolve().parent / "configs"


def fiedler(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": "100", "NO_COLOR": "1"}
    return subprocess.run(
        [sys.executable, "-m", "fiedler.agent.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        check=False,
    )


def flat(text: str) -> str:
    return re.sub(r"\s+", " ", text)


def test_help_shows_units_and_defaults() -> None:
    sim = fiedler("simulate", "--help")
    assert sim.returncode == 0, sim.stderr
    text = flat(sim.stdout)
    assert "MCAP log to write [default: out/<name>.mcap; its folder is created]." in text
    assert "Override the duration [s], in (0, 86400]." in text
    run = flat(fiedler("run", "--help").stdout)
    assert "[default: loopback]" in run
    rep = flat(fiedler("report", "--help").stdout)
    assert "[default: <log>_report/; created]" in rep


def test_the_command_lists_show_whole_descriptions() -> None:
    """`fiedler --help` and each group's help give every command its whole first sentence
    (issue 18: click cut them at ~45 characters with "...")."""
    for group in ((), ("config",), ("log",), ("keys",)):
        out = fiedler(*group, "--help")
        assert out.returncode == 0, out.stderr
        listed = out.stdout.split("Commands:", 1)[1]
        assert "..." not in listed, listed
    top = flat(fiedler("--help").stdout)
    assert "Run the whole fleet as separate processes on peer-to-peer Zenoh, record, report." \
        in top


def _table_rows(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.startswith(("│", "┃"))]  # header, rows


def test_report_prints_the_same_summary_table_as_simulate(tmp_path: Path) -> None:
    out = tmp_path / "three.mcap"
    sim = fiedler("simulate", str(CONFIGS / "runtime_three.yaml"), "--duration", "3",
                  "--out", str(out), "--no-report")
    assert sim.returncode == 0, sim.stderr
    rep = fiedler("report", str(out))
    assert rep.returncode == 0, rep.stderr
    for text in (sim.stderr, rep.stdout):
        header = flat(text)
        for col in ("released at [s]", "goal error [m]", "path [m]"):
            assert col in header, text
    sim_rows, rep_rows = _table_rows(sim.stderr), _table_rows(rep.stdout)
    assert len(sim_rows) == 1 + 3  # header + one row per robot
    assert sim_rows == rep_rows
    assert "connected throughout" in sim.stderr and "connected throughout" in rep.stdout
    assert (tmp_path / "three_report" / "index.html").is_file()
    # The CLI's log: events for Foxglove's Log panel, and every Foxglove message conformant.
    from fiedler.agent.log.reader import read_log
    from test_foxglove_conformance import foxglove_messages

    kinds = [(e.kind, e.robot_id) for e in read_log(out).events]
    assert kinds[0] == ("start", None) and kinds[-1] == ("stop", None)
    assert sorted(k for k in kinds if k[0] == "release") == [("release", i) for i in (1, 2, 3)]
    checked, errors, _ = foxglove_messages(out)
    assert errors == [] and checked["foxglove.Log"] == len(kinds)


def test_live_status_table_keeps_its_units() -> None:
    from fiedler.agent.runtime.status_view import status_table
    from rich.console import Console

    console = Console(width=200, record=True, file=open(os.devnull, "w"))  # noqa: SIM115
    mocap = {"state": "running", "frame": 2190, "frames": 1990, "max_frames": 2000}
    console.print(status_table([1], {"mocap": mocap}, {}, title="fleet [demo]"))
    text = console.export_text()
    assert "age [fr]" in text
    for unit in ("x [m]", "y [m]", "θ [rad]", "v [m/s]", "ω [rad/s]"):
        assert unit in text, unit
    # frames sent of the total, never the frame number past it (skipped frames counted in)
    assert "frame 1990/2000" in text and "2190" not in text
