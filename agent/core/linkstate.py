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
