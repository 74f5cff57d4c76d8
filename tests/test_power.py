"""Kind power: Yang et al.'s power iteration as one exact step a round (agent.core.power).

The claims: Σ_i y_i stays exactly 0 (so the mean mode never wins), the read-out converges to
λ2 of the round's graph, the epoch rescale is the same at every robot, a requested fresh start
is granted everywhere at once, and in the simulator the estimate holds the issue-20 check
(5 ticks of delay, 30 % loss, 2 mm of noise) that the Yang ODE fails.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fiedler.agent.config import load_config
from fiedler.agent.core.graph import lambda2_of_positions
from fiedler.agent.core.power import (
    EPOCH,
    EXACT_BELOW,
    PHASE,
    RESTART,
    RUN,
    SEED,
    TOP,
    UNIT,
    Y,
    epoch_end,
    power_alpha,
    power_round,
    seed_state,
)
from fiedler.agent.net import wire
from fiedler.agent.sim.simulator import simulate
from test_timing import assert_paper_claims, p95_tracking, with_network

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
RHO1, RHO2 = 0.7, 2.3


def connected_layout(rng: np.random.Generator, n: int, side: float) -> np.ndarray:
    while True:
        xy = rng.uniform(0.0, side, (n, 2))
        d = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))
        if (d + 9 * np.eye(n)).min() > 0.45 and lambda2_of_positions(xy, RHO1, RHO2) > 0.05:
            return xy


def sync_rounds(xy_of_round, n: int, rounds: int, seed: int = 0, drop=None, requests=None,
                connected: bool = True):
    """Every agent's power_round on the others' round-r states (what the synchronizer gives).

    xy_of_round(r) → (n, 2); drop(r) → set of (i, j): i goes on without j this round;
    requests(r) → set of agents asking for a fresh start. Returns states (rounds+1, n, 5)
    and read-outs (rounds, n); checks every round that the fleet's α is one (connected)."""
    s = np.stack([seed_state(np.random.default_rng([seed, i])) for i in range(n)])
    prev = np.full_like(s, np.nan)
    alpha = np.full(n, power_alpha(n))
    reseed = [np.random.default_rng([seed, i, 1]) for i in range(n)]
    states, lams = [s.copy()], []
    for r in range(rounds):
        xy = xy_of_round(r)
        gone = drop(r) if drop else set()
        asks = requests(r) if requests else set()
        new, lam = np.empty_like(s), np.empty(n)
        for i in range(n):
            peers = [j for j in range(n) if j != i and (i, j) not in gone]
            new[i], lam[i], _, alpha[i] = power_round(
                s[i], prev[i], i + 1, tuple(xy[i]), np.array(peers) + 1, xy[peers], s[peers],
                prev[peers], r, n, alpha[i], RHO1, RHO2, i in asks, reseed[i])
        if connected:  # the step is the fleet's, not each robot's (each part's once split)
            assert np.all(alpha == alpha[0])
        prev, s = s, new
        states.append(s.copy())
        lams.append(lam)
    return np.array(states), np.array(lams)


@pytest.mark.parametrize("seed", range(6))
def test_the_sum_of_y_stays_exactly_zero_while_the_graph_moves(seed):
    """Bit for bit, over 300 rounds of a drifting random graph and 5 epoch rescales a run."""
    rng = np.random.default_rng(seed)
    n = 6
    xy0 = connected_layout(rng, n, 3.0)
    vel = rng.normal(0.0, 0.0005, (n, 2))
    assert lambda2_of_positions(xy0 + 300 * vel, RHO1, RHO2) > 0.0  # connected throughout
    states, _ = sync_rounds(lambda r: xy0 + r * vel, n, 300, seed)
    running = states[2:, :, Y]  # round 1 is the Laplacian of the seed; from then on Σ y = 0
    assert np.all(running.sum(axis=1) == 0.0)
    assert np.all(np.abs(running) < 2.0 ** (TOP + 1))
    assert np.all(running / UNIT == np.round(running / UNIT))  # on the exact grid
    # what the wire carries stays inside its bounds (agent.net.wire.MAX_VALUE)
    assert np.abs(states).max() < wire.MAX_VALUE and EXACT_BELOW < wire.MAX_VALUE


@pytest.mark.parametrize("seed", range(3))
def test_the_read_out_converges_to_lambda2_of_the_graph(seed):
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(4, 9))
    xy = connected_layout(rng, n, 3.5)
    lam2 = lambda2_of_positions(xy, RHO1, RHO2)
    _, lams = sync_rounds(lambda r: xy, n, 1200, seed)
    np.testing.assert_allclose(lams[-1], lam2, rtol=2e-3)  # NOISE keeps a floor: ~5e-4


def test_a_dense_formation_settles_in_a_few_rounds():
    """The formation's start (λ2 = 3.594): within 1 % by round 15 for every robot and seed,
    where the Yang ODE needs 35–180 one-tick rounds (docs/decisions.md §51)."""
    cfg = load_config(CONFIGS / "formation.yaml")
    xy = np.array([(r.start.x, r.start.y) for r in cfg.robots])
    lam2 = lambda2_of_positions(xy, RHO1, RHO2)
    for seed in range(5):
        _, lams = sync_rounds(lambda r: xy, 6, 40, seed)
        assert np.all(np.abs(lams[15:] - lam2) <= 0.01 * lam2), (seed, lams[15:].round(3))


