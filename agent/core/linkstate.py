"""Link-state connectivity: every agent floods the freshest position it knows of every robot.

Each agent keeps a view: for every robot of the fleet (config order) the freshest position
it has heard of and its stamp, the mocap frame at which that robot measured it (−1: never
heard of). With its state an agent sends its whole view; a receiver keeps, robot by robot,
the entry with the newer stamp. After about diameter-many exchanges every agent holds the
graph, and it computes λ2 of the bump-weighted Laplacian (II.1–II.2) itself, exactly. Delay
and loss only make entries older; entries older than the age limit leave the graph. No
gains, nothing to destabilise, no message through a central node (docs/runtime-facts.md §2).

Everything is batched over agents (leading axis B) like the tick; pure, no I/O, no clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from fiedler.agent.core import kernels
from fiedler.agent.core.spectrum import TRACK_BLOCK

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

UNKNOWN = -1  # stamp of a robot never heard of


@dataclass(frozen=True, slots=True)
class LinkView:
    """B agents' views of N robots: xy (B, N, 2) [m], stamp (B, N) mocap frames."""

    xy: FloatArray
    stamp: IntArray


def empty_views(n_agents: int, n_robots: int) -> LinkView:
    """Views that know nobody (stamps UNKNOWN)."""
    return LinkView(np.zeros((n_agents, n_robots, 2)), np.full((n_agents, n_robots), UNKNOWN))


def merge_views(view: LinkView, xy: FloatArray, stamp: IntArray) -> LinkView:
    """Robot by robot, keep the entry with the newer stamp (ties keep the view's own).

    xy (B, N, 2) and stamp (B, N) are what arrived (one message per agent, already aligned to
    the fleet's robot order; UNKNOWN where the message said nothing of a robot).
    """
    newer = stamp > view.stamp
    return LinkView(np.where(newer[..., None], xy, view.xy), np.where(newer, stamp, view.stamp))


def with_own_pose(view: LinkView, own_index: npt.ArrayLike, own_xy: FloatArray,
                  frame: int) -> LinkView:
    """Each agent b writes its own measured position at index own_index[b], stamped `frame`."""
    idx = np.asarray(own_index, dtype=np.intp)
    rows = np.arange(idx.shape[0])
    xy = view.xy.copy()
    stamp = view.stamp.copy()
    xy[rows, idx] = own_xy
    stamp[rows, idx] = frame
    return LinkView(xy, stamp)


def fresh_entries(view: LinkView, frame: int, max_age_frames: int) -> BoolArray:
    """(B, N): entries known and at most max_age_frames older than `frame`."""
    return (view.stamp != UNKNOWN) & (frame - view.stamp <= max_age_frames)


def view_lambda2(xy: FloatArray, include: BoolArray, rho1: float, rho2: float) -> FloatArray:
    """λ2 of the bump-weighted Laplacian (II.1–II.2) of each agent's included nodes, (B,).

    The Laplacian of the included nodes alone (left-out nodes have no edges), reduced to
    tridiagonal form and bisected for its second eigenvalue, in one compiled loop
    (kernels.view_lambda2); it equals numpy's eigvalsh to ~1e-15·N (tests/test_kernels.py).
    Fewer than two included nodes: λ2 = 0 (no graph to speak of).
    """
    return kernels.view_lambda2(
        np.ascontiguousarray(xy, dtype=np.float64), np.ascontiguousarray(include, dtype=np.bool_),
        float(rho1), float(rho2),
    )


TRACK_FROM = 32  # robots: below, an exact solve costs less than tracking (decisions §39)
LAMBDA2_TOL = 1e-6  # relative error a tracked λ2 may have, certified (docs/decisions.md §39)
TRACK_ITERS = 6  # LOBPCG steps a tracked view may take in a tick before the full solve
REF_WEIGHTS_MAX = 1 << 24  # entries (128 MiB) a tracker may keep its references' weights in
GRAPH_KEPT_MAX = 1 << 23  # B·N² at most for the last call's graph too (~3 floats per entry)


