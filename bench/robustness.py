"""The robustness grid of issue 7: every estimator kind under delay × loss × pose noise.

    .venv/bin/python bench/robustness.py [--kind linkstate|yang] [--quick] [--jobs 2]

Scenarios: formation, dragged, 20 random six-robot formations (10 feasible, 10 infeasible;
agent.scenarios.random_case) and a 5 × 5 grid (N = 25); network: sim.delay_ticks ∈ {0, 1, 2,
3, 5} × loss_probability ∈ {0, 0.2, 0.3} × pose_noise_m ∈ {0, 0.002, 0.01}. A run passes when
every robot is released, the true λ2 stays > 0, d_min > r and feasible goals end within 5 cm.
Prints one row per network cell and writes every run to bench/results/robustness-<kind>.json.
--quick: 4 random seeds and no N = 25 (--grid25: with it). --only formation,dragged: those
scenarios; --cells 5:0.3:0.002,...: those network cells; --duration S: every run that long;
--rows: print every run as well. Kind yang runs with state_every 1 (decisions §23).
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from fiedler.agent.config import load_config, parse_config
from fiedler.agent.core.rounds import ROUND_KINDS
from fiedler.agent.sim.scenarios import grid_case, random_case
from fiedler.agent.sim.simulator import simulate

ROOT = Path(__file__).resolve().parents[1]
DELAYS = (0, 1, 2, 3, 5)
LOSSES = (0.0, 0.2, 0.3)
NOISES = (0.0, 0.002, 0.01)


def scenarios(quick: bool, duration: float | None, grid25: bool = False
              ) -> list[tuple[str, dict, bool]]:
    out = []
    for name, feasible in (("formation", True), ("dragged", False)):
        data = load_config(ROOT / "configs" / f"{name}.yaml").model_dump()
        data["duration_s"] = duration or 40.0
        out.append((name, data, feasible))
    seeds = [(0, True), (1, True), (10, False), (11, False)] if quick else \
        [(s, True) for s in range(10)] + [(s, False) for s in range(10, 20)]
    for seed, feasible in seeds:
        out.append((f"random-{seed}", random_case(seed, feasible), feasible))
    if not quick or grid25:
        out.append(("grid25", grid_case(5, 5, duration=30.0), False))
    if duration is not None:
        for _, data, _ in out:
            data["duration_s"] = duration
    return out


def run_one(job: tuple[str, dict, bool, str, int, float, float]) -> dict:
    name, data, feasible, kind, delay, loss, noise = job
    data = json.loads(json.dumps(data))
    data.setdefault("estimator", {})["kind"] = kind
    if kind in ROUND_KINDS:
        data["state_every"] = 1  # the Yang rounds need every tick's states (decisions §23)
    data.setdefault("sim", {}).update(delay_ticks=delay, loss_probability=loss,
                                      pose_noise_m=noise)
    cfg = parse_config(data)
    t0 = time.perf_counter()
    res = simulate(cfg)
    wall = time.perf_counter() - t0
    rel_any = res.released.any(0)
    release = np.where(rel_any, res.released.argmax(0) * cfg.dt, np.inf)
    released_all = bool(res.released[-1].all())
    err = np.abs(res.lambda2_hat - res.lambda2[:, None]) / res.lambda2[:, None]
    p95 = float(np.nanpercentile(err[res.released], 95)) if res.released.any() else float("nan")
    errors = res.formation_errors()
    ok = bool(res.released[-1].all() and res.lambda2.min() > 0.0
              and res.d_min.min() > cfg.control.r
              and (not feasible or max(errors.values()) < 0.05))
    return {"scenario": name, "kind": kind, "delay_ticks": delay, "loss": loss, "noise_m": noise,
            "ok": ok, "release_min_s": float(release.min()), "release_max_s": float(release.max()),
            "released_all": released_all,
            "lambda2_min": float(res.lambda2.min()),
            "d_min": float(res.d_min.min()), "p95_rel_error": p95,
            "formation_error_max": max(errors.values()) if errors else 0.0, "wall_s": wall}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--kind", default="linkstate", choices=("linkstate", "yang", "power"))
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--only", default="", help="comma-separated scenario names")
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--rows", action="store_true")
    ap.add_argument("--grid25", action="store_true", help="with --quick: N = 25 as well")
    ap.add_argument("--cells", default="", help="delay:loss:noise,... (default: all 45)")
    args = ap.parse_args()
    only = set(filter(None, args.only.split(",")))
    chosen = [sc for sc in scenarios(args.quick, args.duration, args.grid25)
              if not only or sc[0] in only]
    cells = [tuple(float(v) for v in c.split(":")) for c in args.cells.split(",") if c] or \
        list(itertools.product(DELAYS, LOSSES, NOISES))
    jobs = [(n, d, f, args.kind, int(dl), lo, no) for (n, d, f), (dl, lo, no) in
            itertools.product(chosen, cells)]
    jobs.sort(key=lambda j: j[0] == "grid25")  # the long N = 25 runs last
    t0 = time.perf_counter()
    tag = f"{args.kind}{'-quick' if args.quick else ''}{'-' + args.only if only else ''}"
    out = ROOT / "bench" / "results" / f"robustness-{tag}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    results = []
    with ProcessPoolExecutor(args.jobs) as pool:
        for res in pool.map(run_one, jobs, chunksize=1):  # in order, each written as it ends
            results.append(res)
            out.write_text(json.dumps(results, indent=1) + "\n")
    print(f"{len(results)} runs of kind {args.kind} in {time.perf_counter() - t0:.0f} s -> {out}")
    if args.rows:
        print("| scenario | delay | loss | noise [m] | release [s] | min λ2 | d_min [m] | "
              "max error [m] | p95 | pass |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for r in results:
            print(f"| {r['scenario']} | {r['delay_ticks']} | {r['loss']} | {r['noise_m']} | "
                  f"{r['release_min_s']:.2f}–{r['release_max_s']:.2f} | {r['lambda2_min']:.3f} | "
                  f"{r['d_min']:.3f} | {r['formation_error_max']:.3f} | "
                  f"{r['p95_rel_error']:.3f} | {r['ok']} |")
    print("| delay | loss | noise [m] | pass | worst release [s] | median p95 | max p95 |")
    print("|---|---|---|---|---|---|---|")
    for dl, lo, no in cells:
        cell = [r for r in results if (r["delay_ticks"], r["loss"], r["noise_m"]) == (dl, lo, no)]
        if not cell:
            continue
        p95 = [r["p95_rel_error"] for r in cell]
        print(f"| {dl} | {lo} | {no} | {sum(r['ok'] for r in cell)}/{len(cell)} | "
              f"{max(r['release_max_s'] for r in cell):.2f} | {np.nanmedian(p95):.3f} | "
              f"{np.nanmax(p95):.3f} |")
    allp = [r["p95_rel_error"] for r in results]
    print(f"all: {sum(r['ok'] for r in results)}/{len(results)} pass; median of p95 "
          f"{np.nanmedian(allp):.3f}, max {np.nanmax(allp):.3f}")


if __name__ == "__main__":
    main()
