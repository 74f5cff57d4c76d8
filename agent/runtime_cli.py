"""Runtime commands of `fiedler`: agent, bridge, mocap, record, run, router.

This module is part of the composition root (registered from agent/cli.py): it is where the
agent, bridge and mocap packages are joined, each process gets its Zenoh session
(agent.transport) and its stop flag (SIGINT/SIGTERM), and backends and pose sources are picked
by name. The services themselves live in agent/process.py, bridge/service.py,
mocap/service.py, agent/recorder.py and agent/orchestrator.py.
"""

from __future__ import annotations

import logging
import re
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer
import zenoh

from agent import wire
from agent.config import ConfigError, ExperimentConfig, load_config
from agent.ports import DriveBackend, PoseSource
from agent.state import Pose2D
from agent.transport import open_session, zenoh_config

log = logging.getLogger(__name__)

ConfigArg = Annotated[
    Path, typer.Argument(help="Experiment YAML file.", exists=True, dir_okay=False)
]
FleetOpt = Annotated[
    str | None,
    typer.Option(help="Fleet namespace (key chunk); default runtime.fleet or the config name."),
]
ListenOpt = Annotated[
    list[str] | None,
    typer.Option("--listen", help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7450 "
                 "(repeatable; default runtime.listen)."),
]
ConnectOpt = Annotated[
    list[str] | None,
    typer.Option("--connect", help="Zenoh endpoint to connect to (repeatable; default "
                 "runtime.connect)."),
]
ZenohCfgOpt = Annotated[
    Path | None,
    typer.Option("--zenoh-config", help="Zenoh json5 file used as the base config.",
                 exists=True, dir_okay=False),
]
ClockOpt = Annotated[
    str | None,
    typer.Option("--clock", help="realtime (hardware; default runtime.clock) or lockstep "
                 "(deterministic loopback world)."),
]
LogLevelOpt = Annotated[str, typer.Option("--log-level", help="Python log level.")]


def fleet_name(cfg: ExperimentConfig, fleet: str | None) -> str:
    """The fleet namespace: --fleet, else runtime.fleet, else the sanitized config name."""
    name = fleet or cfg.runtime.fleet or re.sub(r"[^A-Za-z0-9_-]+", "_", cfg.name) or "fleet"
    try:
        wire.KeySpace(name)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    return name


def _clock(cfg: ExperimentConfig, clock: str | None) -> str:
    c = clock or cfg.runtime.clock
    if c not in ("realtime", "lockstep"):
        raise typer.BadParameter(f"--clock must be realtime or lockstep, got {c!r}")
    return c


def _setup_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    zenoh.init_log_from_env_or("error")


@contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """A stop flag set by SIGINT or SIGTERM (the service loops poll it)."""
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _serve(
    config: Path,
    fleet: str | None,
    listen: list[str] | None,
    connect: list[str] | None,
    zcfg: Path | None,
    body: Callable[[zenoh.Session, ExperimentConfig, wire.KeySpace, threading.Event], None],
    *,
    mode: str | None = None,
) -> None:
    cfg = load_config(config)
    keys = wire.KeySpace(fleet_name(cfg, fleet))
    zc = zenoh_config(cfg.runtime, listen=listen or (), connect=connect or (), mode=mode,
                      config_file=zcfg)
    with stop_on_signals() as stop, open_session(zc) as session:
        body(session, cfg, keys, stop)


# --------------------------------------------------------------------------- factories


def make_backend(
    name: str, cfg: ExperimentConfig, robot_id: int, *, port: str | None, model: str | None
) -> DriveBackend:
    """A drive backend by name: loopback (simulated Create) or create / virtual-create."""
    robot = cfg.robot(robot_id)
    if name == "loopback":
        from bridge.loopback import LoopbackCreate

        b = cfg.bridge
        return LoopbackCreate(
            Pose2D(robot.start.x, robot.start.y, robot.start.theta),
            wheel_base=robot.wheel_base, wheel_speed_max=cfg.limits.wheel_speed_max,
            integration_hz=b.integration_hz, actuation_delay_s=b.actuation_delay_s,
            dead_zone_m_s=b.dead_zone_m_s,
        )
    if name == "create":
        from bridge.create_backend import CreateBackend, CreateBackendError

        if not port:
            raise ConfigError("--backend create needs --port DEV (e.g. /dev/ttyUSB0)")
        extra = cfg.bridge.model_extra or {}
        try:
            return CreateBackend(
                port, model or robot.model, full=bool(extra.get("full", False)),  # type: ignore[arg-type]
                wheel_speed_max=cfg.limits.wheel_speed_max,
            )
        except (CreateBackendError, ValueError) as err:
            raise ConfigError(f"create backend on {port}: {err}") from None
    raise ConfigError(f"unknown backend {name!r}; choose loopback or create (a virtual "
                      "Create is a create backend on the pty of `fiedler virtual-create`)")


