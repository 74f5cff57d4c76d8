"""Runtime commands of `fiedler`: agent, bridge, mocap, record, run, estop, router,
virtual-create, vicon-emulator.

This module is part of the composition root (registered from agent/cli/main.py): it is where the
agent, bridge and mocap packages are joined, each process gets its Zenoh session
(agent.transport) and its stop flag (SIGINT/SIGTERM), and backends and pose sources are picked
by name. The services themselves live in agent/runtime/agent_loop.py, bridge/service.py,
mocap/service.py, agent/runtime/recorder.py and agent/runtime/orchestrator.py.
"""

from __future__ import annotations

import contextlib
import faulthandler
import logging
import math
import os
import re
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer
import zenoh
from fiedler.agent.cli.common import (
    BridgeBackend,
    Clock,
    LogLevelOpt,
    MocapSource,
    Model,
    OcclusionStyle,
    PresenceWatch,
    QuietOpt,
    RunBackend,
    RunMocap,
    SilenceWatch,
    VerboseOpt,
    events,
    link_path,
    load_experiment,
    log_level,
    out_dir,
    out_file,
    overrides,
    preflight,
    setup_logging,
)
from fiedler.agent.config import ConfigError, ExperimentConfig
from fiedler.agent.core.state import Pose2D
from fiedler.agent.interfaces import DriveBackend, PoseSource
from fiedler.agent.net import wire
from fiedler.agent.net.transport import open_session, zenoh_config
from fiedler.agent.runtime.signals import dump_stacks_on, signal_event

log = logging.getLogger(__name__)

ConfigArg = Annotated[str, typer.Argument(
    help="Experiment YAML file, or the name of a shipped config (`fiedler config list`).",
    show_default=False, metavar="CONFIG")]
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
    Clock | None,
    typer.Option("--clock", help="realtime (hardware) or lockstep (deterministic loopback "
                 "world) [default: runtime.clock]."),
]
DurationOpt = Annotated[float | None, typer.Option(
    "--duration", help="Seconds, in (0, 86400] [default: see above].")]


def check_duration(value: float | None, flag: str = "--duration") -> float | None:
    """A duration flag that is not a config field: in (0, 86400] s, finite."""
    if value is not None and not (math.isfinite(value) and 0.0 < value <= 86_400.0):
        raise ConfigError(f"{flag} {value}: must be a number of seconds in (0, 86400]")
    return value


def robot_of(cfg: ExperimentConfig, robot_id: int, source: str | Path) -> None:
    if robot_id not in cfg.robot_ids:
        raise ConfigError(f"--id {robot_id}: no such robot in {source}; ids are "
                          f"{cfg.robot_ids}")
LiveOpt = Annotated[str | None, typer.Option(
    "--live", metavar="[HOST:]PORT", help="Serve the log's channels live over the Foxglove "
    "WebSocket protocol (off by default; HOST defaults to 127.0.0.1, loopback only).")]


def fleet_name(cfg: ExperimentConfig, fleet: str | None) -> str:
    """The fleet namespace: --fleet, else runtime.fleet, else the sanitized config name."""
    name = fleet or cfg.runtime.fleet or re.sub(r"[^A-Za-z0-9_-]+", "_", cfg.name) or "fleet"
    try:
        wire.KeySpace(name)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    return name


def _clock(cfg: ExperimentConfig, clock: str | None) -> str:
    return str(clock or cfg.runtime.clock)


def _setup_logging(level: str | None, verbose: int = 0, quiet: bool = False,
                   default: str = "warning") -> str:
    eff = log_level(level, verbose, quiet, default)
    setup_logging(eff, quiet)
    zenoh.init_log_from_env_or("error")
    return eff


STOP_DEADLINE_S = 30.0  # [s] after SIGINT/SIGTERM a process exits, finished or not (above
# every deadline `fiedler run` gives its children, 20 s for the recorder)


ORPHAN_DEADLINE_S = 2.0  # [s] the same for a child whose `fiedler run` died (issue 10: < 3 s)


def _hard_exit(signum: int) -> None:
    # no logging here: the stuck thread may hold a handler's lock
    os.write(2, f"did not stop in time after signal {signum}: exiting now\n".encode())
    with contextlib.suppress(Exception):
        faulthandler.dump_traceback(all_threads=True)  # where it hung, for the log
    os._exit(128 + signum)


@contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """A stop flag set by SIGINT or SIGTERM (the service loops poll it)."""
    parent = os.getppid()

    def first(signum: int) -> None:
        # A stop that hangs is still a stop. An orphan (its `fiedler run` died: the signal is
        # PR_SET_PDEATHSIG's, and nobody escalates to SIGKILL) has ORPHAN_DEADLINE_S to zero
        # its robot and leave; anything else STOP_DEADLINE_S.
        orphan = os.getppid() != parent
        t = threading.Timer(ORPHAN_DEADLINE_S if orphan else STOP_DEADLINE_S, _hard_exit,
                            (signum,))
        t.daemon = True
        t.start()

    dump_stacks_on()  # `fiedler run` asks a child that misses its deadline where it hangs
    with signal_event((signal.SIGINT, signal.SIGTERM), on_first=first) as stop:
        yield stop


