"""The processes `fiedler run` spawns, each in its shell (process_shell.serve): one robot's
agent and bridge, the mocap adapter and the recorder.

Each is the service (agent_loop, bridge/service.py, mocap/service.py, recorder) plus the lab
lines of what it waits for and what appears or goes silent (lab_lines). The commands
(agent/cli/processes.py) check their flags and call these; the services are imported here,
late, so that a process loads only its own (the agent's compiled tick is not a bridge's cost).
"""

from __future__ import annotations

import threading
from pathlib import Path

import zenoh
from fiedler.agent.config import ExperimentConfig
from fiedler.agent.net import wire
from fiedler.agent.runtime.devices import make_backend, make_source
from fiedler.agent.runtime.lab_lines import (
    AnnouncedBackend,
    AnnouncedSource,
    PresenceWatch,
    SilenceWatch,
    events,
    tick_watch,
)
from fiedler.agent.runtime.process_shell import Endpoints, serve


def run_agent(cfg: ExperimentConfig, robot_id: int, where: Endpoints, *, clock: str,
              wait_recorder: bool, config_path: Path) -> None:
    """Robot `robot_id`'s agent until stopped, saying when a peer or its own pose comes or goes."""
    from fiedler.agent.runtime.agent_loop import AgentLoop

    me = f"agent {robot_id}"

    def body(s: zenoh.Session, cfg: ExperimentConfig, k: wire.KeySpace,
             stop: threading.Event) -> None:
        peers = [f"agent {i}" for i in cfg.robot_ids if i != robot_id]
        watch = PresenceWatch(s, k, me, [*peers, "mocap", f"bridge {robot_id}"])
        pose = SilenceWatch(f"{me}: mocap pose of {cfg.robot(robot_id).subject}")
        ticker = threading.Thread(target=tick_watch, args=(pose, stop), daemon=True)
        ticker.start()
        try:
            # the loop tells of each frame: a second subscription to the pose cost every
            # frame one more Zenoh delivery
            AgentLoop(s, cfg, robot_id, k, clock=clock, stop=stop,
                      wait_recorder=wait_recorder, on_frame=pose.seen).run()
        finally:
            watch.close()

    serve(cfg, where, body, identity=f"agent-{robot_id}", config_path=config_path)


def run_bridge(cfg: ExperimentConfig, robot_id: int, where: Endpoints, *, backend: str,
               port: str | None, model: str | None, lockstep: bool, wait_recorder: bool,
               config_path: Path) -> None:
    """Robot `robot_id`'s bridge on `backend` until stopped, saying why the robot is silent."""
    from fiedler.bridge.service import BridgeService

    me = f"bridge {robot_id}"

    def body(s: zenoh.Session, cfg: ExperimentConfig, k: wire.KeySpace,
             stop: threading.Event) -> None:
        be = make_backend(backend, cfg, robot_id, port=port, model=model)
        if backend == "create":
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

    serve(cfg, where, body, identity=f"bridge-{robot_id}", config_path=config_path)


def run_mocap(cfg: ExperimentConfig, where: Endpoints, *, source: str,
              replay_file: Path | None, host: str | None, port: int | None,
              duration: float | None, lockstep: bool, wait_recorder: bool,
              config_path: Path) -> None:
    """The mocap adapter on `source` until stopped (or `duration` s of frames; sim: duration_s)."""
    from fiedler.mocap.service import MocapService

    wants = ("agent", "bridge", *(("recorder",) if wait_recorder else ()))

    def body(s: zenoh.Session, cfg: ExperimentConfig, k: wire.KeySpace,
             stop: threading.Event) -> None:
        src = make_source(source, cfg, replay_file, host=host, port=port)
        if src is not None:
            where = ""
            addr = getattr(src, "address", None)
            if addr is not None:
                where = " on udp {}:{}".format(*addr)
            events.info("mocap: waiting for %s frames%s", source, where)
            src = AnnouncedSource(src, f"mocap: {source}")  # type: ignore[assignment]
        rate = cfg.mocap.rate_hz or cfg.rate_hz
        if duration is not None:
            frames: int | None = round(duration * rate)
        else:
            frames = round(cfg.duration_s * rate) if source == "sim" else None
        peers = [f"{role} {i}" for role in ("agent", "bridge") for i in cfg.robot_ids]
        watch = PresenceWatch(s, k, "mocap", peers + (["recorder"] if wait_recorder else []))
        try:
            MocapService(s, k, cfg, source=src, lockstep=lockstep, max_frames=frames,
                         stop=stop, wait_for=wants).run()
        finally:
            watch.close()

    serve(cfg, where, body, identity="mocap", config_path=config_path)


def run_recorder(cfg: ExperimentConfig, where: Endpoints, out: Path, *,
                 duration: float | None, live: tuple[str, int] | None, lockstep: bool,
                 config_path: Path) -> None:
    """The recorder into `out` until stopped; `live` (host, port): also a Foxglove WebSocket."""
    from fiedler.agent.log.live import LiveView
    from fiedler.agent.runtime.recorder import Recorder

    def body(s: zenoh.Session, cfg: ExperimentConfig, k: wire.KeySpace,
             stop: threading.Event) -> None:
        if duration is not None:
            cfg = cfg.with_overrides(duration_s=duration)
        peers = [f"{role} {i}" for role in ("agent", "bridge") for i in cfg.robot_ids]
        watch = PresenceWatch(s, k, "recorder", [*peers, "mocap"])
        view = LiveView(*live) if live is not None else None
        if view is not None:
            print(f"live view: ws://{view.host}:{view.port} (Foxglove WebSocket)", flush=True)
        try:
            Recorder(s, k, cfg, out, stop=stop, live=view, lockstep=lockstep).run()
        finally:
            watch.close()
            if view is not None:
                view.close()

    serve(cfg, where, body, identity="recorder", config_path=config_path)
