"""An agent's Python per frame, without the fleet's noise: capture, then replay.

`bench/cost.py` measures a whole `fiedler run`, whose figures drift ±30 % with the machine and
mix the agent's Python with Zenoh's threads and the kernel's wake-ups. This bench isolates the
part fiedler's own code decides: what the agent's thread does per mocap frame.

1. capture: run `fiedler run CONFIG` and record, from an outside Zenoh session, every mocap
   frame and every peer Output on the peers' key, as they arrive (raw payloads, in order);
2. replay: one real AgentLoop (a real Zenoh session, its publishers declared, nobody
   listening) takes those payloads frame by frame through the same methods its run loop calls
   (`_absorb` of the peers' states heard since the last frame, then `_on_frame`), timed with
   the thread's CPU clock.

    .venv/bin/python bench/agent_replay.py configs/formation.yaml [--robot 3] [--seconds 8]
    .venv/bin/python bench/agent_replay.py --from-file /tmp/capture.pkl   (replay only)
    .venv/bin/python bench/agent_replay.py --from-file /tmp/capture.pkl --cold

Prints µs of the agent thread's CPU per frame (median and mean over the replay, best of
--repeat) and, with --profile, the functions that take it (cProfile, by total time); then the
recorder's CPU per frame for decoding and writing every sample of the capture into an MCAP
(its Zenoh hand-over not included).
"""

from __future__ import annotations