def tracker_state(n_views: int, n_robots: int, keep_weights: bool = True,
                  keep_graph: bool = True) -> tuple:
    """Fresh tracked_lambda2 state for B views of N robots (no reference yet). keep_weights:
    the references' pair weights (B, N, N); keep_graph (needs keep_weights): the last call's
    weights and edge list too (about 3 × B·N² floats more)."""
    b, n = n_views, n_robots
    keep_graph = keep_graph and keep_weights
    full = (b, n) if keep_graph else (1, 1)
    cap = max(n * (n - 1) // 2, 1) if keep_graph else 1
    return (np.zeros((b, TRACK_BLOCK, n)), np.zeros((b, n, 2)),
            np.zeros((b, n), dtype=np.bool_), np.full((b, 2), -1.0), np.zeros(b, dtype=np.bool_),
            np.zeros((b, n, n) if keep_weights else (1, 1, 1)),
            np.zeros((*full, 2)), np.zeros((*full, full[1])), np.zeros((full[0], 2, full[1])),
            np.zeros((full[0], 2, cap), dtype=np.int64), np.zeros((full[0], cap)),
            np.full((*full, full[1]), -1, dtype=np.int32),
            np.full((full[0], 2), -1, dtype=np.int64), np.zeros(full[0]))


class Lambda2Tracker:
    """λ2 of B views of N robots, tracked from call to call (kernels.tracked_lambda2).

    Each call returns, for every view, a value within LAMBDA2_TOL·λ2 of the exact λ2 of its
    included nodes, never below it by more than rounding: the last call's Ritz vectors are
    refined on the sparse Laplacian until a Temple or Lehmann bound certifies them, or the view
    is solved exactly. The state is the last vectors and the graph of each view's last exact
    solve; views are independent, so row b of a batch gets the bits a tracker of its own would.
    """

    def __init__(self, n_views: int, n_robots: int, rho1: float, rho2: float) -> None:
        self.rho1, self.rho2 = float(rho1), float(rho2)
        # the reference's pair weights, where they fit (a third of a tracked view's work), and
        # the last call's graph, where it fits too (between deliveries only the own entry moves)
        entries = n_views * n_robots * n_robots
        self.state = tracker_state(n_views, n_robots, entries <= REF_WEIGHTS_MAX,
                                           entries <= GRAPH_KEPT_MAX)
        self.vec, self.ref_xy, self.ref_include, self.ref_lam, self.solved, self.ref_w = (
            self.state[:6])
        self.asked = 0  # views asked for, over all calls
        self.solves = 0  # exact solves made

    def __call__(self, xy: FloatArray, include: BoolArray) -> FloatArray:
        """(B,) λ2 of each view's included nodes, as view_lambda2 within LAMBDA2_TOL."""
        lam = kernels.tracked_lambda2(
            np.ascontiguousarray(xy, dtype=np.float64),
            np.ascontiguousarray(include, dtype=np.bool_), self.rho1, self.rho2, LAMBDA2_TOL,
            TRACK_ITERS, self.state)
        self.asked += lam.shape[0]
        self.solves += int(self.solved.sum())
        return lam


def stage_estimate(tracker: Lambda2Tracker | None, view: LinkView, frame: int, max_age: int,
                   rho1: float, rho2: float, released: BoolArray, split: float,
                   bit_incomplete: int, bit_disconnected: int
                   ) -> tuple[FloatArray, BoolArray, IntArray]:
    """The link-state stage of B agents: λ2 of each fresh view, whether it is complete, and the
    health bits (incomplete before the first release, disconnected when λ2 ≤ split). Without a
    tracker, kernels.linkstate_estimate solves each view exactly; with one, λ2 is tracked."""
    released = np.ascontiguousarray(released, dtype=np.bool_)
    if tracker is None:
        return kernels.linkstate_estimate(view.xy, view.stamp, frame, max_age, rho1, rho2,
                                          released, split, bit_incomplete, bit_disconnected)
    include = fresh_entries(view, frame, max_age)
    complete = include.all(axis=1)
    lam = tracker(view.xy, include)
    health = (np.where(~complete & ~np.asarray(released, dtype=bool), bit_incomplete, 0)
              | np.where(lam <= split, bit_disconnected, 0)).astype(np.int64)
    return lam, complete, health
