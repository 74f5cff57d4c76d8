"""`fiedler sweep`: the reference simulator over a grid of parameters and seeds, in worker
processes, into DIR/summary.csv (a row per finished run, appended as it finishes), DIR/runs/
(each run's MCAP) and DIR/index.html (the table and plots; agent/report/sweep_page.py).

The grid and the rows are agent/sim/sweep.py; this is its shell: flags, workers, progress,
files, Ctrl-C. Each worker runs what `fiedler simulate` runs, in process (simulator, log
writer, the log read back, agent.report.metrics.compute_metrics), so a run's verdict is the
one `fiedler simulate` prints for the same config and seed.

Workers come from a forkserver that imported the simulator once: a fork of the command
itself would copy the progress bar's thread, and a fresh interpreter per worker re-imports
numpy, numba and pydantic (about a second each). Ctrl-C reaches the whole process group;
workers ignore it and the parent stops them, keeps the rows already finished, writes the
page from them and exits 130.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import multiprocessing
import os
import shlex
import shutil
import signal
import sys
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Annotated, Any

import typer
from fiedler.agent.cli.common import (
    load_experiment,
    out_dir,
    preflight,
    simulate_logged,
    warn_if_too_short,
)
from fiedler.agent.cli.options import ConfigArg, Logs, grouped
from fiedler.agent.report.verdict import EXIT_FAILED
from fiedler.agent.sim.sweep import (
    RunSpec,
    columns,
    error_row,
    expand,
    parse_set,
    row_failed,
)

EXIT_INTERRUPTED = 130
PARTIAL = ".partial"  # a run's MCAP while it is written: a killed worker leaves no .mcap behind
SCRATCH = ".scratch"  # --no-logs: where the MCAPs that only feed the metrics are written
WORKER_MODULES = ("fiedler.agent.cli.sweep", "fiedler.agent.cli.main",
                  "fiedler.agent.sim.simulator", "fiedler.agent.log.writer",
                  "fiedler.agent.log.reader", "fiedler.agent.report.metrics")
_NOT_TYPES = {"seed", "robots", "name", "description", "paper"}
"""What changes no argument type of a kernel (numba compiles per type, not per value or size),
so a perturbed start or another seed needs no warm-up of its own."""
STOP_GRACE_S = 2.0  # [s] a worker has after SIGTERM before SIGKILL


# --------------------------------------------------------------------------- in a worker
def _worker_init() -> None:
    # The terminal's Ctrl-C goes to the whole process group: the parent decides what stops.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_one(spec: RunSpec, work: str, keep: bool, perturb_m: float | None) -> dict[str, Any]:
    """One run as `fiedler simulate` makes it (MCAP, the same events, metrics read back from
    the file); its row of summary.csv."""
    from fiedler.agent.log.reader import read_log
    from fiedler.agent.log.writer import LogWriter
    from fiedler.agent.report.metrics import compute_metrics
    from fiedler.agent.sim.sweep import summary_row

    cfg = spec.config
    t0, c0 = time.perf_counter(), time.process_time()
    final = Path(work) / f"{spec.run_id}.mcap"
    part = final.with_name(final.name + PARTIAL)
    try:
        with LogWriter(part, cfg, source="simulate") as log:
            simulate_logged(cfg, log)
        metrics = compute_metrics(read_log(part))
        if keep:
            os.replace(part, final)
    finally:
        part.unlink(missing_ok=True)
    log_name = f"runs/{final.name}" if keep else ""
    return summary_row(spec, metrics, time.perf_counter() - t0, time.process_time() - c0,
                       log_name, perturb_m)


# --------------------------------------------------------------------------- the pool
def _warm(specs: list[RunSpec], say: Callable[[str], None]) -> None:
    """Compile the simulator's kernels here, once, unless numba's cache already holds them:
    workers compiling one cache at once race on it (docs/runtime-facts.md §6)."""
    from fiedler.agent.runtime import jit_cache

    cells: dict[str, RunSpec] = {}
    for s in specs:
        key = hashlib.sha256(("sweep " + s.config.model_dump_json(exclude=_NOT_TYPES))
                             .encode()).hexdigest()
        cells.setdefault(key, s)
    cold = {k: s for k, s in cells.items() if not jit_cache.is_warm(k)}
    if not cold:
        return
    from fiedler.agent.core.linkstate import TRACK_FROM
    from fiedler.agent.sim.simulator import simulate, warm_blocks

    t0 = time.perf_counter()
    for s in cold.values():
        simulate(s.config, n_ticks=2)
    some = next(iter(cold.values())).config  # the blocks' types are every config's
    warm_blocks(some, tracked=any(len(s.config.robots) >= TRACK_FROM for s in cold.values()))
    for key in cold:
        jit_cache.mark_warm(key)
    if time.perf_counter() - t0 > 2.0:
        say(f"compiled the simulator in {time.perf_counter() - t0:.1f} s (once; cached in "
            f"{jit_cache.numba_cache_dir()})")


def _stop(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started and end the workers that are running."""
    pool.shutdown(wait=False, cancel_futures=True)
    workers = multiprocessing.active_children()  # the pool's: this command starts no other
    for p in workers:
        p.terminate()
    deadline = time.monotonic() + STOP_GRACE_S
    for p in workers:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join(1.0)
    pool.shutdown(wait=True)


