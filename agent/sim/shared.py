"""λ2 of many link-state views with one eigen-solve per distinct view (issue 19).

In one process the simulator holds every agent's view; agents whose fresh views hold the same
graph (the same included entries at the same positions) have the same λ2 (II.1–II.2), bit for
bit, since `kernels.view_lambda2` reads nothing else of a view. So each distinct graph is solved
once, and a graph equal to one of the previous call's is not solved again: robots held before
their release, or at rest after it, cost no solve. What each agent gets is what its own
`kernels.view_lambda2` call would return (tests/test_sim_scale.py); `fiedler agent` solves its
one view itself, as before.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from fiedler.agent.core import kernels

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


SHARE_FROM = 16  # robots: below, every view is solved (~10 µs at 6) rather than compared


class SharedLambda2:
    """λ2 of views (B, N, 2) with include masks (B, N), solving each distinct graph once.

    The memo keeps the graphs of the previous call only: a moving fleet makes new graphs every
    tick, and a memory bounded by one tick's views suffices for the still ones.
    """

    def __init__(self, rho1: float, rho2: float) -> None:
        self.rho1, self.rho2 = float(rho1), float(rho2)
        self.memo: dict[bytes, float] = {}
        self.asked = 0  # views asked for, over all calls
        self.solved = 0  # eigen-solves made

    def __call__(self, xy: FloatArray, include: BoolArray) -> FloatArray:
        """(B,) λ2 of each view's included nodes, as kernels.view_lambda2(xy, include)."""
        include = np.ascontiguousarray(include, dtype=np.bool_)
        # Left-out entries are zeroed so that what they held cannot tell two equal graphs apart.
        graph = np.where(include[..., None], xy, 0.0)
        n_b = graph.shape[0]
        keys = [graph[b].tobytes() + include[b].tobytes() for b in range(n_b)]
        out = np.empty(n_b)
        todo: dict[bytes, list[int]] = {}
        for b, key in enumerate(keys):
            known = self.memo.get(key)
            if known is None:
                todo.setdefault(key, []).append(b)
            else:
                out[b] = known
        if todo:
            first = [rows[0] for rows in todo.values()]
            lam = kernels.view_lambda2(graph[first], include[first], self.rho1, self.rho2)
            for rows, value in zip(todo.values(), lam, strict=True):
                out[rows] = value
        self.asked += n_b
        self.solved += len(todo)
        self.memo = {key: float(out[b]) for b, key in enumerate(keys)}
        return out


def linkstate_estimate(solve: SharedLambda2, xy: FloatArray, stamp: npt.NDArray[np.int64],
                       frame: int, max_age: int, released: BoolArray, split: float,
                       bit_incomplete: int, bit_disconnected: int,
                       extra_xy: FloatArray | None = None,
                       ) -> tuple[FloatArray, BoolArray, npt.NDArray[np.int64], float]:
    """kernels.linkstate_estimate (the link-state stage of B agents) with shared solves.

    extra_xy (N, 2): one more graph of every node solved in the same batch (the simulator's
    true λ2 of the fleet, often equal to the agents' graphs); its λ2 is returned last (NaN
    without it). Under SHARE_FROM robots every view is solved by the stage's own kernel.
    """
    n_b, n = stamp.shape
    if n < SHARE_FROM:  # a small view costs less to solve than to compare
        lam, complete, health = kernels.linkstate_estimate(
            xy, stamp, frame, max_age, solve.rho1, solve.rho2,
            np.ascontiguousarray(released, dtype=np.bool_), split, bit_incomplete,
            bit_disconnected)
        lam_extra = float("nan")
        if extra_xy is not None:
            lam_extra = float(kernels.view_lambda2(
                np.ascontiguousarray(extra_xy)[None], np.ones((1, n), dtype=np.bool_),
                solve.rho1, solve.rho2)[0])
        solve.asked += n_b + (extra_xy is not None)
        solve.solved += n_b + (extra_xy is not None)
        return lam, complete, health, lam_extra
    include = (stamp != -1) & (frame - stamp <= max_age)
    complete = include.all(axis=1)
    if extra_xy is not None:
        xy = np.concatenate([xy, extra_xy[None]])
        include = np.concatenate([include, np.ones((1, include.shape[1]), dtype=np.bool_)])
    lam = solve(xy, include)
    lam_extra = float(lam[-1]) if extra_xy is not None else float("nan")
    lam = lam[:n_b]
    health = (np.where(~complete & ~released, bit_incomplete, 0)
              | np.where(lam <= split, bit_disconnected, 0)).astype(np.int64)
    return lam, complete, health, lam_extra
