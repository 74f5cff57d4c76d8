"""`fiedler virtual-create | vicon-emulator`: the hardware the loopback world can stand in for,
an iRobot Create on a pty and a Vicon Tracker on UDP (agent/runtime/emulators.py).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer
from fiedler.agent.cli.common import check_duration, link_path, load_experiment, robot_of
from fiedler.agent.cli.options import ConfigArg, Logs, Model, Net, OcclusionStyle, grouped
from fiedler.agent.config import ConfigError, ExperimentConfig, RobotConfig
from fiedler.agent.core.state import Pose2D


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


def _one_config(config: str | None, config_opt: str | None, robot_id: int | None) -> str | None:
    """CONFIG (or its old spelling --config), given once and with --id, or neither."""
    if config is not None and config_opt is not None:
        raise ConfigError("give the config once: CONFIG or --config, not both")
    config = config or config_opt
    if (config is None) != (robot_id is None):
        raise ConfigError("CONFIG and --id go together: `fiedler virtual-create CONFIG --id "
                          "K` runs robot K of the experiment; neither runs a bare emulator")
    return config


def _start(robot: RobotConfig | None, x: float | None, y: float | None,
           theta_deg: float | None) -> Pose2D:
    """The emulator's start pose: each flag, else the robot's start in CONFIG, else 0."""
    s = robot.start if robot else None

    def pick(given: float | None, from_cfg: float | None) -> float:
        return given if given is not None else (from_cfg if from_cfg is not None else 0.0)

    return Pose2D(pick(x, s.x if s else None), pick(y, s.y if s else None),
                  math.radians(pick(theta_deg, s.theta_deg if s else None)))


@grouped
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
    *,
    net: Net,
    logs: Logs,
) -> None:
    """Run a byte-exact iRobot Create OI emulator on a pseudo-terminal until SIGINT/SIGTERM.

    Prints `virtual <model> on /dev/pts/N` when the pty is ready; point `fiedler bridge
    --backend create --port <pty or --link>` at it. With CONFIG --id K it is robot K of
    the loopback world: it publishes its true pose (sim/truth), a status record
    (vcreate-<id>) and a liveliness token (alive/vcreate/<id>). On exit it prints the OI
    mode and the last commands it received (a bridge stopped before it leaves Passive/Off).
    """
    from fiedler.agent.runtime.emulators import serve_virtual_robot
    from fiedler.agent.runtime.process_shell import stop_on_signals
    from fiedler.bridge.pty_server import (
        VirtualCreateArgError,
        build_virtual_create,
        serve_virtual_create,
    )

    logs.start()
    config = _one_config(config, config_opt, robot_id)
    if link is not None:
        link_path(link)
    robot = cfg = None
    if config is not None and robot_id is not None:
        path, cfg = load_experiment(config)
        robot_of(cfg, robot_id, path)
        robot = cfg.robot(robot_id)
    try:
        core = build_virtual_create(
            str(model) if model else (robot.model if robot else "create1"),
            _start(robot, start_x, start_y, start_theta_deg), rate_hz=rate_hz,
            corrupt_every=inject_corrupt_every, garbage_every=inject_garbage_every,
            wrong_baud=wrong_baud)
    except VirtualCreateArgError as err:
        raise ConfigError(str(err)) from None
    if cfg is None or robot is None:
        with stop_on_signals() as stop:
            serve_virtual_create(core, link=link, rate_hz=rate_hz, stop=stop)
        return
    hz = truth_hz or cfg.bridge.truth_hz
    if not (hz > 0 and hz <= rate_hz):
        raise ConfigError(f"--truth-hz must be in (0, --rate-hz = {rate_hz}], got {hz}")
    # config_path: the argument as given (a relative security.credentials is taken from it)
    serve_virtual_robot(cfg, robot.id, core, net.endpoints(), config_path=Path(config),
                        link=link, rate_hz=rate_hz, truth_hz=hz)


@grouped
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
    *,
    net: Net,
    logs: Logs,
) -> None:
    """Emulate a Vicon Tracker: the loopback world's true poses (sim/truth) in, real Tracker
    UDP Object Stream datagrams out at the mocap rate (100 Hz), with noise, latency,
    dropouts, occlusions and identity swaps. Feed it to `fiedler mocap --source vicon-udp`.
    """
    from fiedler.agent.runtime.emulators import serve_vicon_emulator

    logs.start()
    path, cfg = load_experiment(config)
    check_duration(duration)
    opts = vicon_emulator_options(
        cfg, occlude=occlude or (), swap=swap or (), noise_m=noise_m, noise_rad=noise_rad,
        latency_s=latency_s, dropout_p=dropout,
        occlusion_style=None if occlusion_style is None else str(occlusion_style),
        seed=seed)
    check_udp_target(host, port)
    if not logs.quiet:
        typer.echo(f"vicon emulator -> udp {host}:{port}", color=False)
    serve_vicon_emulator(cfg, net.endpoints(), host, port, duration=duration,
                         truth_max_age_s=truth_max_age_s, wait_mocap=wait_mocap,
                         options=opts, config_path=path)
