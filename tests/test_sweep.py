"""Issue 19: `fiedler sweep`, the simulator over a grid of parameters and seeds.

The grid (agent/sim/sweep.py) is checked on its own; the command runs for real on the 3-robot
config cut to a few seconds, in this process (sys.argv set, like tests/test_cli_edges.py) except
the Ctrl-C case, which needs a process group to interrupt. Every case fails if the behaviour it
names goes: rows missing or wrong, an MCAP the stock reader refuses, a bad --set that runs
anyway or prints more than one line, a failed verdict that exits 0, a Ctrl-C that leaves
workers running or the CSV broken.
"""

from __future__ import annotations

import csv
import io
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fiedler.agent.cli.main import main
from fiedler.agent.config import ConfigError, load_config
from fiedler.agent.log.reader import read_log
from fiedler.agent.sim.sweep import (
    RESULT_COLUMNS,
    columns,
    expand,
    parse_set,
    perturb_start,
    summary_row,
)
from mcap.reader import make_reader

REPO = Path(__file__).resolve().parents[1]
THREE = REPO / "tests" / "configs" / "runtime_three.yaml"
COLLIDE = REPO / "tests" / "configs" / "verdict_collide.yaml"
FORMATION = REPO / "configs" / "formation.yaml"
FIEDLER = Path(sys.executable).with_name("fiedler")


@pytest.fixture
def run_cli(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path):
    """fiedler ARGS in this process, in tmp_path: (exit code, stdout, stderr)."""
    monkeypatch.chdir(tmp_path)

    def run(*args: str) -> tuple[int, str, str]:
        monkeypatch.setattr(sys, "argv", ["fiedler", *args])
        with pytest.raises(SystemExit) as exc:
            main()
        out, err = capsys.readouterr()
        code = exc.value.code
        return (code if isinstance(code, int) else 1), out, err

    return run


