"""The hardware emulators as processes of the loopback world: a virtual Create as robot <id>
(`fiedler virtual-create CONFIG --id K`) and a Vicon Tracker (`fiedler vicon-emulator`).

The commands (agent/cli/hardware.py) check their flags and call these.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from pathlib import Path

import zenoh
from fiedler.agent.config import ConfigError, ExperimentConfig
from fiedler.agent.net import wire
from fiedler.agent.runtime.lab_lines import PresenceWatch
from fiedler.agent.runtime.process_shell import Endpoints, serve

log = logging.getLogger(__name__)


def _vcreate_status(c: object, robot_id: int, state: str) -> dict[str, object]:
    """The status record `vcreate-<id>` of the emulator core `c` (a VirtualCreate)."""
    from fiedler.bridge.pty_server import describe_final, mode_name

    p = c.pose  # type: ignore[attr-defined]
    return {"role": "vcreate", "robot_id": robot_id, "state": state,
            "model": c.model,  # type: ignore[attr-defined]
            "mode": mode_name(c),  # type: ignore[arg-type]
            "wheels_mm_s": [c.right_mm_s, c.left_mm_s],  # type: ignore[attr-defined]
            "pose": [p.x, p.y, p.theta],
            "final": describe_final(c) if state == "stopped" else None,  # type: ignore[arg-type]
            "counters": {f.name: getattr(c.counters, f.name)  # type: ignore[attr-defined]
                         for f in dataclasses.fields(c.counters)  # type: ignore[attr-defined]
                         if f.name != "opcodes"}}


def serve_virtual_robot(cfg: ExperimentConfig, robot_id: int, core: object, where: Endpoints,
                        *, config_path: Path | None, link: Path | None, rate_hz: float,
                        truth_hz: float) -> None:
    """The emulator `core` as robot <id> of the loopback world, until stopped.

    Publishes TruePose on sim/truth/<id> (every round(rate_hz / truth_hz) ticks), a status
    `vcreate-<id>` at runtime.status_hz, and the token alive/vcreate/<id>; closes the session
    after the emulator has stopped and read the host's last bytes.
    """
    from fiedler.bridge.pty_server import serve_virtual_create
    from fiedler.bridge.virtual_create import TruePosePublisher, VirtualCreate, VirtualCreateShell

    assert isinstance(core, VirtualCreate)
    every = max(1, round(rate_hz / truth_hz))
    name = f"vcreate-{robot_id}"

    def body(session: zenoh.Session, cfg: ExperimentConfig, keys: wire.KeySpace,
             stop: threading.Event) -> None:
        from fiedler.agent.net.streams import declare_logged_publisher

        pub = declare_logged_publisher(session, keys.truth(robot_id), express=True,
                                       rate_hz=rate_hz / max(every, 1))
        pub_status = declare_logged_publisher(session, keys.status(name), rate_hz=4.0)
        # the "vcreate" role is outside wire.ROLES (agents, bridges and mocap never wait for
        # it); the recorder logs its join/leave events and the orchestrator sees it go.
        token = session.liveliness().declare_token(keys.alive("vcreate", robot_id))
        publisher = TruePosePublisher(pub.put, robot_id, core, 1.0 / rate_hz, every=every)

        def put_status(shell: VirtualCreateShell) -> None:
            rec = wire.Status(name, shell.with_core(
                lambda c: _vcreate_status(c, robot_id, "running")))
            try:
                pub_status.put(wire.encode(rec))
            except (ValueError, zenoh.ZError) as err:
                log.warning("%s: status not published: %s", name, err)

        try:
            serve_virtual_create(core, link=link, rate_hz=rate_hz, stop=stop, on_pose=publisher,
                                 every_s=1.0 / cfg.runtime.status_hz, on_period=put_status)
        finally:
            try:
                pub_status.put(wire.encode(wire.Status(
                    name, _vcreate_status(core, robot_id, "stopped"))))
            except (ValueError, zenoh.ZError) as err:
                log.warning("%s: final status not published: %s", name, err)
            for ent in (token, pub_status, pub):
                try:
                    ent.undeclare()
                except zenoh.ZError as err:  # pragma: no cover
                    log.debug("undeclare failed: %s", err)

    serve(cfg, where, body, identity=name, config_path=config_path)


def serve_vicon_emulator(cfg: ExperimentConfig, where: Endpoints, host: str, port: int, *,
                         duration: float | None, truth_max_age_s: float, wait_mocap: bool,
                         options: dict[str, object], config_path: Path) -> None:
    """The Tracker emulator sending to udp host:port until stopped (or `duration` s)."""
    from fiedler.mocap.vicon_emulator import run_emulator

    def body(s: zenoh.Session, c: ExperimentConfig, k: wire.KeySpace,
             stop: threading.Event) -> None:
        watch = PresenceWatch(s, k, "vicon-emulator", ["mocap"] if wait_mocap else [])
        try:
            run_emulator(c, host, port, session=s, stop=stop, duration_s=duration, keys=k,
                         wait_for_mocap=wait_mocap,
                         truth_max_age_s=truth_max_age_s or None, **options)  # type: ignore[arg-type]
        except ValueError as err:  # ViconEmulator's parameter checks
            raise ConfigError(f"vicon-emulator: {err}") from None
        except OSError as err:
            raise ConfigError(f"vicon-emulator: cannot send to {host}:{port}: "
                              f"{err.strerror or err}") from None
        finally:
            watch.close()

    serve(cfg, where, body, identity="emulator", config_path=config_path)