def run_pool(specs: list[RunSpec], jobs: int, work: Path, keep: bool, perturb_m: float | None,
             on_row: Callable[[dict[str, Any]], None]) -> bool:
    """Every run on `jobs` workers, on_row(row) as each finishes; True when Ctrl-C cut it
    (the workers are stopped by then, and SIGINT is left ignored)."""
    # Ctrl-C must interrupt even when SIGINT came in ignored (a shell's background job, a
    # test runner's worker): Python then installs no KeyboardInterrupt of its own
    signal.signal(signal.SIGINT, signal.default_int_handler)
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(list(WORKER_MODULES))
    pool = ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_worker_init)
    todo: dict[Future[dict[str, Any]], RunSpec] = {}
    taken: set[Future[dict[str, Any]]] = set()

    def take(fut: Future[dict[str, Any]]) -> None:
        taken.add(fut)
        try:
            row = fut.result()
        except Exception as err:  # a run that raised is a row that fails the sweep
            row = error_row(todo[fut], f"{type(err).__name__}: {err}", perturb_m)
        on_row(row)

    try:
        for s in specs:
            todo[pool.submit(run_one, s, str(work.resolve()), keep, perturb_m)] = s
        for fut in as_completed(todo):
            take(fut)
    except KeyboardInterrupt:
        # A second Ctrl-C must not cut the cleanup short, nor the page the caller writes next:
        # SIGINT stays ignored, and the command exits 130 once the page is written.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        for fut in list(todo):
            if fut.done() and not fut.cancelled() and fut not in taken:
                take(fut)  # finished while the parent was busy: its row is kept too
        _stop(pool)
        return True
    pool.shutdown(wait=True)
    return False


# --------------------------------------------------------------------------- the command
SetOpt = Annotated[list[str] | None, typer.Option(
    "--set", metavar="KEY=V1,V2,...",
    help="A config field (dotted path, e.g. sim.delay_ticks, control.k_c, estimator.kind, "
    "duration_s) and its values, YAML scalars, comma-separated; repeat for more axes: the runs "
    "are their product, times the seeds.")]
SeedsOpt = Annotated[int, typer.Option(
    "--seeds", min=1, metavar="N", help="Seeds per cell: the config's seed and the next N - 1 "
    "(they set the simulator's noise and loss draws, and --perturb-start's).")]
JobsOpt = Annotated[int | None, typer.Option(
    "--jobs", "-j", min=1, metavar="J",
    help="Worker processes [default: the cores this process may use].")]
NoLogsOpt = Annotated[bool, typer.Option(
    "--no-logs", help="Keep only each run's row, not its MCAP in DIR/runs/.")]
PerturbOpt = Annotated[float | None, typer.Option(
    "--perturb-start", metavar="M", help="Move every robot's start by up to M metres (uniform "
    "on the disc, drawn from the run's seed); draws that split the start graph or put two "
    "robots within r are drawn again.")]
OutOpt = Annotated[Path, typer.Option(
    "--out", "-o", metavar="DIR", help="Folder for summary.csv, index.html, sweep.png and "
    "runs/ (created).")]


