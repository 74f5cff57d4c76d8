"""Yang et al.'s power iteration, exact in rounds (estimator.kind: power; docs/estimators.md).

Yang et al. run the power iteration y ← y − k2 L y in continuous time and keep y off the mean
mode and normalised with two PI-consensus blocks (k1 z¹ and k3 (z² − 1) y). Those blocks must
be slower than consensus and faster than the robots, which ties every round to a 10 ms step.
Here the same iteration runs one exact step a round (agent.core.rounds gives every round the
neighbours' round-r states and positions):

    y_i(r + 1) = y_i(r) − Σ_j q(α a_ij (y_i(r) − y_j(r))),   α = 1/(N + 1),  a_ij = ψ(d_ij(r))

- q rounds to a multiple of UNIT, and y is a multiple of UNIT below 2^(TOP + 1): every term is
  exact, both ends of an edge compute the same flow with opposite signs, so Σ_i y_i is exactly
  the 0 it starts at (y(1) = −Σ_j q(α a_ij (ξ_i − ξ_j)), the Laplacian of a random ξ). The mean
  mode of I − αL has eigenvalue 1 and would win any power iteration; here it has no component,
  and no deflation is needed.
- Normalisation is a common power of two: every agent proposes the exponent of its |y| at the
  start of an epoch of K = N rounds, the max is passed on for the epoch (N − 1 rounds reach every
  robot of a connected graph), and at the epoch's end every agent scales y by the same 2^s.
  Multiplying by 2^s is exact; the same factor everywhere leaves y's direction alone.
- λ̂2 is a local Rayleigh quotient: Σ y_j (Ly)_j / Σ y_j² over the agent and its neighbours,
  from the pairs (y(r − 1), (Ly)(r − 1)) they sent. Where y is an eigenvector every term is λ
  times its weight, so the estimate is that eigenvalue, with no consensus lag.

Per round the error along the other eigenvectors shrinks by (1 − αλ3)/(1 − αλ2): a six-robot
formation settles to 1 % in 3–11 rounds, where the Yang ODE takes 35–180 (docs/decisions.md
§51). State slots (the wire's s(r), five floats): y(r), (Ly)(r − 1), the epoch's running max
exponent (+ RESTART when some agent asked for a fresh start), its running max degree, and the
phase; y(r − 1) of a read-out pair comes from the round r − 1 state.
Pure and deterministic: no clock, no I/O, no globals.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from fiedler.agent.core.graph import bump_value

FloatArray = npt.NDArray[np.float64]

UNIT = 2.0 ** -30  # quantum of y: a multiple of it below 2^22 is an exact float64
TOP = 14  # after a rescale the largest |y| in the fleet is in [2^(TOP − 1), 2^TOP)
EXACT_BELOW = 2.0 ** 21  # |y| below this: every flow, sum and shift of y is exact
NOISE = 2.0 ** -12  # random edge flow a round, relative to the edge's |y_i − y_j|
ALPHA_DEGREE = 1.5  # α·2D of an epoch (degree_alpha)
CAUTION_EPOCHS = 50  # after a fresh start, this many epochs run with α·2D = 1
FLIPS = 3  # y changing sign this many rounds in a row: λ_N's mode won, ask for a fresh start
RESTART = 4096.0  # added to a proposed exponent: "start the iteration afresh" (max-consensus)
Y, LY, EPOCH, DEGREE, PHASE = range(5)  # slots of the state
SEED, FRESH, RUN = 1.0, 2.0, 0.0  # y is a seed ξ / y is the first iterate / pairs are valid


def power_alpha(n_fleet: int) -> float:
    """α = 1/(N + 1): λ_N ≤ N for weights ≤ 1, so I − αL is non-negative and αλ_N < 1."""
    return 1.0 / (n_fleet + 1)


def degree_alpha(degree_max: float, n_fleet: int, boost: float = 1.0) -> float:
    """The epoch's α from the fleet's largest weighted degree D: λ_N ≤ 2D (Anderson–Morley).

    boost / (2D) when that is larger than 1/(N + 1): a sparse graph's step is then up to
    N/2D times larger, and with it the rate at which y turns to a new λ2 (docs/decisions.md
    §51). boost 1 keeps I − αL non-negative; ALPHA_DEGREE = 1.5 lets λ_N's factor go below 0,
    which a dense graph with λ2 + λ_N > 1.5·2D cannot take: there y flips sign every round,
    the stage asks for a fresh start, and the epochs after one run with boost 1 (CAUTION).
    """
    if degree_max <= 0.0:
        return power_alpha(n_fleet)
    return max(power_alpha(n_fleet), boost / (2.0 * degree_max))


def _exponent(v: float) -> float:
    """⌊log2 |v|⌋ for |v| ≥ UNIT (frexp is exact), and that of UNIT below it."""
    return float(math.frexp(max(abs(v), UNIT))[1] - 1)


def epoch_end(round_no: int, n_fleet: int) -> bool:
    """Round round_no ends an epoch of K = N rounds: y is rescaled, and requests are proposed."""
    return round_no % max(n_fleet, 2) == 0


def seed_state(rng: np.random.Generator) -> FloatArray:
    """A fresh start: y = ξ ~ U(−2^(TOP−1), 2^(TOP−1)) on the UNIT grid, phase SEED."""
    xi = round(rng.uniform(-1.0, 1.0) * 2.0 ** (TOP - 1) / UNIT) * UNIT
    return np.array([xi, 0.0, _exponent(xi), 0.0, SEED])


def edge_noise(lo: npt.NDArray[np.uint64], hi: npt.NDArray[np.uint64], round_no: int
               ) -> FloatArray:
    """A uniform number in [−1, 1) per edge (lo < hi ids) and round, the same at both ends."""
    x = (lo * np.uint64(0x9E3779B97F4A7C15)) ^ (hi * np.uint64(0xBF58476D1CE4E5B9)) \
        ^ np.uint64((round_no * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF)
    x ^= x >> np.uint64(30)  # splitmix64's finaliser
    x *= np.uint64(0xBF58476D1CE4E5B9)
    x ^= x >> np.uint64(27)
    x *= np.uint64(0x94D049BB133111EB)
    x ^= x >> np.uint64(31)
    return (x >> np.uint64(11)).astype(np.float64) * 2.0 ** -52 - 1.0


def power_round(
    own: FloatArray,
    own_prev: FloatArray,
    own_id: int,
    own_xy: tuple[float, float],
    peer_ids: npt.NDArray[np.int64],
    peer_xy: FloatArray,
    peer_state: FloatArray,
    peer_prev: FloatArray,
    done: int,
    n_fleet: int,
    alpha: float,
    rho1: float,
    rho2: float,
    request: bool,
    reseed: np.random.Generator,  # draws the jitter of a fresh start
    boost: float = 0.0,  # the next epoch's α·2D; 0: ALPHA_DEGREE
) -> tuple[FloatArray, float, bool, float]:
    """Round done + 1 from round-`done` states: (state, λ̂2 or NaN, ask, the next round's α).

    own, own_prev (5,): this agent's states of rounds done and done − 1; peer_ids (m,),
    peer_xy (m, 2), peer_state and peer_prev (m, 5): the round's peers, the positions they
    sent with it and their two states (NaN rows where a previous one is not kept). alpha: the
    epoch's step (start with `power_alpha(n_fleet)`, then pass back what this returns).
    request: this agent wants a fresh start (it went on without a neighbour, so an edge was
    one-sided and Σ y is no longer 0); proposed at the next epoch's start, granted at its end
    at every robot in the same round. The third value says the caller should ask: a
    neighbour's epoch values differ from ours at an epoch's end (the graph was split within
    it), or y left the exact range.
    """
    # The distance as both ends compute it, (−a)² = a², so ψ(d_ij) is the same bits at i and j.
    dx = own_xy[0] - peer_xy[:, 0]
    dy = own_xy[1] - peer_xy[:, 1]
    d = np.sqrt(dx * dx + dy * dy)
    near = d < rho2
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        a = np.where(near, bump_value(d, rho1, rho2), 0.0)
    y = float(own[Y])
    diff = y - peer_state[:, Y]  # exact: multiples of UNIT below 2^22
    lap_y = float(np.sum(a * diff))
    flows = np.round((alpha * a) * (diff * (1.0 / UNIT))) * UNIT
    # A small random flow on every edge, relative to the edge's |y_i − y_j|: a mode that was
    # damped for long and becomes λ2 (the eigenvalues cross as the robots move) grows back
    # from NOISE, not from rounding (docs/decisions.md §51). Exact and antisymmetric like the
    # flows, so Σ y stays 0.
    ids = peer_ids.astype(np.uint64)
    me = np.uint64(own_id)
    kick = np.round(edge_noise(np.minimum(ids, me), np.maximum(ids, me), done)
                    * np.abs(diff) * (NOISE / UNIT)) * UNIT
    flows += np.where(peer_ids > own_id, kick, -kick) * (a > 0.0)
    total = float(np.sum(flows))  # integers of UNIT below 2^53 of them: exact in any order
    y_new = -total if own[PHASE] == SEED else y - total

    lam = math.nan
    if own[PHASE] == RUN:  # pairs (y(r − 1), (Ly)(r − 1)) of the agent and its neighbours
        ok = near & (peer_state[:, PHASE] == RUN) & np.isfinite(peer_prev[:, Y])
        py, ply = peer_prev[ok, Y], peer_state[ok, LY]
        num = own_prev[Y] * own[LY] + float(np.sum(py * ply))
        den = own_prev[Y] ** 2 + float(np.sum(py * py))
        if den > 0.0:
            lam = num / den

    epochs, degrees = peer_state[near, EPOCH], peer_state[near, DEGREE]
    top = max(float(own[EPOCH]), float(epochs.max()) if epochs.size else -math.inf)
    widest = max(float(own[DEGREE]), float(degrees.max()) if degrees.size else 0.0)
    phase = FRESH if own[PHASE] == SEED else RUN
    ask = False
    if epoch_end(done + 1, n_fleet):  # the maxima have reached every robot of a connected graph
        ask = bool(np.any(epochs != top) or np.any(degrees != widest)) or \
            own[EPOCH] != top or own[DEGREE] != widest
        alpha = degree_alpha(widest, n_fleet, boost or ALPHA_DEGREE)
        restart = top >= RESTART
        top -= RESTART if restart else 0.0
        y_new *= 2.0 ** max(TOP - 1 - top, 0.0)  # ≥ 1: y only shrinks between epochs
        widest = float(np.sum(a))  # the next epoch's proposal: this round's degree
        if restart:
            # A fresh start from where we are: the next round takes the Laplacian of y (plus a
            # little noise, should y be 0), which has no mean and keeps y's direction, so the
            # read-out is back within two rounds (docs/decisions.md §51).
            y_new += round(reseed.uniform(-1.0, 1.0) * 2.0 ** (TOP - 12) / UNIT) * UNIT
            return np.array([y_new, lap_y, _exponent(y_new), widest, SEED]), lam, ask, alpha
        top = _exponent(y_new) + (RESTART if request else 0.0)
    if abs(y_new) >= EXACT_BELOW:  # a wrong epoch max (a split graph): no longer exact
        y_new = math.copysign(EXACT_BELOW / 2.0, y_new)
        ask = True
    return np.array([y_new, lap_y, top, widest, phase]), lam, ask, alpha