def read_rows(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        return list(reader.fieldnames or []), rows


def one_error_line(code: int, err: str, *fragments: str) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, f"exit {code}, stderr: {err}"
    assert "Traceback" not in err
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for f in fragments:
        assert f in lines[0], f"{f!r} not in {lines[0]!r}"


# --------------------------------------------------------------------------- the grid
def test_grid_is_the_product_of_the_axes_times_the_seeds() -> None:
    base = load_config(THREE)
    axes = [parse_set("sim.delay_ticks=0,3"), parse_set("control.k_c=0.5,1e0,2")]
    specs = expand(base, str(THREE), axes, 2)
    assert len(specs) == 2 * 3 * 2
    cells = {(s.params["sim.delay_ticks"], s.params["control.k_c"]) for s in specs}
    assert cells == {(d, k) for d in ("0", "3") for k in ("0.5", "1e0", "2")}
    assert [s.index for s in specs] == list(range(12))
    assert len({s.run_id for s in specs}) == 12
    for s in specs:
        # The values reach the config as the YAML file would give them (1e0 is a float).
        assert s.config.sim.delay_ticks == int(s.params["sim.delay_ticks"])
        assert s.config.control.k_c == float(s.params["control.k_c"])
        assert isinstance(s.config.control.k_c, float)
        assert s.config.seed == s.seed
        assert s.config.control.k_f == base.control.k_f  # the rest of its section stays
    # Seeds are the config's own and the next ones: one seed is `fiedler simulate` again.
    assert sorted({s.seed for s in specs}) == [base.seed, base.seed + 1]
    assert specs[0].params == {"sim.delay_ticks": "0", "control.k_c": "0.5"}
    assert specs[0].seed == base.seed
    cols = columns(axes, perturbed=False)
    assert cols == ["run", "sim.delay_ticks", "control.k_c", "seed", *RESULT_COLUMNS]
    metrics = {"verdict": {"failed": ["no_collision"]}, "release_s": {"1": 1.0, "2": 1.5, "3": 1.2},
               "lambda2": {"min": 2.5, "final": 2.7}, "d_min": {"min_m": 0.3},
               "formation": {"max_final_error_m": 0.01}}
    row = summary_row(specs[5], metrics, 1.25, 1.0, "runs/x.mcap")
    assert list(row) == cols
    assert row["verdict"] == "failed: no_collision" and row["release_s"] == 1.5
    assert (row["lambda2_min"], row["lambda2_final"], row["d_min_m"],
            row["final_error_max_m"]) == (2.5, 2.7, 0.3, 0.01)
    assert row["sim.delay_ticks"] == specs[5].params["sim.delay_ticks"]
    no_release = {**metrics, "release_s": {"1": 1.0, "2": None, "3": 1.2}}
    assert summary_row(specs[0], no_release, 1, 1, "")["release_s"] is None
    # Without goals (Table V.1's Exp 1, Exp 3) the robots still release, and move.
    goalless = base.with_overrides(robots=[{**r, "goal": None}
                                           for r in base.model_dump()["robots"]])
    spec = expand(goalless, "t", [], 1)[0]
    assert summary_row(spec, no_release, 1, 1, "")["release_s"] == 1.2


def test_no_axes_is_the_config_per_seed() -> None:
    base = load_config(THREE)
    specs = expand(base, str(THREE), [], 3)
    assert [s.seed for s in specs] == [3, 4, 5] and all(s.params == {} for s in specs)
    assert specs[0].config == base  # seed 3 is the file's own


def test_perturbed_starts_are_seeded_bounded_and_valid() -> None:
    base = load_config(THREE)
    a = perturb_start(base, 0.2, 7, "t")
    again = perturb_start(base, 0.2, 7, "t")
    other = perturb_start(base, 0.2, 8, "t")
    assert a == again and a != other
    for r0, r1 in zip(base.robots, a.robots, strict=True):
        moved = math.dist((r0.start.x, r0.start.y), (r1.start.x, r1.start.y))
        assert 0.0 < moved <= 0.2
        assert r1.goal == r0.goal and r1.start.theta_deg == r0.start.theta_deg
    specs = expand(base, "t", [], 2, perturb_m=0.2)
    assert specs[0].config.robots == perturb_start(base.with_overrides(seed=3), 0.2, 3,
                                                   "t").robots
    # 50 m on three robots 0.9 m apart: the start graph (d < 2.3 m) all but never holds.
    with pytest.raises(ConfigError, match=r"--perturb-start 50: none of \d+ draws"):
        perturb_start(base, 50.0, 1, "t")


@pytest.mark.parametrize(("arg", "fragment"), [
    ("sim.delay_tick=0,3", "did you mean sim.delay_ticks?"),
    ("sim.delay_ticks", "expected KEY=V1,V2"),
    ("sim.delay_ticks=0,,3", "an empty value"),
    ("seed=1,2", "--seeds"),
    ("sim=1", "is a section"),
])
def test_a_bad_set_is_refused_by_itself(arg: str, fragment: str) -> None:
    with pytest.raises(ConfigError, match=f"--set {arg.split('=')[0]}") as exc:
        expand(load_config(THREE), "t", [parse_set(arg)], 1)
    assert fragment in str(exc.value)


# --------------------------------------------------------------------------- the command
def test_a_real_sweep_writes_a_row_and_a_readable_mcap_per_run(run_cli, tmp_path: Path) -> None:
    code, _, err = run_cli("sweep", str(THREE), "--set", "sim.delay_ticks=0,2",
                           "--set", "sim.loss_probability=0,0.2", "--set", "duration_s=2",
                           "--seeds", "2", "--jobs", "2", "--out", "sw")
    assert code == 0, err
    out = tmp_path / "sw"
    head, rows = read_rows(out / "summary.csv")
    assert head == ["run", "sim.delay_ticks", "sim.loss_probability", "duration_s", "seed",
                    *RESULT_COLUMNS]
    assert len(rows) == 8
    combos = {(r["sim.delay_ticks"], r["sim.loss_probability"], r["seed"]) for r in rows}
    assert combos == {(d, p, s) for d in ("0", "2") for p in ("0", "0.2") for s in ("3", "4")}
    for r in rows:
        assert r["verdict"] == "clean", r
        assert float(r["lambda2_min"]) > 0 and float(r["d_min_m"]) > 0.4
        assert float(r["wall_s"]) > 0 and r["final_error_max_m"] and r["release_s"]
        mcap = out / r["log"]
        assert mcap.parent == out / "runs" and mcap.stem == r["run"]
        with open(mcap, "rb") as f:
            reader = make_reader(f)
            assert reader.get_summary() is not None  # complete: footer and summary written
            topics = {ch.topic for _, ch, _ in reader.iter_messages()}
        # simulate's channels, its /events (start, releases, stop) among them
        assert {"/events", "/fleet/connectivity", "/robots/1/pose", "/robots/3/command"} <= \
            topics, topics
        ran = read_log(mcap).config  # what the run was: the row's parameters and seed
        assert (ran.sim.delay_ticks, ran.sim.loss_probability, ran.duration_s, ran.seed) == \
            (int(r["sim.delay_ticks"]), float(r["sim.loss_probability"]), 2.0, int(r["seed"]))
    assert len(list((out / "runs").glob("*.mcap"))) == 8
    assert not list(out.rglob("*.partial"))
    page = (out / "index.html").read_text(encoding="utf-8")
    assert (out / "sweep.png").stat().st_size > 1000 and 'src="sweep.png"' in page
    assert page.count("<tr>") == 1 + 8 and "8 runs" in page


def test_no_logs_keeps_the_rows_only(run_cli, tmp_path: Path) -> None:
    code, _, err = run_cli("sweep", str(THREE), "--set", "duration_s=1.5", "--seeds", "2",
                           "--no-logs", "--out", "sw")
    assert code == 0, err
    _, rows = read_rows(tmp_path / "sw" / "summary.csv")
    assert len(rows) == 2 and all(r["log"] == "" and r["verdict"] == "clean" for r in rows)
    assert sorted(p.name for p in (tmp_path / "sw").iterdir()) == \
        ["index.html", "summary.csv", "sweep.png"]


@pytest.mark.parametrize(("flag", "fragments"), [
    ("control.k_cc=1,2", ("--set control.k_cc=1,2", "did you mean control.k_c?")),
    ("sim.loss_probability=0,1.5", ("--set sim.loss_probability=1.5", "less than 1")),
    ("control.r=0.3,5", ("--set control.r=5", "must be < R")),
    ("sim.delay_ticks=1,true", ("--set sim.delay_ticks=true", "expected a number")),
])
def test_a_bad_set_is_one_line_and_exit_2_before_anything_runs(
        run_cli, tmp_path: Path, flag: str, fragments: tuple[str, ...]) -> None:
    code, _, err = run_cli("sweep", str(THREE), "--set", flag, "--out", "sw")
    one_error_line(code, err, *fragments)
    assert not (tmp_path / "sw").exists()


def test_a_failed_verdict_is_its_row_and_exit_1(run_cli, tmp_path: Path) -> None:
    # k_a = 0: the two robots swap places head on, without avoidance, and collide.
    code, _, err = run_cli("sweep", str(COLLIDE), "--set", "control.k_a=0,0.1", "--out", "sw")
    assert code == 1, err
    _, rows = read_rows(tmp_path / "sw" / "summary.csv")
    verdicts = {r["control.k_a"]: r["verdict"] for r in rows}
    assert verdicts == {"0": "failed: no_collision", "0.1": "clean"}, verdicts
    assert "failed: no_collision" in err
    # The verdict and numbers are `fiedler simulate`'s for the same config and seed.
    code, _, err = run_cli("simulate", str(COLLIDE), "--no-report", "--out", "sim.mcap")
    assert code == 1 and "failed: no_collision" in err
    d_min = next(float(r["d_min_m"]) for r in rows if r["control.k_a"] == "0")
    assert f"closest pair {d_min:.3f} m" in err


def test_yang_gains_are_checked_for_the_cells_that_run_yang(run_cli, tmp_path: Path) -> None:
    import yaml

    data = yaml.safe_load(FORMATION.read_text())
    data["robots"] = [{"id": 10 * i + j + 1, "start": {"x": 0.75 * i, "y": 0.75 * j},
                       "goal": [0.75 * i + 0.3, 0.75 * j]} for i in range(10) for j in range(10)]
    data["state_every"] = 1
    (tmp_path / "grid.yaml").write_text(yaml.safe_dump(data))
    code, _, err = run_cli("sweep", "grid.yaml", "--set", "estimator.kind=linkstate,yang",
                           "--out", "sw")
    one_error_line(code, err, "--set estimator.kind=yang", "k1/k2 = 7 must exceed")
    assert not (tmp_path / "sw").exists()


# --------------------------------------------------------------------------- Ctrl-C
def descendants(pid: int) -> list[int]:
    kids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            if ppid == pid:
                kids.append(int(d.name))
    return kids + [g for k in kids for g in descendants(k)]


def running(pid: int) -> bool:
    """Alive and not a zombie (an orphan's zombie waits for this container's init)."""
    try:
        return (Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]) != "Z"
    except (OSError, IndexError):
        return False