@grouped
def sweep_cmd(
    config: ConfigArg,
    out: OutOpt,
    set_: SetOpt = None,
    seeds: SeedsOpt = 1,
    jobs: JobsOpt = None,
    no_logs: NoLogsOpt = False,
    perturb_start: PerturbOpt = None,
    *,
    logs: Logs,
) -> None:
    """Run CONFIG in the reference simulator over a grid of parameters and seeds, in parallel.

    The runs are the product of the --set values, times --seeds, on --jobs workers; each writes
    DIR/runs/<run>.mcap (not with --no-logs) and a row of DIR/summary.csv, and DIR/index.html
    shows the table and plots at the end. Every value is validated like the config file before
    anything runs. A row holds the run's parameters and seed, the verdict `fiedler simulate`
    would print (clean, or the failed checks), the latest release, min λ2, the closest pair,
    the largest final formation error and the wall time; rows are appended as runs finish.
    Exit 1 when any run is not clean, 130 on Ctrl-C (finished rows kept, index.html written
    from them), 0 otherwise.
    """
    from rich.console import Console

    logs.setup()
    path, base = load_experiment(config)
    axes = [parse_set(a) for a in set_ or []]
    specs = expand(base, str(path), axes, seeds, perturb_start)
    _preflight(specs, path)
    dest = out_dir(out, "--out")
    work = out_dir(dest / ("runs" if not no_logs else SCRATCH), "--out (its runs folder)")
    jobs = min(jobs or len(os.sched_getaffinity(0)), len(specs))
    console = Console(stderr=True, quiet=logs.quiet)
    say = lambda text: console.print(text, markup=False, soft_wrap=True)  # noqa: E731
    _warm(specs, say)
    cols = columns(axes, perturb_start is not None)
    say(f"{len(specs)} runs of {base.name} ({len(specs) // seeds} cells x {seeds} seeds) "
        f"on {jobs} workers into {dest}")
    t0 = time.perf_counter()
    rows, interrupted = _sweep(specs, jobs, work, not no_logs, perturb_start, dest, cols, console)
    wall = time.perf_counter() - t0
    from fiedler.agent.report.sweep_page import write_sweep_page

    # The page lists runs in grid order whatever order they finished in.
    rows.sort(key=lambda r: r["run"])
    command = "fiedler " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    page = write_sweep_page(dest, rows, cols, [a.key for a in axes],
                            title=f"sweep of {base.name}", command=command, total=len(specs),
                            wall_s=wall, interrupted=interrupted)
    if no_logs:
        shutil.rmtree(work, ignore_errors=True)
    bad = [r for r in rows if row_failed(r)]
    cpu = sum(r.get("cpu_s") or 0.0 for r in rows)
    say(f"{len(rows)} of {len(specs)} runs in {wall:.1f} s ({cpu:.1f} s of CPU in the runs: "
        f"{cpu / max(wall, 1e-9):.2f} cores busy), {len(bad)} not clean; "
        f"rows: {dest / 'summary.csv'}; page: {page}")
    if interrupted:
        say(f"interrupted: {len(specs) - len(rows)} runs not finished (workers stopped)")
        raise typer.Exit(EXIT_INTERRUPTED)
    if bad:
        raise typer.Exit(EXIT_FAILED)


def _preflight(specs: list[RunSpec], path: Path) -> None:
    """What `fiedler simulate` checks before it starts, for every cell once: estimator gains,
    and the note that a run ends before its release hold."""
    seen: set[str] = set()
    notes: set[tuple[float, float]] = set()
    for s in specs:
        cell = s.config.model_dump_json(exclude={"seed", "robots"})
        if cell in seen:
            continue
        seen.add(cell)
        given = " ".join(f"--set {k}={v}" for k, v in s.params.items())
        preflight(s.config, f"{path} with {given}" if given else path)
        if (s.config.duration_s, s.config.hold_s) not in notes:
            notes.add((s.config.duration_s, s.config.hold_s))
            warn_if_too_short(s.config)


def _sweep(specs: list[RunSpec], jobs: int, work: Path, keep: bool, perturb_m: float | None,
           dest: Path, cols: list[str], console: Any) -> tuple[list[dict[str, Any]], bool]:
    """The pool behind a progress bar, each row into summary.csv as it comes (flushed: a
    Ctrl-C or a crash keeps every finished row); the rows and whether Ctrl-C cut it."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.progress import TimeRemainingColumn as Remaining

    rows: list[dict[str, Any]] = []
    with (
        open(dest / "summary.csv", "w", newline="", encoding="utf-8") as f,
        Progress(TextColumn("[bold]sweep[/]"), BarColumn(), MofNCompleteColumn(),
                 TextColumn("runs, {task.fields[bad]} not clean"), TimeElapsedColumn(),
                 Remaining(), console=console, transient=True) as bar,
    ):
        writer = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        writer.writeheader()
        f.flush()
        task = bar.add_task("sweep", total=len(specs), bad=0)

        def on_row(row: dict[str, Any]) -> None:
            writer.writerow({k: "" if v is None else v for k, v in row.items()})
            f.flush()
            rows.append(row)
            if row_failed(row):
                bar.console.print(f"{row['run']}: {row['verdict']}", markup=False,
                                  soft_wrap=True)
            bar.update(task, advance=1, bad=sum(map(row_failed, rows)))

        interrupted = run_pool(specs, jobs, work, keep, perturb_m, on_row)
    if interrupted:
        # What killed workers were writing is no run's log, nor is a log whose run finished
        # as Ctrl-C came, before its row reached this process: every log left has its row.
        listed = {f"{row['run']}.mcap" for row in rows}
        for p in work.iterdir():
            if p.name.endswith(PARTIAL) or (p.suffix == ".mcap" and p.name not in listed):
                with contextlib.suppress(OSError):
                    p.unlink()
    return rows, interrupted