def _fast_exit(code: int) -> None:
    """Flush the logs and standard streams, then end the process at once (os._exit)."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)


def _serve(
    cfg: ExperimentConfig,
    fleet: str | None,
    listen: list[str] | None,
    connect: list[str] | None,
    zcfg: Path | None,
    body: Callable[[zenoh.Session, ExperimentConfig, wire.KeySpace, threading.Event], None],
    *,
    identity: str,
    config_path: str | Path | None = None,
    mode: str | None = None,
) -> None:
    """Open this process's session (as `identity` when security is on) and run body.

    config_path: the experiment file, where a relative `security.credentials` is resolved.
    """
    from fiedler.agent.net.security import session_security

    keys = wire.KeySpace(fleet_name(cfg, fleet))
    zc = zenoh_config(cfg.runtime, listen=listen or (), connect=connect or (), mode=mode,
                      config_file=zcfg,
                      security=session_security(cfg, config_path, identity, keys))
    with stop_on_signals() as stop, open_session(zc) as session:
        body(session, cfg, keys, stop)


# --------------------------------------------------------------------------- factories


def make_backend(
    name: str, cfg: ExperimentConfig, robot_id: int, *, port: str | None, model: str | None
) -> DriveBackend:
    """A drive backend by name: loopback (simulated Create) or create / virtual-create."""
    robot = cfg.robot(robot_id)
    if name == "loopback":
        from fiedler.bridge.loopback import LoopbackCreate

        b = cfg.bridge
        return LoopbackCreate(
            Pose2D(robot.start.x, robot.start.y, robot.start.theta),
            wheel_base=robot.wheel_base, wheel_speed_max=cfg.limits.wheel_speed_max,
            integration_hz=b.integration_hz, actuation_delay_s=b.actuation_delay_s,
            dead_zone_m_s=b.dead_zone_m_s,
        )
    if name == "create":
        from fiedler.bridge.create_backend import CreateBackend, CreateBackendError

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


def make_source(name: str, cfg: ExperimentConfig, path: Path | None, *,
                host: str | None = None, port: int | None = None) -> PoseSource | None:
    """A pose source by name; None means the simulated mocap (built by the service).

    host/port (vicon-udp): the local UDP address to bind; they override
    `mocap: {vicon_udp: {host, port}}` of the config. host (datastream): the Vicon
    DataStream server, overriding `mocap: {datastream: {hostname}}`.
    """
    if name == "sim":
        if host is not None or port is not None or path is not None:
            raise ConfigError("--host/--port/--file are for --source vicon-udp, datastream or "
                              "replay, not sim")
        return None
    from fiedler.mocap.errors import MocapError
    from fiedler.mocap.sources import open_source

    if path is not None and name != "replay":
        raise ConfigError(f"--file is for --source replay, not {name}")
    opts: dict[str, object] = {"path": str(path)} if path else {}
    extra = cfg.mocap.model_extra or {}
    if name == "replay" and path is None and "path" not in (extra.get("replay") or {}):
        raise ConfigError("--source replay needs --file FILE.csv (a Nexus or Tracker CSV "
                          "export) or mocap.replay.path in the config")
    if name == "datastream":
        if port is not None:
            raise ConfigError("--port is for --source vicon-udp; DataStream uses port 801")
        if host is not None:
            opts["hostname"] = host
        elif "hostname" not in (extra.get("datastream") or {}):
            raise ConfigError("--source datastream needs the Vicon DataStream host: --host "
                              "HOST, or mocap.datastream.hostname in the config")
    elif host is not None or port is not None:
        if name != "vicon-udp":
            raise ConfigError(f"--host/--port are for --source vicon-udp, not {name}")
        opts.update({k: v for k, v in (("host", host), ("port", port)) if v is not None})
    if name == "vicon-udp":
        udp_port = {**(extra.get("vicon_udp") or {}), **opts}.get("port", 51001)
        if isinstance(udp_port, bool) or not isinstance(udp_port, int) \
                or not 0 <= udp_port <= 65535:
            raise ConfigError(f"mocap.vicon_udp.port {udp_port!r}: must be a whole number in "
                              "0..65535 (Tracker's default is 51001)")
    try:
        return open_source(name, config=cfg, **opts)
    except OSError as err:
        if name == "vicon-udp":
            udp = {**(extra.get("vicon_udp") or {}), **opts}
            where = f"udp {udp.get('host', '0.0.0.0')}:{udp.get('port', 51001)}"
            raise ConfigError(f"--source vicon-udp: cannot receive on {where} "
                              f"({err.strerror or err}); is another mocap adapter running, "
                              "or is --host not an address of this machine?") from None
        raise ConfigError(f"--source {name}: {err.strerror or err}") from None
    except (MocapError, ValueError) as err:
        raise ConfigError(f"--source {name}: {err}") from None


class AnnouncedSource:
    """A PoseSource that says (fiedler.events) when its frames start, stop and resume."""

    def __init__(self, inner: PoseSource, what: str, silent_s: float = 1.0) -> None:
        self.inner = inner
        self.watch = SilenceWatch(what, silent_s)

    def read(self, timeout: float) -> object:
        frame = self.inner.read(timeout)
        if frame is not None:
            seen = [b.name for b in frame.bodies if b.pose is not None]  # type: ignore[attr-defined]
            self.watch.seen(f"{len(seen)} subjects: {', '.join(seen)}")
        else:
            self.watch.check()
        return frame

    def close(self) -> None:
        self.inner.close()

    def __getattr__(self, name: str) -> object:
        return getattr(self.inner, name)


class AnnouncedBackend:
    """A DriveBackend that says (fiedler.events) when the robot answers, and why not: the
    create backend's diagnosis ("no data from the robot ...") reaches the terminal once per
    cause instead of only the status record."""

    def __init__(self, inner: DriveBackend, what: str) -> None:
        self.inner = inner
        self.what = what
        self.last: tuple[bool, str] | None = None

    def poll(self) -> object:
        st = self.inner.poll()
        cause = re.sub(r"[0-9.]+ ?(s|bytes)\b", "", st.reason)  # type: ignore[attr-defined]
        if cause.startswith("waiting for the first"):
            cause = ""
        key = (bool(st.ok), cause)  # type: ignore[attr-defined]
        if key != self.last and (st.ok or cause):  # type: ignore[attr-defined]
            if st.ok:  # type: ignore[attr-defined]
                events.info("%s: robot answering (mode %s)", self.what, st.mode)  # type: ignore[attr-defined]
            else:
                events.warning("%s: %s", self.what, st.reason)  # type: ignore[attr-defined]
            self.last = key
        return st

    def drive(self, v: float, omega: float) -> None:
        self.inner.drive(v, omega)

    def stop(self) -> None:
        self.inner.stop()

    def close(self) -> None:
        self.inner.close()

    def __getattr__(self, name: str) -> object:
        return getattr(self.inner, name)


def _serve_virtual_robot(
    cfg: ExperimentConfig, robot_id: int, core: object, *, config_path: Path | None,
    link: Path | None, rate_hz: float,
    truth_hz: float | None, fleet: str | None, listen: list[str] | None,
    connect: list[str] | None, zcfg: Path | None,
) -> None:
    """`fiedler virtual-create --config --id`: the emulator as robot <id> of the loopback world.

    Publishes TruePose on sim/truth/<id> (every round(rate_hz / truth_hz) ticks), a status
    `vcreate-<id>` at runtime.status_hz, and the token alive/vcreate/<id>; closes the session
    after the emulator has stopped and read the host's last bytes.
    """
    import dataclasses

    from fiedler.bridge.pty_server import describe_final, mode_name, serve_virtual_create
    from fiedler.bridge.virtual_create import TruePosePublisher, VirtualCreate, VirtualCreateShell

    assert isinstance(core, VirtualCreate)
    hz = truth_hz or cfg.bridge.truth_hz
    if not (hz > 0 and hz <= rate_hz):
        raise ConfigError(f"--truth-hz must be in (0, --rate-hz = {rate_hz}], got {hz}")
    every = max(1, round(rate_hz / hz))
    from fiedler.agent.net.security import session_security

    keys = wire.KeySpace(fleet_name(cfg, fleet))
    name = f"vcreate-{robot_id}"
    zc = zenoh_config(cfg.runtime, listen=listen or (), connect=connect or (), config_file=zcfg,
                      security=session_security(cfg, config_path, name, keys))

    def body(c: VirtualCreate, state: str) -> dict[str, object]:
        p = c.pose
        return {"role": "vcreate", "robot_id": robot_id, "state": state, "model": c.model,
                "mode": mode_name(c), "wheels_mm_s": [c.right_mm_s, c.left_mm_s],
                "pose": [p.x, p.y, p.theta], "final": describe_final(c) if state == "stopped"
                else None, "counters": {f.name: getattr(c.counters, f.name)
                                        for f in dataclasses.fields(c.counters)
                                        if f.name != "opcodes"}}

    with stop_on_signals() as stop, open_session(zc) as session:
        from fiedler.agent.net.streams import declare_logged_publisher

        pub = declare_logged_publisher(session, keys.truth(robot_id), express=True,
                                       rate_hz=rate_hz / max(every, 1))
        pub_status = declare_logged_publisher(session, keys.status(name), rate_hz=4.0)
        # the "vcreate" role is outside wire.ROLES (agents, bridges and mocap never wait for
        # it); the recorder logs its join/leave events and the orchestrator sees it go.
        token = session.liveliness().declare_token(keys.alive("vcreate", robot_id))
        publisher = TruePosePublisher(pub.put, robot_id, core, 1.0 / rate_hz, every=every)

        def put_status(shell: VirtualCreateShell) -> None:
            rec = wire.Status(name, shell.with_core(lambda c: body(c, "running")))
            try:
                pub_status.put(wire.encode(rec))
            except (ValueError, zenoh.ZError) as err:
                log.warning("%s: status not published: %s", name, err)

        try:
            serve_virtual_create(core, link=link, rate_hz=rate_hz, stop=stop, on_pose=publisher,
                                 every_s=1.0 / cfg.runtime.status_hz, on_period=put_status)
        finally:
            try:
                pub_status.put(wire.encode(wire.Status(name, body(core, "stopped"))))
            except (ValueError, zenoh.ZError) as err:
                log.warning("%s: final status not published: %s", name, err)
            for ent in (token, pub_status, pub):
                try:
                    ent.undeclare()
                except zenoh.ZError as err:  # pragma: no cover
                    log.debug("undeclare failed: %s", err)


# --------------------------------------------------------------------------- commands


def _robot_peers(cfg: ExperimentConfig, rid: int) -> list[str]:
    return [f"agent {i}" for i in cfg.robot_ids if i != rid]


def register(app: typer.Typer) -> None:
    """Add the runtime commands to the `fiedler` app."""

    @app.command("agent")
    def agent_cmd(
        config: ConfigArg,
        robot_id: Annotated[int, typer.Option("--id", help="Robot id (as in the config).")],
        wait_recorder: Annotated[bool, typer.Option(
            "--wait-recorder", help="Publish nothing before a recorder is seen, so the log "
            "misses no frame (fiedler run).")] = False,
        fleet: FleetOpt = None,
        listen: ListenOpt = None,
        connect: ConnectOpt = None,
        zenoh_cfg: ZenohCfgOpt = None,
        clock: ClockOpt = None,
        log_level: LogLevelOpt = None,
        verbose: VerboseOpt = 0,
        quiet: QuietOpt = False,
    ) -> None:
        """Run one robot's agent: mocap pose + neighbours' states in, (v, ω) out, on Zenoh.

        Ticks on every own mocap frame; warms up until the release test passes; Ctrl-C or
        SIGTERM publishes a zero command, closes the session and exits 0. Says what it waits
        for, and when a peer, the mocap or its own pose appears or goes silent.
        """
        from fiedler.agent.runtime.agent_loop import AgentLoop

        _setup_logging(log_level, verbose, quiet)
        path, cfg = load_experiment(config)
        robot_of(cfg, robot_id, path)
        preflight(cfg, path)
        me = f"agent {robot_id}"

        def body(s: zenoh.Session, cfg: ExperimentConfig, k: wire.KeySpace,
                 stop: threading.Event) -> None:
            watch = PresenceWatch(s, k, me, [*_robot_peers(cfg, robot_id), "mocap",
                                             f"bridge {robot_id}"])
            pose = SilenceWatch(f"{me}: mocap pose of {cfg.robot(robot_id).subject}")
            # direct (indirect=False): a time stamp per frame on Zenoh's receive thread, no
            # hand-over to a helper thread (as the agent loop's own subscribers)
            sub = s.declare_subscriber(k.mocap(robot_id), zenoh.handlers.Callback(
                lambda _s: pose.seen(), indirect=False))
            ticker = threading.Thread(target=_tick_watch, args=(pose, stop), daemon=True)
            ticker.start()
            try:
                AgentLoop(s, cfg, robot_id, k, clock=_clock(cfg, clock), stop=stop,
                          wait_recorder=wait_recorder).run()
            finally:
                sub.undeclare()
                watch.close()

        _serve(cfg, fleet, listen, connect, zenoh_cfg, body, identity=f"agent-{robot_id}",
               config_path=path)
        # Stopped cleanly (zero command sent, session closed): leave without the interpreter's
        # teardown, which with the compiled tick loaded (numba/LLVM) took 0.1–0.2 s per agent,
        # too long when 20 agents stop at once within `fiedler run`'s Ctrl-C deadline.
        _fast_exit(0)

    @app.command("bridge")
    def bridge_cmd(
        config: ConfigArg,
        robot_id: Annotated[int, typer.Option("--id", help="Robot id (as in the config).")],
        backend: Annotated[BridgeBackend | None, typer.Option(
            help="loopback (simulated Create, publishes its true pose) or create (an iRobot "
            "Create on --port: a real serial device, or the pty of `fiedler virtual-create`) "
            "[default: bridge.backend].")] = None,
        port: Annotated[str | None, typer.Option(
            help="Serial device for --backend create, e.g. /dev/ttyUSB0 or a stable "
            "/dev/serial/by-id/... path.")] = None,
        model: Annotated[Model | None, typer.Option(
            help="--backend create: the robot's model [default: robots[].model in the "
            "config].")] = None,
        deadman: Annotated[float | None, typer.Option(
            "--deadman", help="Seconds in (0, 1] without a command after which the wheels "
            "are zeroed [default: bridge.deadman_s, 0.2].")] = None,
        wait_recorder: Annotated[bool, typer.Option(
            "--wait-recorder", help="Lockstep: take no step before a recorder is seen, so "
            "the log has every step (fiedler run).")] = False,
        fleet: FleetOpt = None,
        listen: ListenOpt = None,
        connect: ConnectOpt = None,
        zenoh_cfg: ZenohCfgOpt = None,
        clock: ClockOpt = None,
        log_level: LogLevelOpt = None,
        verbose: VerboseOpt = 0,
        quiet: QuietOpt = False,
    ) -> None:
        """Run one robot's bridge: commands from Zenoh to the wheels, with a deadman and estop.

        Says what it waits for (its agent, the robot's sensor stream) and, on the terminal,
        why the robot does not answer ("no data from the robot ...").
        """
        from fiedler.bridge.service import BridgeService

        _setup_logging(log_level, verbose, quiet)
        path, cfg = load_experiment(config)
        robot_of(cfg, robot_id, path)
        if deadman is not None:
            cfg = overrides(cfg, path, {"--deadman": deadman}, bridge={"deadman_s": deadman})
        name = str(backend or cfg.bridge.backend)
        if name not in list(BridgeBackend):
            raise ConfigError(f"{path}: bridge.backend {name!r}: choose loopback or create (a "
                              "virtual Create is --backend create on the pty of `fiedler "
                              "virtual-create`)")
        if name == "loopback" and (model is not None or port is not None):
            raise ConfigError("--model/--port are for --backend create; the loopback Create's "
                              "model is robots[].model in the config")
        lockstep = _clock(cfg, clock) == "lockstep"
        if lockstep and name != "loopback":
            raise ConfigError("--clock lockstep needs --backend loopback")
        me = f"bridge {robot_id}"

        def body(s: zenoh.Session, cfg: ExperimentConfig, k: wire.KeySpace,
                 stop: threading.Event) -> None:
            be = make_backend(name, cfg, robot_id, port=port,
                              model=None if model is None else str(model))
            if name == "create":
                events.info("%s: waiting for the robot's sensor stream on %s", me, port)
                be = AnnouncedBackend(be, me)  # type: ignore[assignment]
            watch = PresenceWatch(s, k, me, [f"agent {robot_id}"])
            try:
                BridgeService(
                    s, k, robot_id, be, known_ids=frozenset(cfg.robot_ids),
                    deadman_s=cfg.bridge.deadman_s, rate_hz=cfg.rate_hz,
                    poll_hz=cfg.bridge.integration_hz, truth_hz=cfg.bridge.truth_hz,
                    lockstep=lockstep, lockstep_timeout_s=cfg.runtime.lockstep_timeout_s,
                    status_hz=cfg.runtime.status_hz, stop=stop, wait_recorder=wait_recorder,
                ).run()
            finally:
                watch.close()

        _serve(cfg, fleet, listen, connect, zenoh_cfg, body, identity=f"bridge-{robot_id}",
               config_path=path)

    @app.command("mocap")
    def mocap_cmd(
        config: ConfigArg,
        source: Annotated[MocapSource | None, typer.Option(
            help="sim (from the loopback true poses), vicon-udp (Tracker's UDP stream), "
            "replay (--file CSV) or datastream (--host of the Vicon DataStream server) "
            "[default: mocap.source].")] = None,
        replay_file: Annotated[Path | None, typer.Option(
            "--file", help="CSV export for --source replay.")] = None,
        host: Annotated[str | None, typer.Option(
            help="vicon-udp: local address to receive Tracker's UDP stream on (default "
            "mocap.vicon_udp.host, else 0.0.0.0: every interface); datastream: the Vicon "
            "host (default mocap.datastream.hostname).")] = None,
        port: Annotated[int | None, typer.Option(
            min=1, max=65535, help="vicon-udp: UDP port Tracker sends to (default "
            "mocap.vicon_udp.port, else 51001).")] = None,
        duration: Annotated[float | None, typer.Option(
            help="Seconds to publish, in (0, 86400], then report done (default: duration_s "
            "for sim, forever otherwise).")] = None,
        wait_recorder: Annotated[bool, typer.Option(
            "--wait-recorder", help="Do not start before a recorder is up (fiedler run).")]
        = False,
        fleet: FleetOpt = None,
        listen: ListenOpt = None,
        connect: ConnectOpt = None,
        zenoh_cfg: ZenohCfgOpt = None,
        clock: ClockOpt = None,
        log_level: LogLevelOpt = None,
        verbose: VerboseOpt = 0,
        quiet: QuietOpt = False,
    ) -> None:
        """Run the mocap adapter: a pose source through the sanity gate onto the fleet keys.

        Says what it waits for (agents, bridges, the pose source) and when the source's frames
        start, stop and resume.
        """
        from fiedler.mocap.service import MocapService

        _setup_logging(log_level, verbose, quiet)
        path, cfg = load_experiment(config)
        check_duration(duration)
        name = str(source or cfg.mocap.source)
        if name not in list(MocapSource):
            raise ConfigError(f"{path}: mocap.source {name!r}: choose one of "
                              f"{', '.join(MocapSource)}")
        wants = ("agent", "bridge", *(("recorder",) if wait_recorder else ()))

        def body(s: zenoh.Session, cfg: ExperimentConfig, k: wire.KeySpace,
                 stop: threading.Event) -> None:
            src = make_source(name, cfg, replay_file, host=host, port=port)
            if src is not None:
                where = ""
                addr = getattr(src, "address", None)
                if addr is not None:
                    where = " on udp {}:{}".format(*addr)
                events.info("mocap: waiting for %s frames%s", name, where)
                src = AnnouncedSource(src, f"mocap: {name}")  # type: ignore[assignment]
            rate = cfg.mocap.rate_hz or cfg.rate_hz
            if duration is not None:
                frames: int | None = round(duration * rate)
            else:
                frames = round(cfg.duration_s * rate) if name == "sim" else None
            peers = [f"{role} {i}" for role in ("agent", "bridge") for i in cfg.robot_ids]
            watch = PresenceWatch(s, k, "mocap", peers + (["recorder"] if wait_recorder else []))
            try:
                MocapService(s, k, cfg, source=src, lockstep=_clock(cfg, clock) == "lockstep",
                             max_frames=frames, stop=stop, wait_for=wants).run()
            finally:
                watch.close()

        _serve(cfg, fleet, listen, connect, zenoh_cfg, body, identity="mocap",
               config_path=path)

    @app.command("record")
    def record_cmd(
        config: ConfigArg,
        out: Annotated[Path, typer.Option(
            help="MCAP file to write (its folder is created).", dir_okay=False)],
        fleet: FleetOpt = None,
        listen: ListenOpt = None,
        connect: ConnectOpt = None,
        zenoh_cfg: ZenohCfgOpt = None,
        clock: ClockOpt = None,
        duration: Annotated[float | None, typer.Option(
            help="Experiment time [s] of this run (default duration_s): written "
            "into the log's config, so the report knows how long the log should be.")] = None,
        live: LiveOpt = None,
        log_level: LogLevelOpt = None,
        verbose: VerboseOpt = 0,
        quiet: QuietOpt = False,
    ) -> None:
        """Record the whole fleet namespace into MCAP (the `fiedler simulate` layout + true λ2).

        Finalized on SIGINT/SIGTERM; a killed recorder leaves a file readable to its last chunk.
        Every published stream is numbered (zenoh-ext); the log's `completeness` record says
        per stream how many records were expected, recorded, recovered and missing.
        """
        from fiedler.agent.log.live import LiveView, parse_address
        from fiedler.agent.runtime.recorder import Recorder

        _setup_logging(log_level, verbose, quiet)
        _path, cfg = load_experiment(config)
        out_file(out)
        check_duration(duration)
        address = parse_address(live) if live is not None else None

        def body(s: zenoh.Session, cfg: ExperimentConfig, k: wire.KeySpace,
                 stop: threading.Event) -> None:
            if duration is not None:
                cfg = cfg.with_overrides(duration_s=duration)
            peers = [f"{role} {i}" for role in ("agent", "bridge") for i in cfg.robot_ids]
            watch = PresenceWatch(s, k, "recorder", [*peers, "mocap"])
            view = LiveView(*address) if address is not None else None
            if view is not None:
                typer.echo(f"live view: ws://{view.host}:{view.port} (Foxglove WebSocket)")
            try:
                Recorder(s, k, cfg, out, stop=stop, live=view,
                         lockstep=_clock(cfg, clock) == "lockstep").run()
            finally:
                watch.close()
                if view is not None:
                    view.close()

        _serve(cfg, fleet, listen, connect, zenoh_cfg, body, identity="recorder",
               config_path=_path)

    @app.command("estop")
    def estop_cmd(
        config: ConfigArg,
        clear: Annotated[bool, typer.Option(
            "--clear", help="Release a latched estop (the bridges drive again on fresh "
            "commands).")] = False,
        timeout: Annotated[float, typer.Option(
            min=0.05, help="Seconds to keep repeating before naming the bridges that did not "
            "acknowledge.")] = 2.0,
        fleet: FleetOpt = None,
        listen: ListenOpt = None,
        connect: ConnectOpt = None,
        zenoh_cfg: ZenohCfgOpt = None,
        log_level: LogLevelOpt = None,
        verbose: VerboseOpt = 0,
        quiet: QuietOpt = False,
    ) -> None:
        """Emergency stop of the whole fleet, repeated until every bridge acknowledges.

        Every bridge latches the estop (wheels stopped, commands ignored) until `fiedler estop
        --clear`. Exit code 0 when every bridge of the config acknowledged, 1 otherwise (the
        line names the bridges that did not). With security on it needs the operator
        certificate.
        """
        from fiedler.agent.net.estop import EstopSender

        _setup_logging(log_level, verbose, quiet)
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

        _serve(cfg, fleet, listen, connect, zenoh_cfg, body, identity="operator",
               config_path=path)

    @app.command("router")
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
        log_level: LogLevelOpt = None,
        verbose: VerboseOpt = 0,
        quiet: QuietOpt = False,
    ) -> None:
        """Run a Zenoh router (for larger fleets or across subnets) until Ctrl-C.

        Point every process at it with --connect tcp/<router-host>:7447 (tls/… with security).
        """
        from fiedler.agent.config import RuntimeConfig
        from fiedler.agent.net.security import session_security

        _setup_logging(log_level, verbose, quiet, default="info")
        sec = None
        if config is not None:
            cfg_path, cfg = load_experiment(config)
            sec = session_security(cfg, cfg_path, "router", wire.KeySpace(fleet_name(cfg, fleet)))
        eps = listen or [f"{'tls' if sec else 'tcp'}/0.0.0.0:7447"]
        zc = zenoh_config(RuntimeConfig(), listen=eps, connect=connect or (), mode="router",
                          config_file=zenoh_cfg, security=sec)
        with stop_on_signals() as stop, open_session(zc) as session:
            log.info("router %s listening on %s", session.info.zid(), eps)
            if not quiet:
                typer.echo(f"fiedler router listening on {', '.join(eps)} (Ctrl-C to stop)")
            while not stop.wait(0.2):
                pass

    @app.command("virtual-create")
    def virtual_create_cmd(
        config: Annotated[str | None, typer.Argument(
            help="Experiment YAML (or a shipped config's name). With --id the robot's model "
            "and start pose come from it and the emulated true pose is published on "
            "<ns>/sim/truth/<id> over Zenoh (what `fiedler run --backend virtual-create` "
            "starts). Without: a bare pty emulator, no network.", show_default=False,
            metavar="CONFIG")] = None,
        config_opt: Annotated[str | None, typer.Option(
            "--config", hidden=True, help="Old spelling of the CONFIG argument.")] = None,
        robot_id: Annotated[int | None, typer.Option(
            "--id", help="Robot id in CONFIG (required with CONFIG).")] = None,
        model: Annotated[Model | None, typer.Option(
            help="create1 (57600 baud) or create2 (115200) [default: the robot's model in "
            "CONFIG, else create1].")] = None,
        link: Annotated[Path | None, typer.Option(
            help="Also make this path a symlink to the pty slave (removed on exit); its "
            "folder must exist.")] = None,
        start_x: Annotated[float | None, typer.Option(
            help="Start x in m; default: the robot's start in CONFIG, else 0.")] = None,
        start_y: Annotated[float | None, typer.Option(
            help="Start y in m; default: the robot's start in CONFIG, else 0.")] = None,
        start_theta_deg: Annotated[float | None, typer.Option(
            help="Start heading in deg, CCW; default: the robot's start in CONFIG, else 0.")]
        = None,
        rate_hz: Annotated[float, typer.Option(
            help="Physics and output loop rate in Hz (>= 100; the OI streams every 15 ms).")]
        = 200.0,
        truth_hz: Annotated[float | None, typer.Option(
            help="True-pose publication rate in Hz with CONFIG (rounded to a divisor of "
            "--rate-hz); default bridge.truth_hz (100).")] = None,
        inject_corrupt_every: Annotated[int, typer.Option(
            min=0, help="Corrupt the checksum of every N-th stream frame (0: never).")] = 0,
        inject_garbage_every: Annotated[int, typer.Option(
            min=0, help="Send 7 noise bytes before every N-th stream frame (0: never).")] = 0,
        wrong_baud: Annotated[bool, typer.Option(
            help="Send only noise, as a host at the wrong baud would see.")] = False,
        fleet: FleetOpt = None,
        listen: ListenOpt = None,
        connect: ConnectOpt = None,
        zenoh_cfg: ZenohCfgOpt = None,
        log_level: LogLevelOpt = None,
        verbose: VerboseOpt = 0,
        quiet: QuietOpt = False,
    ) -> None:
        """Run a byte-exact iRobot Create OI emulator on a pseudo-terminal until SIGINT/SIGTERM.

        Prints `virtual <model> on /dev/pts/N` when the pty is ready; point `fiedler bridge
        --backend create --port <pty or --link>` at it. With CONFIG --id K it is robot K of
        the loopback world: it publishes its true pose (sim/truth), a status record
        (vcreate-<id>) and a liveliness token (alive/vcreate/<id>). On exit it prints the OI
        mode and the last commands it received (a bridge stopped before it leaves Passive/Off).
        """
        from fiedler.bridge.pty_server import (
            VirtualCreateArgError,
            build_virtual_create,
            serve_virtual_create,
        )

        _setup_logging(log_level, verbose, quiet)
        if config is not None and config_opt is not None:
            raise ConfigError("give the config once: CONFIG or --config, not both")
        config = config or config_opt
        if (config is None) != (robot_id is None):
            raise ConfigError("CONFIG and --id go together: `fiedler virtual-create CONFIG --id "
                              "K` runs robot K of the experiment; neither runs a bare emulator")
        if link is not None:
            link_path(link)
        robot = None
        cfg = None
        if config is not None and robot_id is not None:
            path, cfg = load_experiment(config)
            robot_of(cfg, robot_id, path)
            robot = cfg.robot(robot_id)

        def pick(given: float | None, from_cfg: float | None) -> float:
            return given if given is not None else (from_cfg if from_cfg is not None else 0.0)

        start = Pose2D(
            pick(start_x, robot.start.x if robot else None),
            pick(start_y, robot.start.y if robot else None),
            math.radians(pick(start_theta_deg, robot.start.theta_deg if robot else None)),
        )
        try:
            core = build_virtual_create(
                str(model) if model else (robot.model if robot else "create1"), start,
                rate_hz=rate_hz, corrupt_every=inject_corrupt_every,
                garbage_every=inject_garbage_every, wrong_baud=wrong_baud)
        except VirtualCreateArgError as err:
            raise ConfigError(str(err)) from None
        if cfg is None or robot is None:
            with stop_on_signals() as stop:
                serve_virtual_create(core, link=link, rate_hz=rate_hz, stop=stop)
            return
        _serve_virtual_robot(cfg, robot.id, core, config_path=config, link=link, rate_hz=rate_hz,
                             truth_hz=truth_hz, fleet=fleet, listen=listen, connect=connect,
                             zcfg=zenoh_cfg)

    @app.command("vicon-emulator")
    def vicon_emulator_cmd(
        config: ConfigArg,
        host: Annotated[str, typer.Option(
            help="Where to send the datagrams: the host running `fiedler mocap --source "
            "vicon-udp`.")] = "127.0.0.1",
        port: Annotated[int, typer.Option(
            min=1, max=65535, help="UDP port to send to (Tracker's default is 51001).")] = 51001,
        noise_m: Annotated[float | None, typer.Option(
            "--noise-m", help="Std of position noise in m [default: mocap.noise_m].")] = None,
        noise_rad: Annotated[float | None, typer.Option(
            "--noise-rad", help="Std of yaw (and roll/pitch) noise in rad [default: "
            "mocap.noise_rad].")] = None,
        latency_s: Annotated[float | None, typer.Option(
            "--latency-s", min=0.0, max=1.0,
            help="Capture-to-send latency in s, in [0, 1] [default: mocap.latency_s].")]
        = None,
        dropout: Annotated[float | None, typer.Option(
            "--dropout", help="Probability in [0, 1) that a whole frame is not sent (a frame "
            "gap) [default: mocap.dropout_probability].")] = None,
        occlude: Annotated[list[str] | None, typer.Option(
            "--occlude", help="SUBJECT:T0:T1: leave the subject out of frames captured from "
            "T0 to T1 s (repeatable; adds to mocap.vicon_emulator.occlusions).")] = None,
        swap: Annotated[list[str] | None, typer.Option(
            "--swap", help="SUBJECT_A:SUBJECT_B:T0:T1: exchange the two names from T0 to T1 s "
            "(repeatable; adds to mocap.vicon_emulator.swaps).")] = None,
        occlusion_style: Annotated[OcclusionStyle | None, typer.Option(
            help="How an occluded subject is sent: omit (left out) or zeros (all six values "
            "0.0) [default: omit].")] = None,
        seed: Annotated[int | None, typer.Option(
            min=0, help="Noise seed (default: the config's).")] = None,
        duration: Annotated[float | None, typer.Option(
            help="Stop after this many seconds, in (0, 86400] (default: until "
            "SIGINT/SIGTERM).")] = None,
        truth_max_age_s: Annotated[float, typer.Option(
            "--truth-max-age-s", min=0.0, max=10.0, help="Leave a subject out of the frame "
            "(occluded) when its latest true pose is older than this many s (a stalled world "
            "process would otherwise look like a jump to the gate); 0: never.")] = 0.1,
        wait_mocap: Annotated[bool, typer.Option(
            "--wait-mocap", help="Send nothing until the fleet's mocap adapter runs, so "
            "that T0/T1 are experiment time (fiedler run).")] = False,
        fleet: FleetOpt = None,
        listen: ListenOpt = None,
        connect: ConnectOpt = None,
        zenoh_cfg: ZenohCfgOpt = None,
        log_level: LogLevelOpt = None,
        verbose: VerboseOpt = 0,
        quiet: QuietOpt = False,
    ) -> None:
        """Emulate a Vicon Tracker: the loopback world's true poses (sim/truth) in, real Tracker
        UDP Object Stream datagrams out at the mocap rate (100 Hz), with noise, latency,
        dropouts, occlusions and identity swaps. Feed it to `fiedler mocap --source vicon-udp`.
        """
        _setup_logging(log_level, verbose, quiet)
        _path, cfg = load_experiment(config)
        check_duration(duration)
        opts = vicon_emulator_options(
            cfg, occlude=occlude or (), swap=swap or (), noise_m=noise_m, noise_rad=noise_rad,
            latency_s=latency_s, dropout_p=dropout,
            occlusion_style=None if occlusion_style is None else str(occlusion_style),
            seed=seed)
        check_udp_target(host, port)
        from fiedler.mocap.vicon_emulator import run_emulator

        def body(s: zenoh.Session, c: ExperimentConfig, k: wire.KeySpace,
                 stop: threading.Event) -> None:
            watch = PresenceWatch(s, k, "vicon-emulator", ["mocap"] if wait_mocap else [])
            try:
                run_emulator(c, host, port, session=s, stop=stop, duration_s=duration, keys=k,
                             wait_for_mocap=wait_mocap,
                             truth_max_age_s=truth_max_age_s or None, **opts)
            except ValueError as err:  # ViconEmulator's parameter checks
                raise ConfigError(f"vicon-emulator: {err}") from None
            except OSError as err:
                raise ConfigError(f"vicon-emulator: cannot send to {host}:{port}: "
                                  f"{err.strerror or err}") from None
            finally:
                watch.close()

        if not quiet:
            typer.echo(f"vicon emulator -> udp {host}:{port}", color=False)
        _serve(cfg, fleet, listen, connect, zenoh_cfg, body, identity="emulator",
               config_path=_path)

    @app.command("run")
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
        log_level: LogLevelOpt = None,
        verbose: VerboseOpt = 0,
        quiet: QuietOpt = False,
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

        level = _setup_logging(log_level, verbose, quiet)
        path, cfg = load_experiment(config)
        flags: dict[str, object] = {"--duration": duration, "--net-delay": net_delay,
                                    "--net-jitter": net_jitter, "--net-loss": net_loss}
        faults = {k: v for k, v in (("delay_s", net_delay), ("jitter_s", net_jitter),
                                    ("loss", net_loss)) if v is not None}
        sections: dict[str, object] = {}
        if duration is not None:
            sections["duration_s"] = duration
        if faults:
            sections["runtime"] = {"faults": {**cfg.runtime.faults.model_dump(), **faults}}
        cfg_run = overrides(cfg, path, flags, **sections)
        if duration is not None:
            duration = cfg_run.duration_s
        if live is not None:
            parse_address(live)  # refuse a bad address before starting anything
        preflight(cfg_run, path)
        zenoh_config(cfg.runtime, connect=connect or ())  # endpoints, runtime.zenoh_config
        opts = RunOptions(
            faults=faults or None,
            config_path=path, duration_s=duration, out=out or default_out(cfg),
            clock=_clock(cfg, clock), backend=str(backend), mocap=str(mocap),
            fleet=fleet_name(cfg, fleet), report_dir=report_dir, report=report,
            status=status and not quiet, log_level=level, connect=tuple(connect or ()),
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


def _tick_watch(watch: SilenceWatch, stop: threading.Event) -> None:
    while not stop.wait(0.25):
        watch.check()


def vicon_emulator_options(cfg: ExperimentConfig, **kw: object) -> dict[str, object]:
    """emulator_options + ViconEmulator's own checks, as one ConfigError line."""
    from fiedler.mocap.vicon_emulator import ViconEmulator, emulator_options

    try:
        opts = emulator_options(cfg, **kw)  # type: ignore[arg-type]
        ViconEmulator([r.subject for r in cfg.robots], **opts)  # type: ignore[arg-type]
    except ValueError as err:
        raise ConfigError(f"vicon-emulator: {err}") from None
    return opts


def check_udp_target(host: str, port: int) -> None:
    """--host must resolve to an IPv4 address (else every frame would fail to send)."""
    import socket

    try:
        socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as err:
        why = err.strerror if isinstance(err, socket.gaierror) else str(err)
        raise ConfigError(f"--host {host}: cannot resolve it ({why}); give the IP address "
                          "or host name of the machine running `fiedler mocap --source "
                          "vicon-udp`") from None
