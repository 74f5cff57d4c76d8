"""Every speed target of issue 9 in one table: measured value, target, met or not, command.

    .venv/bin/python bench/all.py               # ~5 min on 2 cores: everything once
    .venv/bin/python bench/all.py --curve       # also the capacity curve 6…50 robots (long)
    .venv/bin/python bench/all.py --skip-runtime  # the pure core and the simulator only

CPU-time figures (thread or process CPU) are used where the machine's other load would
otherwise count as our cost; wall time where the target is wall time (latency, start-up,
real-time capacity). Nothing here is asserted by a test.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from core import _fleet_config  # noqa: E402
from fiedler.agent.config import load_config, parse_config  # noqa: E402
from fiedler.agent.core.tick import (  # noqa: E402
    EstimateInput,
    agent_tick,
    initial_agent_state,
)
from fiedler.agent.net.transport import free_tcp_ports  # noqa: E402
from fiedler.agent.params import agent_params  # noqa: E402
from fiedler.agent.sim.simulator import simulate  # noqa: E402

ROWS: list[tuple[str, str, str, str, str]] = []  # target, goal, measured, verdict, command


def row(target: str, goal: str, measured: str, ok: bool | None, command: str) -> None:
    verdict = "—" if ok is None else ("met" if ok else "MISSED")
    ROWS.append((target, goal, measured, verdict, command))
    print(f"  {target}: {measured} ({verdict})", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------- the tick
def tick_us(degree: int, reps: int = 40, batch: int = 200) -> float:
    """Median thread-CPU µs of agent_tick as `fiedler agent` calls it (link-state estimate)."""
    cfg = parse_config(_fleet_config(degree + 1, 0, 0.8, 1.0))
    params = agent_params(cfg, 1)
    state = dataclasses.replace(initial_agent_state(params, 0), released=np.ones(1, bool))
    rng = np.random.default_rng(degree)
    ang, rad = rng.uniform(0, 2 * np.pi, degree), rng.uniform(0.5, 2.0, degree)
    peer_xy = np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
    peer_est = np.zeros((degree, 5))
    ids = np.arange(2, degree + 2)
    own = np.array([0.0, 0.0, 0.3])
    est = EstimateInput(est=np.zeros((1, 5)), lam_hat=np.array([1.0]), advanced=np.ones(1, bool),
                        agree=np.ones(1, bool), health=np.zeros(1, np.int64), settle=False)
    for _ in range(500):
        agent_tick(own, ids, peer_xy, peer_est, params, state, estimate=est)
    samples = []
    for _ in range(reps):
        t0 = time.thread_time()
        for _ in range(batch):
            agent_tick(own, ids, peer_xy, peer_est, params, state, estimate=est)
        samples.append((time.thread_time() - t0) / batch * 1e6)
    return statistics.median(samples)


def bench_tick() -> None:
    us = {d: tick_us(d) for d in (1, 5, 12, 20)}
    cmd = "bench/all.py (tick_us)"
    row("per-agent tick, degree 5, median", "≤ 20 µs", f"{us[5]:.1f} µs", us[5] <= 20.0, cmd)
    flat = us[20] / us[5]
    row("per-agent tick flat to degree 20", "degree 20 ≤ 1.5 × degree 5",
        f"1: {us[1]:.1f}, 12: {us[12]:.1f}, 20: {us[20]:.1f} µs (×{flat:.2f})", flat <= 1.5, cmd)
    from estimators import tick_cost

    parts = [f"N={n}: {tick_cost(n, 'linkstate', 200)[0]:.0f} µs" for n in (6, 25, 100)]
    row("estimator stage + tick (link state, 5 neighbours)", "(was 270/410/3700 µs)",
        ", ".join(parts), None, "bench/estimators.py")


# ------------------------------------------------------------------------- the simulator
def sim_cpu(cfg, **kw) -> float:
    simulate(cfg, n_ticks=3, **kw)  # kernels loaded, caches warm
    t0 = time.process_time()
    simulate(cfg, **kw)
    return time.process_time() - t0


def bench_sim() -> None:
    cfg = load_config(ROOT / "configs" / "formation.yaml").with_overrides(duration_s=60.0)
    cpu = sim_cpu(cfg)
    row("simulate formation 60 s, loop (no logging)", "≥ 500× real time",
        f"{60.0 / cpu:.0f}× ({cpu:.2f} s CPU)", 60.0 / cpu >= 500, "simulate(cfg) in bench/all.py")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "fiedler.agent.cli", "simulate",
                        str(ROOT / "configs" / "formation.yaml"), "--duration", "60",
                        "--no-report", "--out", str(Path(tmp) / "f.mcap")],
                       check=True, capture_output=True, cwd=ROOT)
        wall = time.perf_counter() - t0
    row("fiedler simulate formation 60 s end to end (logging)", "≤ 0.6 s (≥ 100×)",
        f"{wall:.1f} s ({60 / wall:.0f}×)", wall <= 0.6,
        "fiedler simulate configs/formation.yaml --duration 60 --no-report")

    costs = []
    for n in (10, 25, 50, 100, 200, 500, 999):  # robot ids are 1…999 (config validation)
        kind = "linkstate" if n <= 200 else "yang"
        data = _fleet_config(n, 1, 1.0, 1.0)
        if kind == "yang":
            data["estimator"] |= {"kind": "yang", "audit": False}
        c = parse_config(data)
        steps = 200 if n <= 25 else 40 if n <= 100 else 6 if n <= 200 else 3
        every = steps  # true λ2 (analysis) once: it is not the agents' work
        simulate(c, n_ticks=2, fleet_every=every)
        t0 = time.process_time()
        simulate(c, n_ticks=steps, fleet_every=every)
        per_step = (time.process_time() - t0) / steps
        costs.append((n, kind, per_step))
        if n == 100:
            rt = c.dt / per_step
            row("N = 100 random robots (link state)", "≥ 20× real time", f"{rt:.2f}×", rt >= 20,
                "simulate(random grid N=100) in bench/all.py")
    curve = ", ".join(f"{n}{'y' if k == 'yang' else ''}: {1e6 * s / n:.0f}" for n, k, s in costs)
    row("cost per robot per step, N = 10…999 [µs]", "N = 1000 runs",
        curve + " (y: yang, audit off; ids stop at 999)", None, "bench/all.py")


# --------------------------------------------------------------------------- the runtime
def bench_latency() -> None:
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "latency.py"), "--robots", "6",
                          "--seconds", "15", "--json"], capture_output=True, text=True, cwd=ROOT,
                         timeout=300)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    f = res["frame_to_command"]
    row("frame → command, 6 robots, p50", "≤ 1 ms", f"{f['p50_ms']:.2f} ms", f["p50_ms"] <= 1.0,
        "bench/latency.py --robots 6 --seconds 15")
    row("frame → command, 6 robots, p99", "≤ 5 ms", f"{f['p99_ms']:.2f} ms", f["p99_ms"] <= 5.0,
        "bench/latency.py --robots 6 --seconds 15")


def bench_capacity(ns: list[int], seconds: float) -> None:
    from capacity import run_one

    results = []
    for n in ns:
        r = run_one(n, 100.0, seconds)
        results.append(r)
        print(f"  capacity {n}: {json.dumps(r)}", file=sys.stderr, flush=True)
    by_n = {r["n"]: r for r in results if r.get("finished", True)}
    if 20 in by_n:
        r = by_n[20]
        row("20 robots at 100 Hz on 2 cores (20 agents, 20 bridges, mocap, recorder)",
            "< 1 % missed ticks", f"{r['missed_max_pct']:.1f} % missed (rc {r['rc']})",
            bool(r["holds"]), f"bench/capacity.py --robots 20 --seconds {seconds:.0f}")
    if 6 in by_n and 20 in by_n and by_n[6]["agent_cpu_pct"] and by_n[20]["agent_cpu_pct"]:
        # CPU per frame actually ticked: a starved agent ticks fewer frames (missed ticks)
        def per_frame(r: dict) -> float:
            return r["agent_cpu_pct"] * 10.0 / (100.0 * max(1e-3, 1 - r["missed_max_pct"] / 100))

        a6, a20 = per_frame(by_n[6]), per_frame(by_n[20])
        starved = max(by_n[6]["missed_max_pct"], by_n[20]["missed_max_pct"]) > 5.0
        row("per-agent CPU per ticked frame, N = 6 → 20", "flat (≤ 1.3×)",
            f"{a6:.2f} → {a20:.2f} ms (×{a20 / a6:.2f})"
            + (" — agents starved, not a measurement" if starved else ""),
            None if starved else a20 / a6 <= 1.3, "bench/capacity.py --robots 6 20")
    if len(results) > 2:
        curve = ", ".join(f"{r['n']}: {r['missed_max_pct']:.0f} %" if r.get("finished", True)
                          else f"{r['n']}: did not finish" for r in results)
        row("missed ticks against fleet size", "curve to 50", curve, None,
            "bench/capacity.py --robots " + " ".join(map(str, ns)))


def bench_start() -> None:
    """Seconds from `fiedler run` (6 robots) to the first command a bridge receives."""
    import zenoh

    (port,) = free_tcp_ports(1)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    first: dict[str, float] = {}
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        kind = ("cmd" if key.endswith(("/out", "/cmd"))
                else "mocap" if key.endswith("/mocap") else None)
        if kind:
            with lock:
                first.setdefault(kind, time.perf_counter())

    session = zenoh.open(conf)
    sub = session.declare_subscriber("**", on_sample)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "fiedler.agent.cli", "run",
                        str(ROOT / "configs" / "formation.yaml"), "--duration", "3",
                        "--no-status", "--no-report", "--out", str(Path(tmp) / "r.mcap"),
                        "--connect", f"tcp/127.0.0.1:{port}"],
                       capture_output=True, cwd=ROOT, timeout=120)
    sub.undeclare()
    session.close()
    start = first.get("cmd", float("nan")) - t0
    row("fiedler run, 6 robots: command → first command at a bridge", "≤ 5 s",
        f"{start:.1f} s (first mocap frame {first.get('mocap', float('nan')) - t0:.1f} s)",
        start <= 5.0, "fiedler run configs/formation.yaml (bench/all.py bench_start)")


def bench_compile() -> None:
    """First-ever compile of the kernels (empty cache), and the cached load afterwards."""
    code = ("import time; t0 = time.perf_counter(); from fiedler.agent.core import kernels; "
            "kernels.warm(); print(time.perf_counter() - t0)")
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "NUMBA_CACHE_DIR": tmp}
        cold = float(subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                                    text=True, check=True).stdout)
        warm = float(subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                                    text=True, check=True).stdout)
    row("numba, agent kernels: first-ever compile / cached load", "once, before the agents",
        f"{cold:.1f} s / {warm:.2f} s", None, "kernels.warm() with an empty NUMBA_CACHE_DIR")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--curve", action="store_true", help="capacity curve 6…50 robots")
    ap.add_argument("--skip-runtime", action="store_true")
    ap.add_argument("--seconds", type=float, default=12.0, help="capacity run length [s]")
    args = ap.parse_args()
    bench_tick()
    bench_sim()
    bench_compile()
    if not args.skip_runtime:
        bench_latency()
        bench_start()
        bench_capacity([6, 10, 20, 30, 40, 50] if args.curve else [6, 20], args.seconds)
    print(f"\nload average while measuring: {os.getloadavg()[0]:.1f} (2 cores)\n")
    print("| target | goal | measured | verdict | command |")
    print("|---|---|---|---|---|")
    for r in ROWS:
        print("| " + " | ".join(r) + " |")


if __name__ == "__main__":
    main()
