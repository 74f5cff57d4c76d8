"""Latency benchmark: mocap frame publication → the resulting command at the bridge.

Starts N real `fiedler agent` processes (real-time clock) on loopback Zenoh, plays the mocap
role itself at `--rate` Hz (robots held at their start poses), and plays every bridge: for each
frame it records publication time and the arrival time of each agent's command for that frame
(the Command carries the frame number), time-stamped on Zenoh's receive thread. It splits the
total into mocap t_pub → the agent's command t_pub (Unix time, same host) and the rest (the
command's way back). Beside it, the raw Zenoh round trip between this process and an echo
process (callbacks on the receive threads too), same config, same payload size.

    .venv/bin/python bench/latency.py --robots 6 --rate 100 --seconds 20
    .venv/bin/python bench/latency.py --robots 6 --rate 100 --seconds 20 --secure

--secure: the same with security on (issue 10): fresh fleet credentials, every link TLS with
mutual authentication, every process enforcing the fleet's access-control rules. The mocap
role then runs on a session with the `mocap` certificate and the bridge role on one with the
`operator` certificate (which may read commands), both in this process (one clock).

Prints p50/p90/p99/max in ms and writes a JSON line with --json.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import yaml
import zenoh
from fiedler.agent.net import wire
from fiedler.agent.net.transport import free_tcp_ports

ROOT = Path(__file__).resolve().parents[1]


def fleet_config(n: int, rate: float) -> dict:
    robots = []
    for i in range(n):  # a ring of radius 0.9 m: connected, no collision term at rest
        a = 2 * np.pi * i / n
        x, y = float(0.9 * np.cos(a)), float(0.9 * np.sin(a))
        robots.append({"id": i + 1, "start": {"x": x, "y": y, "theta_deg": 0.0},
                       "goal": [x, y]})
    return {"name": "bench", "robots": robots, "rate_hz": rate, "duration_s": 3600.0}


def zconfig(listen: str, connect: list[str], security: tuple | None = None) -> zenoh.Config:
    if security is not None:
        from fiedler.agent.config import RuntimeConfig
        from fiedler.agent.net.transport import zenoh_config

        return zenoh_config(RuntimeConfig(), listen=[listen], connect=connect,
                            security=security)
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", json.dumps([listen]))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("scouting/multicast/enabled", "false")
    return c


def pct(a: list[float]) -> dict[str, float]:
    x = np.asarray(a) * 1e3
    if x.size == 0:
        return {"n": 0}
    return {"n": int(x.size), "p50_ms": float(np.percentile(x, 50)),
            "p90_ms": float(np.percentile(x, 90)), "p99_ms": float(np.percentile(x, 99)),
            "max_ms": float(x.max())}


ECHO = r"""
import json, sys, threading, zenoh
listen, connect, key_in, key_out = sys.argv[1:5]
c = zenoh.Config()
c.insert_json5("mode", '"peer"'); c.insert_json5("listen/endpoints", json.dumps([listen]))
c.insert_json5("connect/endpoints", json.dumps([connect]))
c.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(c)
pub = s.declare_publisher(key_out, express=True, priority=zenoh.Priority.REAL_TIME)
sub = s.declare_subscriber(key_in, zenoh.handlers.Callback(
    lambda smp: pub.put(smp.payload.to_bytes()), indirect=False))
print("ready", flush=True)
sys.stdin.read()
sub.undeclare(); s.close()
"""


def direct(cb: Callable[[zenoh.Sample], object]) -> zenoh.handlers.Callback:
    """Run the callback on Zenoh's receive thread: time stamps when the message arrives in
    this process, not after the hand-over to zenoh-python's helper thread."""
    return zenoh.handlers.Callback(cb, indirect=False)


