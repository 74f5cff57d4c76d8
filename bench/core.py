"""Benchmarks of the pure core: per-agent tick latency and reference-simulator speed.

    .venv/bin/python bench/core.py            # full run (~2 min), prints a markdown table
    .venv/bin/python bench/core.py --quick    # fewer repetitions

Targets (issue 2): per-agent tick at degree 5 ≤ 50 µs median; formation experiment (6 robots,
60 s) ≥ 200× real time; N = 100 random robots ≥ 5× real time. Wall-clock figures depend on the
machine and its load: run on a quiet machine; nothing here is asserted by a test.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import numpy as np
from fiedler.agent.config import load_config, parse_config
from fiedler.agent.core.tick import agent_tick, initial_agent_state
from fiedler.agent.params import agent_params
from fiedler.agent.sim.simulator import simulate


def _fleet_config(n: int, seed: int, spacing: float, duration: float) -> dict:
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    robots = []
    for i in range(n):
        gx, gy = i % side, i // side
        x, y = (gx * spacing + rng.uniform(-0.1, 0.1), gy * spacing + rng.uniform(-0.1, 0.1))
        robots.append(
            {
                "id": i + 1,
                "start": {"x": x, "y": y, "theta_deg": float(rng.uniform(-180, 180))},
                "goal": [x + rng.uniform(-0.5, 0.5), y + rng.uniform(-0.5, 0.5)],
            }
        )
    return {
        "name": f"random{n}",
        "robots": robots,
        "duration_s": duration,
        # λ2 of a sparse geometric graph is far below N: bound it by the degree instead of N.
        "estimator": {"lambda2_max": 6.5, "lambda_max": 12.0, "substeps": 2},
        "release": {"hold_s": 0.0},
        "seed": seed,
    }


def bench_tick(degree: int, reps: int) -> list[float]:
    """Median-ready samples [µs] of one agent_tick with `degree` neighbours (released)."""
    n = degree + 1
    cfg = parse_config(_fleet_config(n, 0, 0.8, 1.0))
    params = agent_params(cfg, 1)
    state = dataclasses.replace(initial_agent_state(params, 0), released=np.ones(1, bool))
    rng = np.random.default_rng(degree)
    ang = rng.uniform(0, 2 * np.pi, degree)
    rad = rng.uniform(0.5, 2.0, degree)
    peer_xy = np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
    peer_est = rng.uniform(-1, 1, (degree, 5))
    ids = np.arange(2, degree + 2)
    own = np.array([0.0, 0.0, 0.3])
    for _ in range(200):
        agent_tick(own, ids, peer_xy, peer_est, params, state)
    samples = []
    batch = 50
    for _ in range(reps):
        # Thread CPU time: on a shared 2-core machine wall time also counts waiting for a core.
        t0 = time.thread_time()
        for _ in range(batch):
            agent_tick(own, ids, peer_xy, peer_est, params, state)
        samples.append((time.thread_time() - t0) / batch * 1e6)
    return samples


def bench_sim(cfg_dict_or_path: dict | str, *, fleet_every: int = 1) -> tuple[float, float]:
    cfg = (
        load_config(cfg_dict_or_path)
        if isinstance(cfg_dict_or_path, str)
        else parse_config(cfg_dict_or_path)
    )
    t0 = time.perf_counter()
    simulate(cfg, fleet_every=fleet_every)
    wall = time.perf_counter() - t0
    return cfg.duration_s, wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    reps = 20 if args.quick else 60

    print("## Per-agent tick (agent_tick, released robot, B = 1; thread CPU time)\n")
    print("| degree | median [µs] | p90 [µs] |")
    print("|---:|---:|---:|")
    for degree in (1, 3, 5, 8, 12, 20):
        s = sorted(bench_tick(degree, reps))
        print(f"| {degree} | {statistics.median(s):.1f} | {s[int(0.9 * len(s)) - 1]:.1f} |")

    print("\n## Reference simulator (batched engine, no logging)\n")
    print("| experiment | robots | simulated [s] | wall [s] | × real time |")
    print("|---|---:|---:|---:|---:|")
    sim_s, wall = bench_sim("configs/formation.yaml")
    print(f"| configs/formation.yaml | 6 | {sim_s:.0f} | {wall:.2f} | {sim_s / wall:.0f} |")
    for n in (10, 25, 50, 100):
        duration = 10.0 if n >= 50 else 20.0
        sim_s, wall = bench_sim(_fleet_config(n, 1, 1.0, duration), fleet_every=10)
        print(
            f"| random grid, λ2 every 10 ticks | {n} | {sim_s:.0f} | {wall:.2f} "
            f"| {sim_s / wall:.1f} |"
        )


if __name__ == "__main__":
    main()
