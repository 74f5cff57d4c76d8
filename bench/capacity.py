"""Capacity benchmark: the largest fleet (N agents + N bridges) that holds rate_hz in real time.

For each N it runs `fiedler run` (real-time clock, loopback, simulated mocap) on a ring of N
robots that hold still, samples CPU and RSS of every child with psutil, and counts from the
processes' own final counters the missed ticks: mocap frames an agent never ticked (the mocap
skips frame numbers when it overruns; an agent drops frames beyond its 16-frame queue).

    .venv/bin/python bench/capacity.py --robots 6 10 20 --seconds 15

A fleet "holds" the rate when missed ticks < 1 % for every robot.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import yaml
from fiedler.agent.log.reader import read_log
from fiedler.agent.report.completeness import completeness
from fiedler.agent.runtime.forking import child_role

ROOT = Path(__file__).resolve().parents[1]
STATE_EVERY = 4  # as configs/formation.yaml


def ring(n: int, rate: float, seconds: float, state_every: int = STATE_EVERY,
         peer_scope: float | None = 0.5) -> dict:
    radius = max(0.9, 0.5 * n / np.pi)  # ≥ 1 m between neighbours on the ring for large n
    robots = []
    for i in range(n):
        a = 2 * np.pi * i / n
        x, y = float(radius * np.cos(a)), float(radius * np.sin(a))
        robots.append({"id": i + 1, "start": {"x": x, "y": y, "theta_deg": 0.0}, "goal": [x, y]})
    return {"name": f"capacity{n}", "robots": robots, "rate_hz": rate, "duration_s": seconds,
            "control": {"rho1": 0.7, "rho2": 2.3}, "state_every": state_every,
            "runtime": {"peer_scope_m": peer_scope}}


def stock_readable(path: Path) -> int | None:
    """Messages the stock `mcap` reader reads from the file (CRCs checked), None if it refuses."""
    from mcap.reader import make_reader

    try:
        with path.open("rb") as f:
            return sum(1 for _ in make_reader(f, validate_crcs=True).iter_messages())
    except Exception:  # the stock reader's errors have no common base class
        return None


def sample(proc: psutil.Process, stop: threading.Event, out: dict[int, dict]) -> None:
    """Every second, for every child: (t, user+system CPU seconds, RSS) and its role."""
    seen: dict[int, psutil.Process] = {}
    while not stop.is_set():
        try:
            children = proc.children(recursive=True)
        except psutil.Error:
            return
        for c in children:
            p = seen.setdefault(c.pid, c)
            try:
                with p.oneshot():
                    cpu = p.cpu_times()
                    found = child_role(c.pid)
                    role = found[0] if found else p.cmdline()[3]
                    row = out.setdefault(c.pid, {"role": role, "samples": []})
                    row["samples"].append((time.monotonic(), cpu.user + cpu.system,
                                           p.memory_info().rss))
            except (psutil.Error, IndexError):
                pass
        stop.wait(1.0)


def steady_cpu(samples: list[tuple[float, float, int]]) -> float | None:
    """Median CPU % over the 1 s intervals of a process's life: robust against the import
    burst at start-up and the stop sequence, which last less than the steady part."""
    if len(samples) < 3:
        return None
    t, c = np.array([s[0] for s in samples]), np.array([s[1] for s in samples])
    return float(np.median(np.diff(c) / np.diff(t)) * 100)


def per_role(stats: dict[int, dict], role: str) -> tuple[float | None, float | None]:
    rows = [r for r in stats.values() if r["role"] == role]
    cpu = [x for x in (steady_cpu(r["samples"]) for r in rows) if x is not None]
    rss = [max(s[2] for s in r["samples"]) for r in rows if r["samples"]]
    return (float(np.mean(cpu)) if cpu else None,
            float(np.mean(rss)) / 2**20 if rss else None)


def run_one(n: int, rate: float, seconds: float, state_every: int = STATE_EVERY,
            peer_scope: float | None = 0.5) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix=f"fiedler-cap{n}-"))
    cfg = tmp / "ring.yaml"
    cfg.write_text(yaml.safe_dump(ring(n, rate, seconds, state_every, peer_scope)))
    out = tmp / "run.mcap"
    t0 = time.monotonic()
    psutil.cpu_percent(None)
    p = subprocess.Popen([sys.executable, "-m", "fiedler.agent.cli", "run", str(cfg),
                          "--out", str(out), "--no-status", "--no-report"], cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    stop = threading.Event()
    stats: dict[int, dict] = {}
    th = threading.Thread(target=sample, args=(psutil.Process(p.pid), stop, stats), daemon=True)
    th.start()
    try:
        rc = p.wait(seconds + 180)
    except subprocess.TimeoutExpired:
        # Starved past any deadline: Ctrl-C stops the fleet in order; a SIGKILLed `fiedler
        # run` still stops every child (PR_SET_PDEATHSIG). Nothing may outlive the benchmark.
        p.send_signal(signal.SIGINT)
        try:
            rc = p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()
            rc = p.wait()
    machine_cpu = psutil.cpu_percent(None)
    stop.set()
    th.join()
    if not (tmp / "run_report" / "run.json").is_file() or not out.is_file():
        return {"n": n, "processes": 2 * n, "rc": rc, "finished": False,
                "wall_s": round(time.monotonic() - t0, 1), "machine_cpu_pct": machine_cpu,
                "holds": False}
    # Missed ticks from the processes' own final counters (run.json): the mocap's frame
    # numbers run 0..last (it skips numbers when it overruns by > 5 periods) and every agent
    # counts its ticks; a frame an agent never ticked (skipped, or dropped from its 16-frame
    # queue) is a missed tick. The MCAP is checked too, but the recorder can fall behind
    # on its own (it decodes every message of the fleet), which is not the control loop.
    summary = json.loads((tmp / "run_report" / "run.json").read_text())
    final = summary["final_status"]
    span = int(final["mocap"]["frame"]) + 1
    ticks = {rid: int(final.get(f"agent-{rid}", {}).get("counters", {}).get("ticks", 0))
             for rid in range(1, n + 1)}
    missed = {rid: max(0, span - t) / span for rid, t in ticks.items()}
    overflow = sum(int(final.get(f"agent-{rid}", {}).get("counters", {})
                       .get("mocap_overflow", 0)) for rid in range(1, n + 1))
    heard = [final.get(f"agent-{rid}", {}).get("peers_heard") for rid in range(1, n + 1)]
    log = read_log(out)
    dt = 1.0 / rate
    rec_missing = {rid: 1 - len(np.unique(np.rint(r.command.t / dt))) / span
                   for rid, r in log.robots.items()}
    comp = completeness(log)
    agent_cpu, agent_rss = per_role(stats, "agent")
    bridge_cpu, bridge_rss = per_role(stats, "bridge")
    other = {role: per_role(stats, role) for role in ("mocap", "record")}
    return {
        "n": n, "processes": 2 * n, "rc": rc, "wall_s": round(time.monotonic() - t0, 1),
        "frames": span, "expected_frames": round(seconds * rate),
        "missed_max_pct": 100 * max(missed.values()),
        "peers_heard_max": max((h for h in heard if h is not None), default=None),
        "mocap_overflow_total": overflow,
        "recorder_missing_max_pct": 100 * max(rec_missing.values()),
        "log_complete": bool(comp["complete"]), "log_min_fraction": comp["min_fraction"],
        "stock_reader_messages": stock_readable(out),
        "agent_cpu_pct": agent_cpu, "agent_rss_mb": agent_rss,
        "bridge_cpu_pct": bridge_cpu, "bridge_rss_mb": bridge_rss,
        "mocap_cpu_pct": other["mocap"][0], "recorder_cpu_pct": other["record"][0],
        "machine_cpu_pct": machine_cpu,
        "holds": rc == 0 and 100 * max(missed.values()) < 1.0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--robots", type=int, nargs="+", default=[6, 10, 20])
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--state-every", type=int, default=STATE_EVERY,
                    help="agents send states every n-th frame (configs/formation.yaml's)")
    ap.add_argument("--peer-scope", default="0.5",
                    help="runtime.peer_scope_m [m], or 'none' to hear every peer")
    args = ap.parse_args()
    scope = None if args.peer_scope.lower() in ("none", "null") else float(args.peer_scope)
    for n in args.robots:
        r = run_one(n, args.rate, args.seconds, args.state_every, scope)
        print(json.dumps(r), flush=True)


if __name__ == "__main__":
    main()