def test_a_graph_that_splits_reads_out_zero():
    """Connected for 150 rounds, then the two triangles 5 m apart: λ2 = 0, and each part's
    share of Σ y (no longer 0 once they part) is that part's mean mode, which wins."""
    near = np.array([[0, 0], [0.8, 0], [0, 0.8], [1.6, 0], [2.4, 0], [1.6, 0.8]], float)
    apart = near + np.array([[0, 0]] * 3 + [[5, 0]] * 3, float)
    _, lams = sync_rounds(lambda r: near if r < 150 else apart, 6, 600, connected=False)
    assert np.all(lams[140] > 0.1)
    assert np.all(np.abs(lams[-1]) < 1e-6)


def test_a_one_sided_round_is_repaired_by_a_fresh_start_everywhere_at_once():
    """Robot 0 goes on without robot 1 in round 30 (a late round): Σ y is broken, so it asks;
    the request is proposed at the next epoch and granted at the one after, at every robot in
    the same round; from then on Σ y is 0 again and the estimate returns to λ2."""
    rng = np.random.default_rng(7)
    n = 6
    xy = connected_layout(rng, n, 3.0)
    lam2 = lambda2_of_positions(xy, RHO1, RHO2)
    states, lams = sync_rounds(lambda r: xy, n, 400, drop=lambda r: {(0, 1)} if r == 30 else set(),
                               requests=lambda r: {0} if r >= 31 and r < 36 else set())
    assert states[32, :, Y].sum() != 0.0  # the one-sided flow broke the invariant
    seeded = np.flatnonzero((states[:, :, PHASE] == SEED).all(axis=1))
    assert seeded.size >= 2 and seeded[0] == 0  # round 0, then a common fresh start
    fresh = int(seeded[1])
    assert epoch_end(fresh, n) and fresh > 36
    assert np.all(states[fresh, :, PHASE] == SEED)  # every robot at once, none on its own
    assert np.all(states[fresh + 2:, :, Y].sum(axis=1) == 0.0)
    assert np.all(states[-1, :, PHASE] == RUN)
    np.testing.assert_allclose(lams[-1], lam2, rtol=2e-3)


def test_a_restart_request_travels_in_the_epoch_slot():
    """The request rides the max-consensus of the epoch: RESTART added to the proposal."""
    rng = np.random.default_rng(3)
    xy = connected_layout(rng, 6, 3.0)
    states, _ = sync_rounds(lambda r: xy, 6, 13, requests=lambda r: {2} if r == 5 else set())
    others = [0, 1, 3, 4, 5]
    assert states[6, 2, EPOCH] >= RESTART  # round 6 ends epoch 1: robot 2 proposes
    assert np.all(states[6, others, EPOCH] < RESTART)
    assert np.all(states[11, :, EPOCH] >= RESTART)  # five rounds on, every robot has it
    assert np.all(states[12, :, PHASE] == SEED)  # granted at the end of epoch 2, everywhere


# ---------------------------------------------------------------------------------------------
# in the simulator: the stage, the rounds, the release test


@pytest.mark.slow
def test_power_holds_the_issue_20_check_on_the_formation():
    """5 ticks of delay, 30 % loss, 2 mm of noise: every robot released within 1.5× the no-fault
    hold (2 s), λ2 > 0 and d_min > r, the hexagon within 5 cm, p95 ≤ 0.1 over released ticks.
    The Yang ODE released this run at 20 s (docs/estimators.md)."""
    base = load_config(CONFIGS / "formation.yaml").with_overrides(duration_s=20.0)
    res = simulate(with_network(base, "power", 5, 0.3, 0.002))
    assert_paper_claims(res, feasible=True)
    assert res.config.hold_s == 2.0
    assert res.released.argmax(0).max() * res.config.dt <= 1.5 * 2.0
    assert p95_tracking(res) <= 0.1


@pytest.mark.slow
def test_power_holds_the_issue_20_check_on_table_v1_exp1():
    """Table V.1 Exp 1 at 5 ticks / 30 % / 2 mm over the check's 60 s: released at the paper's
    9 s hold (the Yang ODE never released it), safe, and p95 ≤ 0.1 over the released ticks,
    although λ2 goes 0.42 → 5.6 in 4 s as the robots aggregate (the newest read-out, not a
    mean of three, which lagged 0.25 s behind that rise: p95 0.12; decisions §51)."""
    base = load_config(CONFIGS / "table_v1_exp1.yaml").with_overrides(duration_s=60.0)
    res = simulate(with_network(base, "power", 5, 0.3, 0.002))
    assert_paper_claims(res, feasible=False)
    assert res.released.argmax(0).max() * res.config.dt <= 1.5 * 8.99
    assert p95_tracking(res) <= 0.1
