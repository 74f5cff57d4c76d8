"""The `fiedler` command: the composition root that joins agent, bridge and mocap commands."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Annotated

import typer
from fiedler.agent.cli import fleet, hardware, processes, security, sweep
from fiedler.agent.cli.common import (
    load_experiment,
    out_dir,
    out_file,
    overrides,
    preflight,
    setup_logging,
    shipped_configs,
    simulate_logged,
    warn_if_too_short,
)
from fiedler.agent.cli.common import log_level as effective_level
from fiedler.agent.cli.options import ConfigArg, Logs, QuietOpt, VerboseOpt, grouped
from fiedler.agent.config import ConfigError, config_json_schema
from fiedler.agent.core.estimator import EstimatorGainError
from fiedler.agent.report.verdict import EXIT_FAILED

app = typer.Typer(
    name="fiedler",
    help="Decentralized connectivity-preserving formation control for iRobot Creates "
    "(Poonawala, Satici, Eckert, Spong) over Zenoh peer-to-peer.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # Plain help: rich markup would eat every bracketed unit and default ("[s]", "[default: …]").
    rich_markup_mode=None,
)
config_app = typer.Typer(help="List, show, check and describe experiment configuration files.",
                         no_args_is_help=True)
app.add_typer(config_app, name="config")


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        try:
            typer.echo(f"fiedler {version('fiedler')}")
        except PackageNotFoundError:  # pragma: no cover - run from a tree without metadata
            typer.echo("fiedler (not installed)")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option(
        "--version", callback=_version, is_eager=True, help="Print the version and exit.")]
    = False,
) -> None:
    """Decentralized connectivity-preserving formation control for iRobot Creates
    (Poonawala, Satici, Eckert, Spong) over Zenoh peer-to-peer."""


log_app = typer.Typer(help="Inspect and repair MCAP experiment logs.", no_args_is_help=True)
app.add_typer(log_app, name="log")


@log_app.command("repair")
def log_repair(
    src: Annotated[Path, typer.Argument(help="Damaged or cut-short MCAP file.")],
    dst: Annotated[Path, typer.Argument(help="Repaired MCAP file to write.")],
    verbose: VerboseOpt = 0,
    quiet: QuietOpt = False,
) -> None:
    """Copy every readable chunk of SRC into a complete MCAP file DST (like `mcap recover`).

    A recorder killed mid-run leaves no summary or footer, which stock MCAP readers refuse;
    a flipped byte spoils one chunk. DST holds every message, channel, schema and metadata
    record that could be read, with a fresh index, plus a `repair` metadata record naming
    what was lost. Exit code 1 when something was lost, 0 when SRC was only missing its end.
    """
    from fiedler.agent.log.mcap_recover import repair

    if not src.is_file():
        raise ConfigError(f"{src}: no such file")
    if src.resolve() == dst.resolve():
        raise ConfigError("repair writes a new file: DST must differ from SRC")
    setup_logging(effective_level(None, verbose, quiet), quiet)
    s = repair(src, dst)
    typer.echo(f"repaired {src} -> {dst}: {len(s.messages)} messages from {s.chunks_read} "
               f"chunks ({'footer found' if s.footer else 'no footer: cut short'})")
    for r in s.lost:
        d = r.as_dict()
        when = "" if d["t_start_s"] is None else f", t {d['t_start_s']:.2f}-{d['t_end_s']:.2f} s"
        typer.echo(f"  lost: offset {r.offset} ({r.length} B): {r.reason}{when}")
    if s.orphan_messages:
        typer.echo(f"  lost: {s.orphan_messages} messages whose channel record was damaged")
    lost_data = [r for r in s.lost if not r.reason.startswith("file ends")]
    if lost_data or s.orphan_messages:
        raise typer.Exit(EXIT_FAILED)


@config_app.command("schema")
def config_schema() -> None:
    """Print the JSON Schema of an experiment YAML file."""
    typer.echo(json.dumps(config_json_schema(), indent=2))


@config_app.command("list")
def config_list() -> None:
    """List the example experiments that ship with fiedler (usable by name everywhere)."""
    for name, path in shipped_configs().items():
        _, cfg = load_experiment(path)
        what = cfg.description.strip().splitlines()[0] if cfg.description.strip() else ""
        typer.echo(f"{name:<22} {len(cfg.robots)} robots, {cfg.duration_s:g} s  {what}")


@config_app.command("show")
def config_show(name: ConfigArg) -> None:
    """Print a config file (a shipped one by name) as it is; copy it to start your own."""
    path, _cfg = load_experiment(name)
    typer.echo(path.read_text(encoding="utf-8"), nl=False)


@config_app.command("validate")
def config_validate(
    config: Annotated[list[str], typer.Argument(help="Experiment YAML files or shipped names.",
                                                show_default=False, metavar="CONFIG")],
    verbose: VerboseOpt = 0,
    quiet: QuietOpt = False,
) -> None:
    """Check config files as every command would (fields, bounds, relations, estimator gains);
    exit 0 when all are fine, 2 at the first that is not."""
    for arg in config:
        path, cfg = load_experiment(arg)
        preflight(cfg, path)
        if not quiet:
            typer.echo(f"{path}: ok ({cfg.name}: {len(cfg.robots)} robots, {cfg.duration_s:g} s "
                       f"at {cfg.rate_hz:g} Hz, {cfg.n_ticks} ticks)")


@app.command()
@grouped
def simulate(
    config: ConfigArg,
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="MCAP log to write [default: out/<name>.mcap; its "
                     "folder is created]."),
    ] = None,
    oracle: Annotated[
        bool, typer.Option("--oracle", help="Feed the true λ2 to every robot instead of λ̂2.")
    ] = False,
    seed: Annotated[int | None, typer.Option(
        help="Override the config's random seed (>= 0).")] = None,
    duration: Annotated[
        float | None, typer.Option(help="Override the duration [s], in (0, 86400].")
    ] = None,
    report: Annotated[
        bool,
        typer.Option(
            "--report/--no-report",
            help="Write the report (index.html, PNG plots, animation.gif, metrics.json).",
        ),
    ] = True,
    log_every: Annotated[
        int | None, typer.Option(help="Log every n-th tick (default: sim.log_every).", min=1)
    ] = None,
    *,
    logs: Logs,
) -> None:
    """Run an experiment in the in-process reference simulator (no network, deterministic).

    Every robot runs the same per-agent tick as `fiedler agent`, seeing only its own mocap pose
    and the messages its peers published one tick earlier. Writes an MCAP log (open it in
    Foxglove) and, unless --no-report, a report directory next to it.
    """
    from fiedler.agent.core.linkstate import TRACK_FROM
    from fiedler.agent.log.writer import LogWriter
    from fiedler.agent.runtime import jit_cache
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    logs.setup()
    path, cfg = load_experiment(config)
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
    flags = {"--seed": seed, "--duration": duration, "--log-every": log_every}
    cfg = overrides(cfg, path, flags, **over)
    preflight(cfg, path)
    warn_if_too_short(cfg)
    out = out_file(out or Path("out") / f"{cfg.name}.mcap", "--out")
    if report:
        out_dir(out.with_name(out.stem + "_report"), "--out (its report folder)")
    console = Console(stderr=True, quiet=logs.quiet)
    warm_key = "simulate " + ("tracked" if len(cfg.robots) >= TRACK_FROM else "exact")
    if not jit_cache.is_warm(warm_key):  # numba compiles on first use: say what the wait is
        console.print("compiling the simulator for this checkout (once; ~15–40 s) …",
                      markup=False)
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

        simulate_logged(cfg, log, progress=progress)
    jit_cache.mark_warm(warm_key)
    wall = time.perf_counter() - t0
    console.print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB) in {wall:.1f} s", markup=False)
    # The summary is computed from the log just written, by the same code as `fiedler report`.
    from fiedler.agent.log.reader import read_log
    from fiedler.agent.report.metrics import compute_metrics
    from fiedler.agent.report.summary import print_summary
    from fiedler.agent.report.write import write_report

    data = read_log(out)
    if report:
        report_dir = out.with_name(out.stem + "_report")
        metrics = write_report(data, report_dir)
    else:
        metrics = compute_metrics(data)
    print_summary(console, metrics, f"{cfg.name}: {cfg.duration_s:g} s simulated in {wall:.1f} s")
    if report:
        console.print(
            f"report: {report_dir}/index.html (plots, animation.gif, metrics.json)", markup=False
        )
    failed = metrics.get("verdict", {}).get("failed", [])
    if failed:
        console.print(f"verdict: NOT a clean result, failed: {', '.join(failed)}",
                      style="red", markup=False)
        for name, why in metrics["verdict"].get("reasons", {}).items():
            console.print(f"  {name}: {why}", style="red", markup=False, soft_wrap=True)
        raise typer.Exit(EXIT_FAILED)


@app.command()
@grouped
def report(
    log: Annotated[Path, typer.Argument(help="MCAP file written by simulate, run or record.")],
    report_dir: Annotated[
        Path | None, typer.Option("--out", "-o", help="Directory [default: <log>_report/; "
                                  "created].")
    ] = None,
    *,
    logs: Logs,
) -> None:
    """Write the report (index.html, PNG plots, animation.gif, metrics.json) from an MCAP log
    and print the same summary table as `simulate` (reads nothing but the MCAP file)."""
    from fiedler.agent.log.reader import LogFormatError
    from fiedler.agent.report.verdict import completeness_lines
    from fiedler.agent.report.write import write_report

    logs.setup()
    if log.is_dir():
        raise ConfigError(f"{log}: is a directory, not an MCAP file")
    if not log.is_file():
        raise ConfigError(f"{log}: no such file")
    dest = out_dir(report_dir or log.with_name(log.stem + "_report"), "--out")
    try:
        metrics = write_report(log, dest)
    except LogFormatError as err:
        raise ConfigError(f"{log}: not a fiedler MCAP log ({err})") from None
    checks = metrics.get("checks", {})
    if logs.quiet:
        return
    from fiedler.agent.report.summary import print_summary
    from rich.console import Console

    console = Console()
    title = f"{metrics['experiment']}: {metrics['t_end_s']:.1f} s logged ({metrics['source']})"
    print_summary(console, metrics, title)
    typer.echo(f"report: {dest}/index.html")
    for line in completeness_lines(metrics.get("completeness")):
        typer.echo(line)
    for name, value in checks.items():
        typer.echo(f"  {name}: {value}")
    failed = metrics.get("verdict", {}).get("failed", [])
    if failed:
        typer.secho(f"verdict: NOT a clean result, failed: {', '.join(failed)}", fg="red",
                    err=True)
        for name, why in metrics["verdict"].get("reasons", {}).items():
            typer.secho(f"  {name}: {why}", fg="red", err=True)
        raise typer.Exit(EXIT_FAILED)


LAYOUT_FILE = Path("fiedler-layout.json")
DEFAULT_LAYOUT_CONFIG = "formation"


@app.command("layout")
@grouped
def layout_cmd(
    config: Annotated[str | None, typer.Argument(
        help="Experiment YAML file, or the name of a shipped config, whose robots the layout "
        "plots [default: formation, the six robots of configs/formation.yaml].",
        show_default=False, metavar="CONFIG")] = None,
    out: Annotated[Path | None, typer.Option(
        "--out", "-o", metavar="FILE.json", help="Layout file to write, or - for standard "
        "output [default: fiedler-layout.json; its folder is created].")] = None,
    *,
    logs: Logs,
) -> None:
    """Write a Foxglove layout for CONFIG's robots, which Foxglove and Lichtblick import.

    Its panels: the 3D view of the world frame (each robot's pose and frame, its r and R
    circles, the goals and the communication graph), λ2 against every robot's λ̂2, d_min
    against r and R, every robot's commanded v and ω against their limits, and the events.
    Import it with "Layouts → Import from file", then open an MCAP log, or connect to a run
    started with `fiedler run CONFIG --live 8765` at ws://127.0.0.1:8765.
    """
    from fiedler.agent.log.foxglove_layout import config_layout

    logs.setup()
    path, cfg = load_experiment(config or DEFAULT_LAYOUT_CONFIG)
    text = json.dumps(config_layout(cfg), indent=2, ensure_ascii=False, allow_nan=False) + "\n"
    if out is not None and str(out) == "-":
        typer.echo(text, nl=False)
        return
    dest = out_file(out or LAYOUT_FILE, "--out")
    dest.write_text(text, encoding="utf-8")
    if not logs.quiet:
        typer.echo(f"wrote {dest}: Foxglove layout for {cfg.name} ({len(cfg.robots)} robots: "
                   f"{', '.join(map(str, cfg.robot_ids))}) from {path}")
        typer.echo('import it with "Layouts → Import from file" in Foxglove or Lichtblick')


# --- command registration -------------------------------------------------------------------
# Each area defines its commands in its own module (processes, fleet, hardware, security); this
# is the only place that joins agent, bridge and mocap. The commands in `fiedler --help`'s order.
app.command("sweep")(sweep.sweep_cmd)  # beside simulate, whose runs it makes
security.register(app)  # keys init
for _name, _command in (
    ("agent", processes.agent_cmd),
    ("bridge", processes.bridge_cmd),
    ("mocap", processes.mocap_cmd),
    ("record", processes.record_cmd),
    ("estop", fleet.estop_cmd),
    ("router", fleet.router_cmd),
    ("virtual-create", hardware.virtual_create_cmd),
    ("vicon-emulator", hardware.vicon_emulator_cmd),
    ("run", fleet.run_cmd),
):
    app.command(_name)(_command)


def _first_sentence(doc: str | None) -> str | None:
    """The docstring's first sentence, whole: click cuts a command's help at about 45
    characters with "..." in `fiedler --help` unless it is given as short_help."""
    if not doc:
        return None
    text = " ".join(doc.strip().split("\n\n")[0].split())
    end = text.find(". ")
    return text if end < 0 else text[:end + 1]


def _whole_short_help(group: typer.Typer) -> None:
    """Every command's and sub-group's first sentence as its short help, at every level."""
    for info in group.registered_commands:
        if info.short_help is None and info.callback is not None:
            info.short_help = _first_sentence(info.callback.__doc__)
    for sub in group.registered_groups:
        if sub.typer_instance is not None:
            if isinstance(sub.typer_instance.info.help, str):
                sub.short_help = _first_sentence(sub.typer_instance.info.help)
            _whole_short_help(sub.typer_instance)


_whole_short_help(app)
# --- end of command registration ------------------------------------------------------------


def one_line(msg: str) -> str:
    """A list-shaped message ("gains rejected:\n  - a\n  - b") as one line ("...: a; b")."""
    return " ".join(msg.replace(":\n  - ", ": ").replace("\n  - ", "; ").split())


def main() -> None:
    """Console-script entry point: bad input ends in one line and exit code 2, not a traceback.

    Usage errors (an unknown option, a value outside the choices) are one line too, naming the
    command and the flag, instead of click's framed box.
    """
    from typer._click.exceptions import ClickException, NoArgsIsHelpError, UsageError

    try:
        code = app(standalone_mode=False, prog_name="fiedler")
    except NoArgsIsHelpError as err:
        from typer import rich_utils

        rich_utils.rich_format_error(err)
        sys.exit(err.exit_code)
    except UsageError as err:
        cmd = err.ctx.command_path if err.ctx is not None else "fiedler"
        msg = " ".join(err.format_message().replace("Value error, ", "").split())
        typer.secho(f"error: {cmd}: {msg} (see {cmd} --help)", fg=typer.colors.RED, err=True)
        sys.exit(err.exit_code)
    except ClickException as err:
        typer.secho(f"error: {' '.join(err.format_message().split())}", fg=typer.colors.RED,
                    err=True)
        sys.exit(err.exit_code)
    except (ConfigError, EstimatorGainError) as err:
        typer.secho(f"error: {one_line(str(err))}", fg=typer.colors.RED, err=True)
        sys.exit(2)
    except OSError as err:  # a file or device the checks could not foresee: one line
        where = f"{err.filename}: " if err.filename else ""
        typer.secho(f"error: {where}{err.strerror or err}", fg=typer.colors.RED, err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        typer.secho("interrupted", fg=typer.colors.YELLOW, err=True)
        sys.exit(130)
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