def make_source(name: str, cfg: ExperimentConfig, path: Path | None) -> PoseSource | None:
    """A pose source by name; None means the simulated mocap (built by the service)."""
    if name == "sim":
        return None
    from mocap.errors import MocapError
    from mocap.sources import open_source

    try:
        return open_source(name, config=cfg, **({"path": str(path)} if path else {}))
    except (MocapError, OSError, ValueError) as err:
        raise ConfigError(f"mocap source {name!r}: {err}") from None


# --------------------------------------------------------------------------- commands


def register(app: typer.Typer) -> None:
    """Add the runtime commands to the `fiedler` app."""

    @app.command("agent")
    def agent_cmd(
        config: ConfigArg,
        robot_id: Annotated[int, typer.Option("--id", help="Robot id (as in the config).")],
        fleet: FleetOpt = None,
        listen: ListenOpt = None,
        connect: ConnectOpt = None,
        zenoh_cfg: ZenohCfgOpt = None,
        clock: ClockOpt = None,
        log_level: LogLevelOpt = "warning",
    ) -> None:
        """Run one robot's agent: mocap pose + neighbours' states in, (v, ω) out, on Zenoh.

        Ticks on every own mocap frame; warms up until the release test passes; Ctrl-C or
        SIGTERM publishes a zero command, closes the session and exits 0.
        """
        from agent.process import AgentLoop

        _setup_logging(log_level)

        def body(s: zenoh.Session, cfg: ExperimentConfig, k: wire.KeySpace,
                 stop: threading.Event) -> None:
            AgentLoop(s, cfg, robot_id, k, clock=_clock(cfg, clock), stop=stop).run()

        _serve(config, fleet, listen, connect, zenoh_cfg, body)

    @app.command("bridge")
    def bridge_cmd(
        config: ConfigArg,
        robot_id: Annotated[int, typer.Option("--id", help="Robot id (as in the config).")],
        backend: Annotated[str | None, typer.Option(
            help="loopback (simulated Create, publishes its true pose), create (serial) or "
            "virtual-create; default bridge.backend.")] = None,
        port: Annotated[str | None, typer.Option(help="Serial device (create backend).")] = None,
        model: Annotated[str | None, typer.Option(help="create1 | create2 (default: the "
                                                  "robot's model in the config).")] = None,
        deadman: Annotated[float | None, typer.Option(
            "--deadman", help="[s] zero the wheels after this long without a command; "
            "default bridge.deadman_s (0.2).")] = None,
        fleet: FleetOpt = None,
        listen: ListenOpt = None,
        connect: ConnectOpt = None,
        zenoh_cfg: ZenohCfgOpt = None,
        clock: ClockOpt = None,
        log_level: LogLevelOpt = "warning",
    ) -> None:
        """Run one robot's bridge: commands from Zenoh to the wheels, with a deadman and estop."""
        from bridge.service import BridgeService

        _setup_logging(log_level)

        def body(s: zenoh.Session, cfg: ExperimentConfig, k: wire.KeySpace,
                 stop: threading.Event) -> None:
            name = backend or cfg.bridge.backend
            be = make_backend(name, cfg, robot_id, port=port, model=model)
            lockstep = _clock(cfg, clock) == "lockstep"
            if lockstep and name != "loopback":
                be.close()
                raise ConfigError("--clock lockstep needs --backend loopback")
            BridgeService(
                s, k, robot_id, be, known_ids=frozenset(cfg.robot_ids),
                deadman_s=deadman or cfg.bridge.deadman_s, rate_hz=cfg.rate_hz,
                poll_hz=cfg.bridge.integration_hz, truth_hz=cfg.bridge.truth_hz,
                lockstep=lockstep, lockstep_timeout_s=cfg.runtime.lockstep_timeout_s,
                status_hz=cfg.runtime.status_hz, stop=stop,
            ).run()

        _serve(config, fleet, listen, connect, zenoh_cfg, body)

    @app.command("mocap")
    def mocap_cmd(
        config: ConfigArg,
        source: Annotated[str | None, typer.Option(
            help="sim (from the loopback true poses), vicon-udp or replay; default "
            "mocap.source.")] = None,
        replay_file: Annotated[Path | None, typer.Option(
            "--file", help="CSV export for --source replay.")] = None,
        duration: Annotated[float | None, typer.Option(
            help="[s] publish this long, then report done (default: duration_s for sim, "
            "forever otherwise).")] = None,
        wait_recorder: Annotated[bool, typer.Option(
            "--wait-recorder", help="Do not start before a recorder is up (fiedler run).")]
        = False,
        fleet: FleetOpt = None,
        listen: ListenOpt = None,
        connect: ConnectOpt = None,
        zenoh_cfg: ZenohCfgOpt = None,
        clock: ClockOpt = None,
        log_level: LogLevelOpt = "warning",
    ) -> None:
        """Run the mocap adapter: a pose source through the sanity gate onto the fleet keys."""
        from mocap.service import MocapService

        _setup_logging(log_level)

        def body(s: zenoh.Session, cfg: ExperimentConfig, k: wire.KeySpace,
                 stop: threading.Event) -> None:
            name = source or cfg.mocap.source
            src = make_source(name, cfg, replay_file)
            rate = cfg.mocap.rate_hz or cfg.rate_hz
            if duration is not None:
                frames: int | None = round(duration * rate)
            else:
                frames = round(cfg.duration_s * rate) if name == "sim" else None
            MocapService(s, k, cfg, source=src, lockstep=_clock(cfg, clock) == "lockstep",
                         max_frames=frames, stop=stop,
                         wait_for=("agent", "bridge", *(("recorder",) if wait_recorder else ())),
                         ).run()

        _serve(config, fleet, listen, connect, zenoh_cfg, body)

    @app.command("record")
    def record_cmd(
        config: ConfigArg,
        out: Annotated[Path, typer.Option(help="MCAP file to write.", dir_okay=False)],
        fleet: FleetOpt = None,
        listen: ListenOpt = None,
        connect: ConnectOpt = None,
        zenoh_cfg: ZenohCfgOpt = None,
        clock: ClockOpt = None,
        log_level: LogLevelOpt = "warning",
    ) -> None:
        """Record the whole fleet namespace into MCAP (the `fiedler simulate` layout + true λ2).

        Finalized on SIGINT/SIGTERM; a killed recorder leaves a file readable to its last chunk.
        """
        from agent.recorder import Recorder

        _setup_logging(log_level)

        def body(s: zenoh.Session, cfg: ExperimentConfig, k: wire.KeySpace,
                 stop: threading.Event) -> None:
            Recorder(s, k, cfg, out, stop=stop,
                     lockstep=_clock(cfg, clock) == "lockstep").run()

        _serve(config, fleet, listen, connect, zenoh_cfg, body)

    @app.command("router")
    def router_cmd(
        listen: ListenOpt = None,
        connect: ConnectOpt = None,
        zenoh_cfg: ZenohCfgOpt = None,
        log_level: LogLevelOpt = "info",
    ) -> None:
        """Run a Zenoh router (for larger fleets or across subnets) until Ctrl-C.

        Point every process at it with --connect tcp/<router-host>:7447.
        """
        from agent.config import RuntimeConfig

        _setup_logging(log_level)
        eps = listen or ["tcp/0.0.0.0:7447"]
        zc = zenoh_config(RuntimeConfig(), listen=eps, connect=connect or (), mode="router",
                          config_file=zenoh_cfg)
        with stop_on_signals() as stop, open_session(zc) as session:
            log.info("router %s listening on %s", session.info.zid(), eps)
            typer.echo(f"fiedler router listening on {', '.join(eps)} (Ctrl-C to stop)")
            while not stop.wait(0.2):
                pass

    @app.command("run")
    def run_cmd(
        config: ConfigArg,
        duration: Annotated[float | None, typer.Option(
            help="[s] experiment time (default duration_s of the config).")] = None,
        out: Annotated[Path | None, typer.Option(
            help="MCAP file (default runs/<name>-<time>.mcap).", dir_okay=False)] = None,
        clock: ClockOpt = None,
        backend: Annotated[str, typer.Option(
            help="loopback or virtual-create.")] = "loopback",
        mocap: Annotated[str, typer.Option(help="sim or vicon-udp.")] = "sim",
        fleet: FleetOpt = None,
        connect: Annotated[list[str] | None, typer.Option(
            "--connect", help="Extra Zenoh endpoint every process connects to, e.g. a "
            "monitoring session or router (repeatable).")] = None,
        report_dir: Annotated[Path | None, typer.Option(
            help="Where the report goes (default: next to the MCAP, <stem>_report/).")] = None,
        no_report: Annotated[bool, typer.Option("--no-report", help="Skip the report.")] = False,
        status: Annotated[bool, typer.Option(
            help="Live status table (default on a terminal).")] = True,
        log_level: LogLevelOpt = "warning",
    ) -> None:
        """Run the whole fleet as separate processes on peer-to-peer Zenoh, record, report.

        Starts N agents, N bridges, the mocap adapter and the recorder; stops them in order
        (agents first, so the robots get zero commands); exits non-zero when a process died
        or a safety check (true λ2 > 0, d_min > r) failed.
        """
        from agent.orchestrator import RunOptions, run_fleet

        _setup_logging(log_level)
        cfg = load_config(config)
        opts = RunOptions(
            config_path=config, duration_s=duration, out=out, clock=_clock(cfg, clock),
            backend=backend, mocap=mocap, fleet=fleet_name(cfg, fleet),
            report_dir=report_dir, report=not no_report, status=status, log_level=log_level,
            connect=tuple(connect or ()),
        )
        code = run_fleet(cfg, opts)
        raise typer.Exit(code)
