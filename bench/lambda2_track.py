"""Issue 19: what a tracked λ2 costs against the exact solve, per view, by fleet size.

A square grid 0.75 m apart drifts 1 mm and 0.5 mm a tick; each tick its view (with or without
pose noise) goes to `kernels.tracked_lambda2` (the Lambda2Tracker's kernel, certified to
linkstate.LAMBDA2_TOL) and to `kernels.view_lambda2` (the exact solve), each timed alone.
The crossover sets linkstate.TRACK_FROM (docs/decisions.md §39).

    .venv/bin/python bench/lambda2_track.py [--sizes 16 25 36 50 100] [--ticks 300]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from fiedler.agent.core import kernels
from fiedler.agent.core.linkstate import LAMBDA2_TOL, TRACK_ITERS, tracker_state

RHO1, RHO2 = 0.7, 2.3


def one(n: int, noise: float, ticks: int) -> tuple[float, float, int]:
    """(tracked µs, exact µs, exact solves of the tracker) per view, mean over `ticks`."""
    rng = np.random.default_rng(0)
    side = int(np.ceil(np.sqrt(n)))
    pos = np.array([[0.75 * i, 0.75 * j] for i in range(side) for j in range(side)], float)[:n]
    state = tracker_state(1, n)
    include = np.ones((1, n), dtype=bool)
    tracked = exact = 0.0
    solves = 0
    for t in range(ticks):
        xy = (pos + np.array([0.001 * t, 0.0005 * t]))[None] + rng.normal(0.0, noise, (1, n, 2))
        t0 = time.perf_counter()
        kernels.tracked_lambda2(xy, include, RHO1, RHO2, LAMBDA2_TOL, TRACK_ITERS, state)
        t1 = time.perf_counter()
        kernels.view_lambda2(xy, include, RHO1, RHO2)
        t2 = time.perf_counter()
        tracked += t1 - t0
        exact += t2 - t1
        solves += int(state[4][0])
    return tracked / ticks * 1e6, exact / ticks * 1e6, solves


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[16, 25, 36, 50, 100])
    ap.add_argument("--ticks", type=int, default=300)
    args = ap.parse_args()
    kernels.warm(tracked=True)
    print("| robots | pose noise | tracked [µs] | exact [µs] | exact solves of the tracker |")
    print("|---|---|---|---|---|")
    for n in args.sizes:
        for noise in (0.0, 0.002):
            tr, ex, solves = one(n, noise, args.ticks)
            print(f"| {n} | {noise * 1000:g} mm | {tr:.1f} | {ex:.1f} | {solves} of {args.ticks} |")


if __name__ == "__main__":
    main()
