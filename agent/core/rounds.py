"""Numbered rounds for the Yang et al. estimator (an α-synchronizer, docs/runtime-facts.md §2).

An agent that has done r rounds holds s(r) and the position x(r) it measured when it finished
round r; it sends (r, x(r), s(r)) and (r − 1, x(r − 1), s(r − 1)) after every tick. Round r + 1
uses the round-r states and positions of the neighbours at round r, {j : ‖x_i(r) − x_j(r)‖ < ρ2}:
both ends of an edge then use the same ψ(d_ij), the PI consensus keeps its sums, and the
iteration is the synchronous one whatever the wire delay. Delay only stretches wall time.

Which peers a round waits for (docs/decisions.md, "Estimator rounds"):
- candidates: live peers last seen within ρ2 + candidate_margin_m of x_i(r), and live peers
  not heard of yet;
- a candidate whose round-r data is here is used (a neighbour if within ρ2 at round r);
- a candidate already two or more rounds ahead without round-r data went on without us,
  which it does only for a peer it did not count as a neighbour: it is not one this round;
- a candidate whose messages are dropped as out of reach (`saw`) is not waited for: its
  round never arrives, and it is farther than ρ2;
- any other candidate is waited for, at most `timeout_ticks` ticks; then the round goes on
  without it and is marked late (the estimate is flagged stale until rounds are on time).

Pure and deterministic: no clock (time is counted in ticks), no I/O. The simulator and the
agent process use this same class.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

HISTORY = 8  # rounds kept per peer
ROUND_KINDS = frozenset({"yang", "power"})  # estimator.kind values that run in these rounds
_NO_STATE = (math.nan,) * 5


@dataclass(frozen=True, slots=True)
class RoundData:
    """One peer's round: the position it measured when it finished the round, and s(r)."""

    x: float
    y: float
    est: tuple[float, float, float, float, float]


@dataclass(frozen=True, slots=True)
class RoundInputs:
    """What round r + 1 needs: peers (id order) with their round-r positions and states."""

    ids: list[int]
    xy: FloatArray  # (m, 2)
    est: FloatArray  # (m, 5)
    late: list[int]  # candidates given up on (timeout)
    prev_est: FloatArray  # (m, 5) their round r − 1 states, NaN where not kept


@dataclass
class RoundBook:
    """What one agent has heard of its peers' rounds, and how long it has waited."""

    rounds: dict[int, dict[int, RoundData]] = field(default_factory=dict)
    newest: dict[int, int] = field(default_factory=dict)
    seen: dict[int, tuple[float, float]] = field(default_factory=dict)  # peers out of reach
    waited: int = 0  # ticks spent waiting for the current round

    def add(self, peer: int, r: int, data: RoundData) -> None:
        """Keep peer's round r (the last HISTORY rounds only)."""
        self.seen.pop(peer, None)
        book = self.rounds.setdefault(peer, {})
        book[r] = data
        if r > self.newest.get(peer, -1):
            self.newest[peer] = r
        if len(book) > HISTORY:
            for old in sorted(book)[: len(book) - HISTORY]:
                del book[old]

    def forget(self, peer: int) -> None:
        self.rounds.pop(peer, None)
        self.newest.pop(peer, None)
        self.seen.pop(peer, None)

    def saw(self, peer: int, x: float, y: float) -> None:
        """A peer heard of but out of reach (its rounds are not kept): where it was."""
        self.seen[peer] = (x, y)

    def last_xy(self, peer: int) -> tuple[float, float] | None:
        r = self.newest.get(peer)
        if r is None or peer in self.seen:
            return self.seen.get(peer)
        d = self.rounds[peer][r]
        return d.x, d.y

    def inputs(
        self,
        r: int,
        own_xy: tuple[float, float],
        alive: set[int] | frozenset[int],
        reach: float,
        timeout_ticks: int,
    ) -> RoundInputs | None:
        """Inputs of round r + 1, or None to wait another tick (counted in `waited`).

        reach = ρ2 + candidate margin [m]; alive: peers whose liveliness is known.
        """
        ids: list[int] = []
        rows: list[RoundData] = []
        prev: list[tuple[float, ...]] = []
        missing: list[int] = []
        for peer in sorted(alive):
            last = self.last_xy(peer)
            if last is None:  # alive, place unknown: it may be a neighbour, wait for it
                missing.append(peer)
                continue
            if np.hypot(last[0] - own_xy[0], last[1] - own_xy[1]) >= reach:
                continue
            book = self.rounds.get(peer, {})
            data = book.get(r)
            if data is not None:
                ids.append(peer)
                rows.append(data)
                before = book.get(r - 1)
                prev.append(before.est if before is not None else _NO_STATE)
            elif peer in self.seen:
                # Its messages are dropped as out of reach (their sender ≥ reach from us now),
                # so its round will never be kept; and ≥ reach apart now is > ρ2 apart at the
                # round, a few ticks ago: not a neighbour. Waiting for it was a 0.5 s stall.
                continue
            elif self.newest.get(peer, -1) < r + 2:
                missing.append(peer)
        if missing and self.waited < timeout_ticks:
            self.waited += 1
            return None
        self.waited = 0
        return RoundInputs(
            ids=ids,
            xy=np.array([(d.x, d.y) for d in rows], dtype=float).reshape(-1, 2),
            est=np.array([d.est for d in rows], dtype=float).reshape(-1, 5),
            late=missing,
            prev_est=np.array(prev, dtype=float).reshape(-1, 5),
        )