def zenoh_rtt(session: zenoh.Session, my_ep: str, samples: int, period: float) -> dict:
    port = free_tcp_ports(1)[0]
    ep = f"tcp/127.0.0.1:{port}"
    echo = subprocess.Popen([sys.executable, "-c", ECHO, ep, my_ep, "bench/ping", "bench/pong"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    assert echo.stdout is not None
    echo.stdout.readline()
    got = threading.Event()
    rtts: list[float] = []
    sub = session.declare_subscriber("bench/pong", direct(lambda s: got.set()))
    pub = session.declare_publisher("bench/ping", express=True, priority=zenoh.Priority.REAL_TIME)
    payload = bytes(wire.HEADER.size + 60)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:  # wait for the route
        got.clear()
        pub.put(payload)
        if got.wait(0.1):
            break
    for _ in range(samples):
        got.clear()
        t0 = time.perf_counter()
        pub.put(payload)
        if got.wait(1.0):
            rtts.append(time.perf_counter() - t0)
        time.sleep(period)
    sub.undeclare()
    pub.undeclare()
    assert echo.stdin is not None
    echo.stdin.close()
    echo.wait(5)
    return pct(rtts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--robots", type=int, default=6)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--warmup", type=float, default=3.0, help="[s] frames not counted")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--secure", action="store_true", help="TLS + mutual auth + ACL")
    args = ap.parse_args()
    n = args.robots
    tmp = Path(tempfile.mkdtemp(prefix="fiedler-bench-"))
    cfg_path = tmp / "bench.yaml"
    data = fleet_config(n, args.rate)
    fleet = f"bench{os.getpid()}"
    keys = wire.KeySpace(fleet)
    ports = free_tcp_ports(n + 2)
    scheme = "tls" if args.secure else "tcp"
    me = f"{scheme}/127.0.0.1:{ports[0]}"
    if args.secure:
        from fiedler.agent.config import parse_config
        from fiedler.agent.net.security import identities, init_credentials, session_security

        data["security"] = {"credentials": "creds"}
        init_credentials(tmp / "creds", identities(parse_config(data)))
    cfg_path.write_text(yaml.safe_dump(data))
    if args.secure:
        from fiedler.agent.config import load_config

        fcfg = load_config(cfg_path)
        session = zenoh.open(zconfig(me, [], session_security(fcfg, cfg_path, "mocap", keys)))
        reader_ep = f"tls/127.0.0.1:{ports[n + 1]}"
        reader = zenoh.open(zconfig(reader_ep, [], session_security(fcfg, cfg_path,
                                                                    "operator", keys)))
        connect_to = [me, reader_ep]
    else:
        session = zenoh.open(zconfig(me, []))
        reader = session
        connect_to = [me]
    lock = threading.Lock()
    sent: dict[int, float] = {}
    lat: list[float] = []
    agent_side: list[float] = []  # mocap t_pub → command t_pub (both Unix time, same host)
    got_first = threading.Event()

    def on_cmd(sample: zenoh.Sample) -> None:
        t = time.perf_counter()
        part = wire.output_part(sample.payload.to_bytes(), wire.MsgType.COMMAND)
        rec, _ = wire.decode(part or b"", wire.MsgType.COMMAND, None)
        if isinstance(rec, wire.Command):
            got_first.set()
            with lock:
                t0 = sent.get(rec.frame)
                if t0 is not None:
                    lat.append(t - t0)
                    agent_side.append(rec.t_pub - rec.t_capture)

    sub = reader.declare_subscriber(f"{keys.ns}/agent/*/*", direct(on_cmd))  # out and cmd
    rt = zenoh.Priority.REAL_TIME
    pub = session.declare_publisher(keys.mocap, express=True, priority=rt)
    procs = [subprocess.Popen(
        [sys.executable, "-m", "fiedler.agent.cli", "agent", str(cfg_path), "--id", str(i),
         "--fleet", fleet, "--listen", f"{scheme}/127.0.0.1:{ports[i]}",
         *[a for ep in connect_to for a in ("--connect", ep)]],
        cwd=ROOT, start_new_session=True) for i in range(1, n + 1)]
    cfg = fleet_config(n, args.rate)
    period = 1.0 / args.rate
    try:
        frame = 0
        t_start = time.perf_counter()
        t_measure = None
        counted = 0
        while True:
            now = time.perf_counter()
            if got_first.is_set() and t_measure is None:
                t_measure = now + args.warmup
            if t_measure is not None and now > t_measure + args.seconds:
                break
            if now - t_start > 60 and not got_first.is_set():
                raise SystemExit("agents never answered")
            counting = t_measure is not None and now >= t_measure
            t_pub = time.time()
            datas = [wire.encode(wire.MocapPose(r["id"], frame, t_pub, t_pub, r["start"]["x"],
                                                r["start"]["y"], 0.0)) for r in cfg["robots"]]
            with lock:
                if counting:
                    sent[frame] = time.perf_counter()
                    counted += 1
            pub.put(wire.encode_mocap_frame(datas))  # one frame for the fleet, as the mocap
            frame += 1
            nxt = t_start + frame * period
            time.sleep(max(0.0, nxt - time.perf_counter()))
        time.sleep(0.2)
        with lock:
            e2e = pct(lat)
            inside = pct(agent_side)
            expected = counted * n
        result = {"robots": n, "rate_hz": args.rate, "secure": args.secure,
                  "frame_to_command": e2e,
                  "frame_pub_to_command_pub": inside,
                  "commands_expected": expected, "commands_received": e2e.get("n", 0),
                  # the echo is a plain peer: with --secure it could not connect
                  "zenoh_rtt_same_payload": None if args.secure else
                  zenoh_rtt(session, me, 2000, period)}
    finally:
        for p in procs:
            p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(10)
        sub.undeclare()
        if reader is not session:
            reader.close()
        session.close()
    if args.json:
        print(json.dumps(result))
    else:
        f, r = result["frame_to_command"], result["zenoh_rtt_same_payload"]
        print(f"{n} agents at {args.rate:.0f} Hz{' (secure: mTLS + ACL)' if args.secure else ''}"
              f", {f['n']} commands "
              f"(of {result['commands_expected']} expected)")
        print(f"  mocap frame → command at bridge: p50 {f['p50_ms']:.3f} ms  p90 "
              f"{f['p90_ms']:.3f}  p99 {f['p99_ms']:.3f}  max {f['max_ms']:.3f}")
        a = result["frame_pub_to_command_pub"]
        print(f"  of which mocap t_pub → agent's command t_pub: p50 {a['p50_ms']:.3f} ms  p90 "
              f"{a['p90_ms']:.3f}  p99 {a['p99_ms']:.3f}  max {a['max_ms']:.3f}")
        if r is not None:
            print(f"  raw Zenoh round trip ({period * 1e3:.0f} ms apart): p50 {r['p50_ms']:.3f} "
                  f"ms  p90 {r['p90_ms']:.3f}  p99 {r['p99_ms']:.3f}  max {r['max_ms']:.3f}")


if __name__ == "__main__":
    main()
