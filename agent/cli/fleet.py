"""`fiedler run | estop | router`: the commands that act on a whole fleet.

run starts every process of the experiment (agent/runtime/orchestrator.py), estop stops
every bridge, router joins fleets across subnets.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Annotated

import typer
import zenoh
from fiedler.agent.cli.common import (
    clock_of,
    load_experiment,
    out_dir,
    out_file,
    overrides,
    preflight,
    warn_if_too_short,
)
from fiedler.agent.cli.hardware import vicon_emulator_options
from fiedler.agent.cli.options import (
    ClockOpt,
    ConfigArg,
    ConnectOpt,
    FleetOpt,
    ListenOpt,
    LiveOpt,
    Logs,
    Net,
    RunBackend,
    RunMocap,
    ZenohCfgOpt,
    grouped,
)
from fiedler.agent.config import ConfigError, ExperimentConfig
from fiedler.agent.net import wire
from fiedler.agent.net.transport import open_session, zenoh_config
from fiedler.agent.runtime.process_shell import fleet_name, serve, stop_on_signals

log = logging.getLogger(__name__)


def _with_flags(cfg: ExperimentConfig, path: Path, duration: float | None,
                faults: dict[str, float]) -> ExperimentConfig:
    """cfg with --duration and --net-* applied, validated like the file."""
    flags: dict[str, object] = {"--duration": duration, "--net-delay": faults.get("delay_s"),
                                "--net-jitter": faults.get("jitter_s"),
                                "--net-loss": faults.get("loss")}
    sections: dict[str, object] = {}
    if duration is not None:
        sections["duration_s"] = duration
    if faults:
        sections["runtime"] = {"faults": {**cfg.runtime.faults.model_dump(), **faults}}
    return overrides(cfg, path, flags, **sections)


@grouped
def run_cmd(
    config: ConfigArg,
    duration: Annotated[float | None, typer.Option(
        help="Experiment time in seconds [default: duration_s of the config].")] = None,
    out: Annotated[Path | None, typer.Option(
        help="MCAP file [default: out/<name>.mcap; its folder is created].",
        dir_okay=False)] = None,
    clock: ClockOpt = None,
    backend: Annotated[RunBackend, typer.Option(
        help="loopback (simulated Create in the bridge) or virtual-create (the serial "
        "path: per robot a `fiedler virtual-create` OI emulator on a pty and a bridge "
        "with --backend create on it; real time only).")] = RunBackend.loopback,
    mocap: Annotated[RunMocap, typer.Option(
        help="sim (sampled true poses) or vicon-udp (`fiedler vicon-emulator` sends "
        "Tracker UDP datagrams to `fiedler mocap --source vicon-udp`; real time only).")]
    = RunMocap.sim,
    fleet: FleetOpt = None,
    connect: Annotated[list[str] | None, typer.Option(
        "--connect", help="Extra Zenoh endpoint every process connects to, e.g. a "
        "monitoring session or router (repeatable).")] = None,
    report_dir: Annotated[Path | None, typer.Option(
        help="Where the report goes [default: next to the MCAP, <stem>_report/].")]
    = None,
    report: Annotated[bool, typer.Option(
        "--report/--no-report", help="Write PNG plots and metrics.json.")] = True,
    status: Annotated[bool, typer.Option(
        help="Live status table (default on a terminal).")] = True,
    net_delay: Annotated[float | None, typer.Option(
        help="Injected mean delay of every peer message, seconds (runtime.faults.delay_s)."
    )] = None,
    net_jitter: Annotated[float | None, typer.Option(
        help="Injected delay spread: uniform in delay ± jitter, seconds "
        "(runtime.faults.jitter_s).")] = None,
    net_loss: Annotated[float | None, typer.Option(
        help="Injected probability that a peer message is lost (runtime.faults.loss).")]
    = None,
    live: LiveOpt = None,
    *,
    logs: Logs,
) -> None:
    """Run the whole fleet as separate processes on peer-to-peer Zenoh, record, report.

    Starts N agents, N bridges, the mocap adapter and the recorder; stops them in order
    (agents first, so the robots get zero commands); exits 1 when a process died or the
    verdict is not clean (true λ2 > 1e-6, d_min > r, every robot released, a complete
    log: README "Exit codes"). Everything each process would refuse is checked before
    the first one starts.
    """
    from fiedler.agent.log.live import parse_address
    from fiedler.agent.runtime.orchestrator import (
        RunOptions,
        check_options,
        default_out,
        run_fleet,
    )

    level = logs.start()
    path, cfg = load_experiment(config)
    faults = {k: v for k, v in (("delay_s", net_delay), ("jitter_s", net_jitter),
                                ("loss", net_loss)) if v is not None}
    cfg_run = _with_flags(cfg, path, duration, faults)
    if duration is not None:
        duration = cfg_run.duration_s
    if live is not None:
        parse_address(live)  # refuse a bad address before starting anything
    preflight(cfg_run, path)
    warn_if_too_short(cfg_run)
    zenoh_config(cfg.runtime, connect=connect or ())  # endpoints, runtime.zenoh_config
    opts = RunOptions(
        faults=faults or None,
        config_path=path, duration_s=duration, out=out or default_out(cfg),
        clock=clock_of(cfg, clock), backend=str(backend), mocap=str(mocap),
        fleet=fleet_name(cfg, fleet), report_dir=report_dir, report=report,
        status=status and not logs.quiet, log_level=level, connect=tuple(connect or ()),
        live=live,
    )
    problem = check_options(opts)
    if problem:
        raise ConfigError(problem)
    if opts.mocap == "vicon-udp":
        vicon_emulator_options(cfg)
    out_file(opts.out, "--out")  # type: ignore[arg-type]
    if report_dir is not None:
        out_dir(report_dir, "--report-dir")
    code = run_fleet(cfg, opts)
    raise typer.Exit(code)


@grouped
def estop_cmd(
    config: ConfigArg,
    clear: Annotated[bool, typer.Option(
        "--clear", help="Release a latched estop (the bridges drive again on fresh "
        "commands).")] = False,
    timeout: Annotated[float, typer.Option(
        min=0.05, help="Seconds to keep repeating before naming the bridges that did not "
        "acknowledge.")] = 2.0,
    *,
    net: Net,
    logs: Logs,
) -> None:
    """Emergency stop of the whole fleet, repeated until every bridge acknowledges.

    Every bridge latches the estop (wheels stopped, commands ignored) until `fiedler estop
    --clear`. Exit code 0 when every bridge of the config acknowledged, 1 otherwise (the
    line names the bridges that did not). With security on it needs the operator
    certificate.
    """
    from fiedler.agent.net.estop import EstopSender

    logs.start()
    path, cfg = load_experiment(config)

    def body(s: zenoh.Session, cfg: ExperimentConfig, k: wire.KeySpace,
             stop: threading.Event) -> None:
        sender = EstopSender(s, k, frozenset(cfg.robot_ids))
        try:
            result = sender.send(not clear, timeout_s=timeout)
        finally:
            sender.close()
        typer.echo(result.describe())
        if not result.landed:
            raise typer.Exit(1)

    serve(cfg, net.endpoints(), body, identity="operator", config_path=path)


@grouped
def router_cmd(
    listen: ListenOpt = None,
    connect: ConnectOpt = None,
    zenoh_cfg: ZenohCfgOpt = None,
    config: Annotated[str | None, typer.Option(
        "--config", metavar="CONFIG",
        help="Experiment YAML (or a shipped config's name): with a `security:` section "
        "the router uses the `router` certificate, TLS with mutual authentication, and "
        "the fleet's access-control "
        "rules (behind a router they must be on the router: it is the sender).")] = None,
    fleet: FleetOpt = None,
    *,
    logs: Logs,
) -> None:
    """Run a Zenoh router (for larger fleets or across subnets) until Ctrl-C.

    Point every process at it with --connect tcp/<router-host>:7447 (tls/… with security).
    """
    from fiedler.agent.config import RuntimeConfig
    from fiedler.agent.net.security import session_security

    logs.start(default="info")
    sec = None
    if config is not None:
        cfg_path, cfg = load_experiment(config)
        sec = session_security(cfg, cfg_path, "router", wire.KeySpace(fleet_name(cfg, fleet)))
    eps = listen or [f"{'tls' if sec else 'tcp'}/0.0.0.0:7447"]
    zc = zenoh_config(RuntimeConfig(), listen=eps, connect=connect or (), mode="router",
                      config_file=zenoh_cfg, security=sec)
    with stop_on_signals() as stop, open_session(zc) as session:
        log.info("router %s listening on %s", session.info.zid(), eps)
        if not logs.quiet:
            typer.echo(f"fiedler router listening on {', '.join(eps)} (Ctrl-C to stop)")
        while not stop.wait(0.2):
            pass