import argparse
import cProfile
import math
import os
import pickle
import pstats
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def capture(config: Path, seconds: float, skip: float) -> dict:
    """Raw (key, payload) of the fleet's mocap frames and peer states, in arrival order."""
    import zenoh
    from fiedler.agent.config import load_config
    from fiedler.agent.net.transport import free_tcp_ports
    from fiedler.agent.runtime.process_shell import fleet_name

    cfg = load_config(config)
    fleet = f"replay{os.getpid()}"
    endpoint = f"tcp/127.0.0.1:{free_tcp_ports(1)[0]}"
    ns = f"fiedler/{fleet_name(cfg, fleet)}"
    got: list[tuple[str, bytes, float]] = []
    lock = threading.Lock()
    on = threading.Event()

    def take(sample: zenoh.Sample) -> None:
        if on.is_set():
            with lock:
                got.append((str(sample.key_expr), sample.payload.to_bytes(), time.time()))

    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.Popen(
            [sys.executable, "-m", "fiedler.agent.cli", "run", str(config), "--fleet", fleet,
             "--duration", str(skip + seconds + 4), "--no-report", "--no-status",
             "--out", str(Path(tmp) / "c.mcap"), "--connect", endpoint],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
        session = zenoh.open(_alone([endpoint]))
        try:
            subs = [session.declare_subscriber(f"{ns}/**", take)]  # all: the recorder's too
            on.set()
            t0 = time.monotonic()
            while time.monotonic() - t0 < 60 and not any(k.endswith("/mocap") for k, _, _ in
                                                         _peek(got, lock)):
                time.sleep(0.2)
            with lock:
                got.clear()
            time.sleep(skip)
            with lock:
                got.clear()
            time.sleep(seconds)
            on.clear()
            for s in subs:
                s.undeclare()
        finally:
            session.close()
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
    return {"config": str(config), "ns": ns, "fleet": fleet_name(cfg, fleet), "samples": got}


def _alone(listen: list[str]) -> object:
    """A Zenoh config that meets only who connects to `listen` (no scouting)."""
    import json

    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("scouting/multicast/enabled", "false")
    return c


def _peek(got: list, lock: threading.Lock) -> list:
    with lock:
        return list(got[-50:])


def frames(cap: dict, robot: int) -> list[tuple[dict[int, list[bytes]], bytes, float]]:
    """Per mocap frame: the peers' Outputs heard since the previous one, the frame and the
    Unix time it arrived."""
    out: list[tuple[dict[int, list[bytes]], bytes, float]] = []
    peers: dict[int, list[bytes]] = {}
    for key, payload, t in cap["samples"]:
        if key.endswith("/mocap"):
            out.append((peers, payload, t))
            peers = {}
            continue
        if not key.endswith("/out") or "/agent/" not in key:
            continue  # the peers' key only: what an agent subscribes to
        rid = int(key.rsplit("/", 2)[-2])
        if rid != robot:
            peers.setdefault(rid, []).append(payload)
    return out


def replay(cap: dict, robot: int, repeat: int, profile: bool, cold: bool = False
           ) -> list[float]:
    """µs of thread CPU per frame, for each frame of the best of `repeat` passes. cold: a
    32 MB array is written between frames, so each frame starts with the caches another
    process would have left (in the fleet 14 processes take turns on two cores)."""
    import numpy as np
    import zenoh
    from fiedler.agent.config import load_config
    from fiedler.agent.net import wire
    from fiedler.agent.runtime.agent_loop import AgentLoop

    cfg = load_config(Path(cap["config"]))
    seq = frames(cap, robot)
    best: list[float] | None = None
    prof = cProfile.Profile() if profile else None
    now = [0.0]  # the capture's Unix time of the frame being replayed: no frame is stale
    with zenoh.open(_alone([])) as session:
        for _ in range(repeat):
            loop = AgentLoop(session, cfg, robot, wire.KeySpace(f"{cap['fleet']}x"),
                             stop=threading.Event(), wall=lambda: now[0])
            loop.declare()
            loop.peers.alive.update(set(cfg.robot_ids) - {robot})
            times: list[float] = []
            if prof is not None:
                prof.enable()
            junk = np.ones(4_000_000) if cold else None
            for peers, frame, t_arrived in seq:
                now[0] = t_arrived
                if junk is not None:
                    junk *= 1.0  # outside the timed span
                t0 = time.thread_time_ns()
                loop._absorb(peers, [])
                loop._on_frame(frame, time.monotonic())
                times.append((time.thread_time_ns() - t0) / 1e3)
            if prof is not None:
                prof.disable()
            loop.token.undeclare()
            loop.undeclare()
            if best is None or statistics.median(times) < statistics.median(best):
                best = times
    if prof is not None:
        pstats.Stats(prof).sort_stats(os.environ.get("REPLAY_SORT", "tottime")).print_stats(30)
    assert best is not None
    return best


def replay_recorder(cap: dict, repeat: int, nap_s: float | None = None) -> float:
    """µs of thread CPU per mocap frame for the recorder's decoding and writing of every
    sample of the capture (the whole fleet namespace) in its drain passes (what arrived
    within each nap, `recorder.IDLE_SLEEP_S` unless given), best of `repeat`."""
    from fiedler.agent.config import load_config
    from fiedler.agent.log.writer import LogWriter
    from fiedler.agent.net import wire
    from fiedler.agent.runtime.recorder import IDLE_SLEEP_S, Recorder, warm_connectivity

    nap_s = IDLE_SLEEP_S if nap_s is None else nap_s

    cfg = load_config(Path(cap["config"]))
    keys = wire.KeySpace(cap["fleet"])
    samples = [(k, p, t) for k, p, t in cap["samples"] if "/alive/" not in k]
    n_frames = sum(1 for k, _, _ in samples if k.endswith("/mocap"))
    passes: list[list[tuple[str, bytes]]] = []  # what arrived within each nap: one drain pass
    t_pass = -math.inf
    for key, payload, t in samples:
        if t - t_pass >= nap_s:
            passes.append([])
            t_pass = t
        passes[-1].append((key, payload))
    warm_connectivity()
    best = math.inf
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeat):
            rec = Recorder(None, keys, cfg, Path(tmp) / f"r{r}.mcap",  # type: ignore[arg-type]
                           stop=threading.Event())
            with LogWriter(rec.out, cfg, source="run") as w:
                t0 = time.thread_time_ns()
                for items in passes:
                    rec._write_pass(w, items)
                best = min(best, (time.thread_time_ns() - t0) / 1e3 / max(1, n_frames))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("config", nargs="?", type=Path, default=ROOT / "configs" / "formation.yaml")
    ap.add_argument("--robot", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=8.0, help="captured motion")
    ap.add_argument("--skip", type=float, default=2.0, help="seconds of the run not captured")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--save", type=Path, help="keep the capture here")
    ap.add_argument("--from-file", type=Path, help="replay a saved capture")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--cold", action="store_true",
                    help="flush the caches between frames (a 32 MB array written)")
    args = ap.parse_args()
    if args.from_file:
        cap = pickle.loads(args.from_file.read_bytes())
    else:
        cap = capture(args.config, args.seconds, args.skip)
        if args.save:
            args.save.write_bytes(pickle.dumps(cap))
    seq = frames(cap, args.robot)
    n_states = sum(len(v) for p, _, _ in seq for v in p.values())
    times = replay(cap, args.robot, args.repeat, args.profile, args.cold)
    print(f"{Path(cap['config']).name}, robot {args.robot}: {len(seq)} frames, "
          f"{n_states / max(1, len(seq)):.2f} peer states per frame")
    print(f"  agent thread CPU per frame: median {statistics.median(times):.0f} µs, "
          f"mean {statistics.fmean(times):.0f} µs, p90 "
          f"{statistics.quantiles(times, n=10)[-1]:.0f} µs (best of {args.repeat})")
    if any("/sim/truth/" in k for k, _, _ in cap["samples"]):
        per = replay_recorder(cap, args.repeat)
        print(f"  recorder thread CPU per frame, decoding and writing every sample: {per:.0f} µs")


if __name__ == "__main__":
    main()
