"""Capacity benchmark: the largest fleet (N agents + N bridges) that holds rate_hz in real time.

For each N it runs `fiedler run` (real-time clock, loopback, simulated mocap) on a ring of N
robots that hold still, samples CPU and RSS of every child with psutil, and counts from the
recorded MCAP the missed ticks: mocap frames for which a robot has no command logged.

    .venv/bin/python bench/capacity.py --robots 6 10 20 --seconds 10

A fleet "holds" the rate when missed ticks < 1 % for every robot.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import yaml

from agent.recording import read_log

ROOT = Path(__file__).resolve().parents[1]


def ring(n: int, rate: float, seconds: float) -> dict:
    radius = max(0.9, 0.5 * n / np.pi)  # ≥ 1 m between neighbours on the ring for large n
    robots = []
    for i in range(n):
        a = 2 * np.pi * i / n
        x, y = float(radius * np.cos(a)), float(radius * np.sin(a))
        robots.append({"id": i + 1, "start": {"x": x, "y": y, "theta_deg": 0.0}, "goal": [x, y]})
    return {"name": f"capacity{n}", "robots": robots, "rate_hz": rate, "duration_s": seconds,
            "control": {"rho1": 0.7, "rho2": 2.3}}


def sample(proc: psutil.Process, stop: threading.Event, out: dict[int, list]) -> None:
    """Every second: CPU % (since the previous sample of the same process) and RSS."""
    seen: dict[int, psutil.Process] = {}
    while not stop.is_set():
        try:
            for c in proc.children(recursive=True):
                p = seen.setdefault(c.pid, c)
                try:
                    cpu = p.cpu_percent(None)
                    row = out.setdefault(c.pid, [" ".join(p.cmdline()[3:5]), 0.0, 0])
                    row[1], row[2] = max(row[1], cpu), p.memory_info().rss
                except psutil.Error:
                    pass
        except psutil.Error:
            return
        stop.wait(1.0)


def run_one(n: int, rate: float, seconds: float) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix=f"fiedler-cap{n}-"))
    cfg = tmp / "ring.yaml"
    cfg.write_text(yaml.safe_dump(ring(n, rate, seconds)))
    out = tmp / "run.mcap"
    t0 = time.monotonic()
    p = subprocess.Popen([sys.executable, "-m", "agent.cli", "run", str(cfg), "--out", str(out),
                          "--no-status", "--no-report"], cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    stop = threading.Event()
    stats: dict[int, list] = {}
    th = threading.Thread(target=sample, args=(psutil.Process(p.pid), stop, stats), daemon=True)
    th.start()
    rc = p.wait(seconds + 180)
    stop.set()
    th.join()
    log = read_log(out)
    frames = len(log.fleet)
    missed = {rid: max(0, frames - len(r.command)) / max(frames, 1)
              for rid, r in log.robots.items()}
    agents = [v for v in stats.values() if v[0].startswith("agent")]
    bridges = [v for v in stats.values() if v[0].startswith("bridge")]
    return {
        "n": n, "rc": rc, "wall_s": time.monotonic() - t0, "frames": frames,
        "expected_frames": round(seconds * rate),
        "missed_max_pct": 100 * max(missed.values()) if missed else None,
        "agent_cpu_pct_peak": float(np.mean([a[1] for a in agents])) if agents else None,
        "agent_rss_mb": float(np.mean([a[2] for a in agents]) / 2**20) if agents else None,
        "bridge_cpu_pct_peak": float(np.mean([b[1] for b in bridges])) if bridges else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--robots", type=int, nargs="+", default=[6, 10, 20])
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    for n in args.robots:
        r = run_one(n, args.rate, args.seconds)
        print(json.dumps(r), flush=True)


if __name__ == "__main__":
    main()
