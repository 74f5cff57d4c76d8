"""The drive backend and the pose source of a process, picked by name (bridge/, mocap/).

Each refusal is one ConfigError line naming the flag, the value and what to give instead;
`fiedler.agent.cli.main.main` prints it as `error: ...` with exit code 2.
"""

from __future__ import annotations

from pathlib import Path

from fiedler.agent.config import ConfigError, ExperimentConfig
from fiedler.agent.core.state import Pose2D
from fiedler.agent.interfaces import DriveBackend, PoseSource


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


def _source_options(name: str, cfg: ExperimentConfig, path: Path | None, host: str | None,
                    port: int | None) -> dict[str, object]:
    """open_source's keyword options from --file/--host/--port, refusing a flag `name` ignores."""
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
    return opts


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

    opts = _source_options(name, cfg, path, host, port)
    try:
        return open_source(name, config=cfg, **opts)
    except OSError as err:
        if name == "vicon-udp":
            extra = cfg.mocap.model_extra or {}
            udp = {**(extra.get("vicon_udp") or {}), **opts}
            where = f"udp {udp.get('host', '0.0.0.0')}:{udp.get('port', 51001)}"
            raise ConfigError(f"--source vicon-udp: cannot receive on {where} "
                              f"({err.strerror or err}); is another mocap adapter running, "
                              "or is --host not an address of this machine?") from None
        raise ConfigError(f"--source {name}: {err.strerror or err}") from None
    except (MocapError, ValueError) as err:
        raise ConfigError(f"--source {name}: {err}") from None
