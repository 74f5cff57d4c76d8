"""`fiedler agent | bridge | mocap | record`: the processes `fiedler run` spawns, one command each.

Each checks its flags against the config, before any session opens, and calls its process in
agent/runtime/processes.py; what a process does is there, not here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from fiedler.agent.cli.common import (
    check_duration,
    clock_of,
    load_experiment,
    out_file,
    overrides,
    preflight,
    robot_of,
)
from fiedler.agent.cli.options import (
    BridgeBackend,
    ClockOpt,
    ConfigArg,
    LiveOpt,
    Logs,
    MocapSource,
    Model,
    Net,
    RobotIdOpt,
    grouped,
)
from fiedler.agent.config import ConfigError


@grouped
def agent_cmd(
    config: ConfigArg,
    robot_id: RobotIdOpt,
    wait_recorder: Annotated[bool, typer.Option(
        "--wait-recorder", help="Publish nothing before a recorder is seen, so the log "
        "misses no frame (fiedler run).")] = False,
    *,
    net: Net,
    clock: ClockOpt = None,
    logs: Logs,
) -> None:
    """Run one robot's agent: mocap pose + neighbours' states in, (v, ω) out, on Zenoh.

    Ticks on every own mocap frame; warms up until the release test passes; Ctrl-C or
    SIGTERM publishes a zero command, closes the session and exits 0. Says what it waits
    for, and when a peer, the mocap or its own pose appears or goes silent.
    """
    from fiedler.agent.runtime.process_shell import fast_exit
    from fiedler.agent.runtime.processes import run_agent

    logs.start()
    path, cfg = load_experiment(config)
    robot_of(cfg, robot_id, path)
    preflight(cfg, path)
    run_agent(cfg, robot_id, net.endpoints(), clock=clock_of(cfg, clock),
              wait_recorder=wait_recorder, config_path=path)
    # Stopped cleanly (zero command sent, session closed): leave without the interpreter's
    # teardown, which with the compiled tick loaded (numba/LLVM) took 0.1–0.2 s per agent,
    # too long when 20 agents stop at once within `fiedler run`'s Ctrl-C deadline.
    fast_exit(0)


@grouped
def bridge_cmd(
    config: ConfigArg,
    robot_id: RobotIdOpt,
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
    *,
    net: Net,
    clock: ClockOpt = None,
    logs: Logs,
) -> None:
    """Run one robot's bridge: commands from Zenoh to the wheels, with a deadman and estop.

    Says what it waits for (its agent, the robot's sensor stream) and, on the terminal,
    why the robot does not answer ("no data from the robot ...").
    """
    from fiedler.agent.runtime.processes import run_bridge

    logs.start()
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
    lockstep = clock_of(cfg, clock) == "lockstep"
    if lockstep and name != "loopback":
        raise ConfigError("--clock lockstep needs --backend loopback")
    run_bridge(cfg, robot_id, net.endpoints(), backend=name, port=port,
               model=None if model is None else str(model), lockstep=lockstep,
               wait_recorder=wait_recorder, config_path=path)


@grouped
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
    *,
    net: Net,
    clock: ClockOpt = None,
    logs: Logs,
) -> None:
    """Run the mocap adapter: a pose source through the sanity gate onto the fleet keys.

    Says what it waits for (agents, bridges, the pose source) and when the source's frames
    start, stop and resume.
    """
    from fiedler.agent.runtime.processes import run_mocap

    logs.start()
    path, cfg = load_experiment(config)
    check_duration(duration)
    name = str(source or cfg.mocap.source)
    if name not in list(MocapSource):
        raise ConfigError(f"{path}: mocap.source {name!r}: choose one of "
                          f"{', '.join(MocapSource)}")
    run_mocap(cfg, net.endpoints(), source=name, replay_file=replay_file, host=host,
              port=port, duration=duration, lockstep=clock_of(cfg, clock) == "lockstep",
              wait_recorder=wait_recorder, config_path=path)


@grouped
def record_cmd(
    config: ConfigArg,
    out: Annotated[Path, typer.Option(
        help="MCAP file to write (its folder is created).", dir_okay=False)],
    *,
    net: Net,
    clock: ClockOpt = None,
    duration: Annotated[float | None, typer.Option(
        help="Experiment time [s] of this run (default duration_s): written "
        "into the log's config, so the report knows how long the log should be.")] = None,
    live: LiveOpt = None,
    logs: Logs,
) -> None:
    """Record the whole fleet namespace into MCAP (the `fiedler simulate` layout + true λ2).

    Finalized on SIGINT/SIGTERM; a killed recorder leaves a file readable to its last chunk.
    Every published stream is numbered (zenoh-ext); the log's `completeness` record says
    per stream how many records were expected, recorded, recovered and missing.
    """
    from fiedler.agent.log.live import parse_address
    from fiedler.agent.runtime.processes import run_recorder

    logs.start()
    path, cfg = load_experiment(config)
    out_file(out)
    check_duration(duration)
    address = parse_address(live) if live is not None else None
    run_recorder(cfg, net.endpoints(), out, duration=duration, live=address,
                 lockstep=clock_of(cfg, clock) == "lockstep", config_path=path)
