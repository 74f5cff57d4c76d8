"""Issue 19's speed figures of `fiedler simulate`, measured in one run.

1. End to end: `fiedler simulate configs/formation.yaml --duration 60 --no-report` (a fresh
   process: imports, kernels, simulation, log, summary) against the straightforward numpy
   loop of the same experiment (bench/numpy_loop.py, its loop alone), as a ratio (target ≥ 3).
2. The simulation loop alone (agent.sim.simulator.simulate, no log) in × real time (≥ 500).
3. Grids of formation.yaml's robots (agent.sim.scenarios.formation_grid: 0.75 m apart, goals
   0.3 m away), e.g. `--grid 10x10` (100 robots, target ≥ 20× real time over 30 s) and
   `--grid 27x37` (999 robots, the most a config holds: ids run 1–999): × real time, how
   many robots were released, min λ2, d_min, and how many exact λ2 solves the tracker made.
   `--grid-cli` runs the grid through `fiedler simulate` (a temporary YAML, with its log).

    .venv/bin/python bench/sim_speed.py [--duration 60] [--grid 10x10 --grid-duration 30]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from fiedler.agent.config import load_config, parse_config
from fiedler.agent.core import linkstate
from fiedler.agent.sim import kernels
from fiedler.agent.sim import simulator as sim
from fiedler.agent.sim.scenarios import formation_grid

ROOT = Path(__file__).resolve().parents[1]
FORMATION = ROOT / "configs" / "formation.yaml"
FIEDLER = Path(sys.executable).with_name("fiedler")
sys.path.insert(0, str(ROOT / "bench"))
import numpy_loop  # noqa: E402


def end_to_end(duration: float) -> float:
    """Wall seconds of the `fiedler simulate ... --no-report` command, from its start."""
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run([str(FIEDLER), "simulate", str(FORMATION), "--duration", f"{duration:g}",
                        "--no-report", "-q", "-o", str(Path(tmp) / "f.mcap")], check=True,
                       stdout=subprocess.DEVNULL)
        return time.perf_counter() - t0


def grid(shape: str, duration: float, ticks: int | None, cli: bool, fleet_every: int) -> None:
    rows, cols = (int(k) for k in shape.split("x"))
    data = formation_grid(yaml.safe_load(FORMATION.read_text()), rows, cols, duration=duration)
    cfg = parse_config(data)
    n, steps = len(cfg.robots), cfg.n_ticks if ticks is None else ticks
    if cli:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "grid.yaml"
            path.write_text(yaml.safe_dump(data))
            t0 = time.perf_counter()
            done = subprocess.run([str(FIEDLER), "simulate", str(path), "--no-report", "-o",
                                   str(Path(tmp) / "g.mcap")], capture_output=True, text=True)
            wall = time.perf_counter() - t0
        print(f"{n} robots, fiedler simulate {duration:g} s: {wall:.1f} s wall, "
              f"{duration / wall:.2f}x real time, exit {done.returncode}")
        print("\n".join(ln for ln in done.stderr.splitlines()
                        if "λ2" in ln or "closest" in ln or "verdict" in ln))
        return
    sim.warm_blocks(cfg, tracked=n >= linkstate.TRACK_FROM)  # compiled before the clock starts
    shared = {}
    start = sim._Agents.start

    def keep(*args, **kw):  # the run's λ2 tracker, for its counts
        agents = start(*args, **kw)
        shared["solver"] = agents.tracker
        return agents

    sim._Agents.start = keep
    t0 = time.perf_counter()
    res = sim.simulate(cfg, n_ticks=steps, fleet_every=fleet_every)
    wall = time.perf_counter() - t0
    sim._Agents.start = start
    solver = shared["solver"]
    sim_s = steps * cfg.dt
    print(f"{n} robots, {sim_s:g} s simulated (no log) in {wall:.1f} s: "
          f"{sim_s / wall:.3g}x real time; released {int(res.released[-1].sum())}/{n}; "
          f"min λ2 {np.nanmin(res.lambda2):.3f}; d_min {np.nanmin(res.d_min):.3f} m (r = "
          f"{cfg.control.r:g}); "
          + (f"exact λ2 solves {solver.solves:,} of {solver.asked:,} views" if solver else
             "every view solved exactly"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--grid", action="append", default=[], metavar="ROWSxCOLS",
                    help="also a grid, e.g. 10x10 or 27x37 (999 robots: ids stop at 999)")
    ap.add_argument("--grid-duration", type=float, default=30.0)
    ap.add_argument("--grid-ticks", type=int, default=None, help="stop the grids early")
    ap.add_argument("--grid-cli", action="store_true")
    ap.add_argument("--fleet-every", type=int, default=1,
                    help="the grids' true λ2 and d_min every that many ticks")
    ap.add_argument("--skip-formation", action="store_true", help="only the grids")
    ap.add_argument("--lambda2-tol", type=float, default=None,
                    help="the tracked λ2's certified tolerance (default linkstate.LAMBDA2_TOL)")
    args = ap.parse_args()
    if args.lambda2_tol is not None:
        linkstate.LAMBDA2_TOL = args.lambda2_tol
    kernels.warm(tracked=True)
    if args.skip_formation:
        for shape in args.grid:
            grid(shape, args.grid_duration, args.grid_ticks, args.grid_cli, args.fleet_every)
        return
    cfg = load_config(FORMATION).with_overrides(duration_s=args.duration)
    loop = numpy_loop.run(cfg).seconds
    e2e = end_to_end(args.duration)
    sim.warm_blocks(cfg)  # numba's cache loaded, as it is once per process
    runs = []
    for _ in range(3):
        t0 = time.perf_counter()
        sim.simulate(cfg)
        runs.append(time.perf_counter() - t0)
    alone = min(runs)
    print(f"formation, {args.duration:g} s (measured while other work may run):")
    print(f"  fiedler simulate --no-report, end to end  {e2e:6.2f} s")
    print(f"  numpy loop (bench/numpy_loop.py)          {loop:6.2f} s")
    print(f"  ratio numpy loop / simulate               {loop / e2e:6.2f}  (target >= 3)")
    print(f"  simulation loop alone, no log             {alone:6.2f} s = "
          f"{args.duration / alone:.0f}x real time (target >= 500; best of "
          f"{', '.join(f'{r:.3f}' for r in runs)} s)")
    for shape in args.grid:
        grid(shape, args.grid_duration, args.grid_ticks, args.grid_cli, args.fleet_every)


if __name__ == "__main__":
    main()