def test_ctrl_c_keeps_the_finished_rows_writes_the_page_and_stops_the_workers(
        tmp_path: Path) -> None:
    out = tmp_path / "sw"
    proc = subprocess.Popen(
        [str(FIEDLER), "sweep", str(FORMATION), "--set", "sim.delay_ticks=0,1,2,3,4,5,6,7,8,9",
         "--seeds", "2", "--jobs", "2", "--out", str(out)],
        cwd=tmp_path, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True)
    try:
        deadline = time.monotonic() + 120
        csv_path = out / "summary.csv"
        while time.monotonic() < deadline and proc.poll() is None:
            if csv_path.exists() and len(csv_path.read_text().splitlines()) >= 2:
                break
            time.sleep(0.1)
        assert proc.poll() is None, "the sweep ended before it could be interrupted"
        tree = descendants(proc.pid)
        assert len(tree) >= 2, tree  # the workers (and their forkserver) are there to stop
        os.killpg(proc.pid, signal.SIGINT)  # what the terminal's Ctrl-C does: the whole group
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    assert time.monotonic() - t0 < 15, err
    assert "Traceback" not in err, err
    head, rows = read_rows(out / "summary.csv")
    assert head[0] == "run" and 1 <= len(rows) < 20, rows
    for r in rows:
        assert set(r) == set(head) and None not in r.values(), r  # whole rows only
        assert r["verdict"] == "clean"
        with open(out / r["log"], "rb") as f:
            assert make_reader(f).get_summary() is not None
    assert len(list((out / "runs").glob("*.mcap"))) == len(rows)  # no half-written log
    assert not list(out.rglob("*.partial"))
    page = (out / "index.html").read_text(encoding="utf-8")
    assert f"interrupted: {len(rows)} of 20 runs finished" in page
    assert page.count("<tr>") == 1 + len(rows)
    end = time.monotonic() + 5
    while time.monotonic() < end and any(running(p) for p in tree):
        time.sleep(0.1)
    assert not [p for p in tree if running(p)], "workers left running after Ctrl-C"


