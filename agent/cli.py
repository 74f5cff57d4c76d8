"""The `fiedler` command: the composition root that joins agent, bridge and mocap commands."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Annotated

import typer
from fiedler.agent.config import ConfigError, config_json_schema, load_config
from fiedler.agent.core.estimator import EstimatorGainError
from fiedler.agent.runtime_cli import register as register_runtime
from fiedler.agent.security_cli import register as register_keys

app = typer.Typer(
    name="fiedler",
    help="Decentralized connectivity-preserving formation control for iRobot Creates "
    "(Poonawala, Satici, Eckert, Spong) over Zenoh peer-to-peer.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
config_app = typer.Typer(help="Inspect experiment configuration files.", no_args_is_help=True)
app.add_typer(config_app, name="config")


@config_app.command("schema")
def config_schema() -> None:
    """Print the JSON Schema of an experiment YAML file."""
    typer.echo(json.dumps(config_json_schema(), indent=2))


@app.command()
def simulate(
    config: Annotated[Path, typer.Argument(help="Experiment YAML file (see configs/).")],
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="MCAP log to write [default: out/<name>.mcap]."),
    ] = None,
    oracle: Annotated[
        bool, typer.Option("--oracle", help="Feed the true λ2 to every robot instead of λ̂2.")
    ] = False,
    seed: Annotated[int | None, typer.Option(help="Override the config's random seed.")] = None,
    duration: Annotated[
        float | None, typer.Option(help="Override the duration [s].", min=0.01)
    ] = None,
    report: Annotated[
        bool, typer.Option("--report/--no-report", help="Write PNG plots and metrics.json.")
    ] = True,
    log_every: Annotated[
        int | None, typer.Option(help="Log every n-th tick (default: sim.log_every).", min=1)
    ] = None,
) -> None:
    """Run an experiment in the in-process reference simulator (no network, deterministic).

    Every robot runs the same per-agent tick as `fiedler agent`, seeing only its own mocap pose
    and the messages its peers published one tick earlier. Writes an MCAP log (open it in
    Foxglove) and, unless --no-report, a report directory next to it.
    """
    from fiedler.agent.recording import LogWriter
    from fiedler.agent.simulator import simulate as run_simulation
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    cfg = load_config(config)
    sim_over: dict[str, object] = {}
    if oracle:
        sim_over["oracle"] = True
    if log_every is not None:
        sim_over["log_every"] = log_every
    over: dict[str, object] = {}
    if sim_over:
        over["sim"] = sim_over
    if seed is not None:
        over["seed"] = seed
    if duration is not None:
        over["duration_s"] = duration
    if over:
        cfg = cfg.with_overrides(**over)
    out = out or Path("out") / f"{cfg.name}.mcap"
    out.parent.mkdir(parents=True, exist_ok=True)
    console = Console(stderr=True)
    t0 = time.perf_counter()
    with (
        LogWriter(out, cfg, source="simulate") as log,
        Progress(
            TextColumn(f"[bold]{cfg.name}[/]"),
            BarColumn(),
            TextColumn("{task.fields[sim_t]:>6.1f} s simulated"),
            TimeRemainingColumn(),
            console=console,
            transient=True,
        ) as bar,
    ):
        task = bar.add_task("sim", total=cfg.n_ticks, sim_t=0.0)

        def progress(done: int, total: int) -> None:
            if done % 50 == 0 or done == total:
                bar.update(task, completed=done, sim_t=done * cfg.dt)

        result = run_simulation(cfg, log=log, progress=progress)
    wall = time.perf_counter() - t0
    console.print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB) in {wall:.1f} s")
    _print_sim_summary(console, result, wall)
    if report:
        from fiedler.agent.report import write_report

        report_dir = out.with_name(out.stem + "_report")
        write_report(out, report_dir)
        console.print(f"report: {report_dir}/ (PNG plots, metrics.json)")


def _print_sim_summary(console: object, result: object, wall: float) -> None:
    """The closing table of `fiedler simulate`: per robot, then the paper's fleet checks."""
    import numpy as np
    from rich.table import Table

    cfg = result.config  # type: ignore[attr-defined]
    errors = result.formation_errors()  # type: ignore[attr-defined]
    table = Table(title=f"{cfg.name}: {cfg.duration_s:.0f} s simulated in {wall:.1f} s")
    for col in ("robot", "released at [s]", "final λ̂2", "goal error [m]", "path [m]"):
        table.add_column(col, justify="right")
    for k, rid in enumerate(result.ids):  # type: ignore[attr-defined]
        rel = result.released[:, k]  # type: ignore[attr-defined]
        rel_t = f"{result.t[np.argmax(rel)]:.2f}" if rel.any() else "never"  # type: ignore[attr-defined]
        xy = result.pose[:, k, :2]  # type: ignore[attr-defined]
        path = float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))
        err = f"{errors[rid]:.3f}" if rid in errors else "-"
        lam = f"{result.lambda2_hat[-1, k]:.3f}"  # type: ignore[attr-defined]
        table.add_row(str(rid), rel_t, lam, err, f"{path:.2f}")
    console.print(table)  # type: ignore[attr-defined]
    lam2 = result.lambda2  # type: ignore[attr-defined]
    d_min = float(np.nanmin(result.d_min))  # type: ignore[attr-defined]
    ok_conn = bool(np.nanmin(lam2) > 0)
    ok_coll = d_min > cfg.control.r
    console.print(  # type: ignore[attr-defined]
        f"true λ2: min {np.nanmin(lam2):.3f}, final {lam2[-1]:.3f} "
        f"({'connected throughout' if ok_conn else 'DISCONNECTED'}); "
        f"closest pair {d_min:.3f} m vs r = {cfg.control.r} m "
        f"({'no collision' if ok_coll else 'COLLISION'})"
    )


@app.command()
def report(
    log: Annotated[Path, typer.Argument(help="MCAP file written by simulate, run or record.")],
    out_dir: Annotated[
        Path | None, typer.Option("--out", "-o", help="Directory [default: <log>_report/].")
    ] = None,
) -> None:
    """Write PNG plots and metrics.json from an MCAP log (reads nothing but the MCAP file)."""
    from fiedler.agent.recording import LogFormatError
    from fiedler.agent.report import write_report

    if not log.is_file():
        raise ConfigError(f"{log}: no such file")
    out_dir = out_dir or log.with_name(log.stem + "_report")
    try:
        metrics = write_report(log, out_dir)
    except LogFormatError as err:
        raise ConfigError(f"{log}: not a fiedler MCAP log ({err})") from None
    checks = metrics.get("checks", {})
    typer.echo(f"report: {out_dir}/")
    for name, value in checks.items():
        typer.echo(f"  {name}: {value}")


# --- command registration -------------------------------------------------------------------
# Each area defines its commands in its own module with `register(app)`; this is the only place
# that joins agent, bridge and mocap. One call per module, sorted.
register_keys(app)  # keys init
register_runtime(app)  # agent, bridge, mocap, record, run, estop, router, virtual-create, ...
# --- end of command registration ------------------------------------------------------------


def main() -> None:
    """Console-script entry point: config errors end in a clear message, not a traceback."""
    try:
        app()
    except (ConfigError, EstimatorGainError) as err:
        typer.secho(f"error: {err}", fg=typer.colors.RED, err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.secho("interrupted", fg=typer.colors.YELLOW, err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