def test_a_log_finished_as_ctrl_c_came_but_without_its_row_is_not_left(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A worker can finish a run (its MCAP renamed into place) just as Ctrl-C stops the pool,
    before its row reaches the sweep: the fresh-clone CI of 2026-12-24 found such a log
    without a row. The pool is played here: run 0 finished and reported, run 1 finished but
    cut off, run 2 still being written."""
    from fiedler.agent.cli import sweep as cli_sweep
    from rich.console import Console

    specs = expand(load_config(THREE), "t", [parse_set("sim.delay_ticks=0,1,2")], 1)
    work = tmp_path / "runs"
    work.mkdir()

    def pool(specs_, jobs, work_, keep, perturb_m, on_row):
        for s in specs_[:2]:
            (work_ / f"{s.run_id}.mcap").write_bytes(b"a finished log")
        (work_ / f"{specs_[2].run_id}.mcap{cli_sweep.PARTIAL}").write_bytes(b"half")
        on_row({"run": specs_[0].run_id, "verdict": "clean"})
        return True  # interrupted

    monkeypatch.setattr(cli_sweep, "run_pool", pool)
    rows, interrupted = cli_sweep._sweep(specs, 2, work, True, None, tmp_path, ["run", "verdict"],
                                         Console(file=io.StringIO()))
    assert interrupted and [r["run"] for r in rows] == [specs[0].run_id]
    assert sorted(p.name for p in work.iterdir()) == [f"{specs[0].run_id}.mcap"]
