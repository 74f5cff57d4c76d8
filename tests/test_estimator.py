"""The decentralized λ2 estimator of Yang et al. (docs/maths.md §1; acceptance checks U4, U5)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from fiedler.agent.core.estimator import (
    EstimatorGainError,
    EstimatorGains,
    centralized_power_iteration_limit,
    consensus_weights,
    estimator_matrices,
    estimator_step,
    initial_estimator_state,
    lambda2_estimate,
    round_mean_gamma,
    round_ticks,
    validate_gains,
)
from fiedler.agent.core.graph import (
    bump,
    lambda2_of_positions,
    laplacian,
    pairwise_distances,
    weight_matrix,
)

RHO1, RHO2 = 0.7, 2.3
RECOMMENDED = EstimatorGains()  # (14, 2, 14 | 20, 25, 15), docs/maths.md §1.3
DT = 0.01


def test_default_gains_are_the_recommended_100hz_set():
    g = RECOMMENDED
    assert (g.k1, g.k2, g.k3, g.gamma, g.K_P, g.K_I) == (14.0, 2.0, 14.0, 20.0, 25.0, 15.0)


# ---------------------------------------------------------------------------------------------
# exact averages: the centralized power iteration written out here


def centralized_estimate(
    lap: np.ndarray, k1: float, k2: float, k3: float, t_end: float, seed: int = 0
) -> float:
    """RK4 of ẏ = −k1·mean(y)·1 − k2 L y − k3(mean(y²) − 1) y; returns (k3/k2)(1 − mean(y²))."""
    n = lap.shape[0]
    y = np.random.default_rng(seed).uniform(-1.0, 1.0, n)

    def f(y):
        return -k1 * np.mean(y) - k2 * lap @ y - k3 * (np.mean(y * y) - 1.0) * y

    h = 5e-3  # k·h ≤ 0.2: RK4 is accurate to far below 1e-4 here
    for _ in range(int(round(t_end / h))):
        a = f(y)
        b = f(y + 0.5 * h * a)
        c = f(y + 0.5 * h * b)
        d = f(y + h * c)
        y = y + h / 6.0 * (a + 2 * b + 2 * c + d)
    return (k3 / k2) * (1.0 - np.mean(y * y))


def connected_layout(seed: int, box: float = 3.0, n: int = 6) -> np.ndarray:
    rng = np.random.default_rng(seed)
    while True:
        xy = rng.uniform(0.0, box, (n, 2))
        if lambda2_of_positions(xy, RHO1, RHO2) > 0.3:
            return xy


@pytest.mark.parametrize(
    ("label", "k1_factor", "k3_factor"),
    [
        ("both above lambda2", None, None),
        ("k1 below k2*lambda2", 0.6, None),
        ("k3 below k2*lambda2", None, 0.6),
    ],
)
def test_exact_average_power_iteration_converges_to_min_of_lambda2_k1_k3(
    label, k1_factor, k3_factor
):
    lap = laplacian(weight_matrix(connected_layout(11), RHO1, RHO2))
    lam2 = np.linalg.eigvalsh(lap)[1]
    k2 = 2.0
    k1 = 14.0 if k1_factor is None else k1_factor * k2 * lam2
    k3 = 14.0 if k3_factor is None else k3_factor * k2 * lam2
    expected = min(lam2, k1 / k2, k3 / k2)
    got = centralized_estimate(lap, k1, k2, k3, t_end=40.0)
    assert got == pytest.approx(expected, abs=1e-4), label
    gains = EstimatorGains(k1=k1, k2=k2, k3=k3)
    assert centralized_power_iteration_limit(lam2, gains) == pytest.approx(expected)
    if k1_factor or k3_factor:
        assert expected < 0.7 * lam2  # the saturated cases really differ from λ2


# ---------------------------------------------------------------------------------------------
# decentralized PI-consensus estimator, batched over many static graphs at once


def run_decentralized(
    layouts: list[np.ndarray],
    t_end: float,
    dt: float = DT,
    gains: EstimatorGains = RECOMMENDED,
    state0: np.ndarray | None = None,
    consensus: str = "smooth",
) -> np.ndarray:
    """Every agent of every layout runs `estimator_step` with its neighbours' previous states.

    Returns λ̂ of shape (steps, G, N).
    """
    n_g, n = len(layouts), layouts[0].shape[0]
    others = np.array([[j for j in range(n) if j != k] for k in range(n)])  # (N, N−1)
    d = np.concatenate([np.take_along_axis(pairwise_distances(xy), others, 1) for xy in layouts])
    a = bump(d, RHO1, RHO2)
    c = consensus_weights(d, RHO1, RHO2, consensus, RHO2 - 0.3) * (d < RHO2)
    flat = (np.arange(n_g)[:, None, None] * n + others[None]).reshape(n_g * n, n - 1)
    if state0 is None:
        state0 = np.stack(
            [
                initial_estimator_state(np.random.default_rng([g, k]))
                for g in range(n_g)
                for k in range(n)
            ]
        )
    s = state0.copy()
    mats = estimator_matrices(gains)
    steps = int(round(t_end / dt))
    out = np.empty((steps, n_g * n))
    for t in range(steps):
        s = estimator_step(s, s[flat], a, c, gains, dt, 1, mats)
        out[t] = lambda2_estimate(s, gains)
    return out.reshape(steps, n_g, n)


def time_to_5_percent(lam_hat: np.ndarray, lam2: float, dt: float = DT) -> float:
    """Time after which every agent's estimate stays within 5 % of λ2 (inf if never)."""
    bad = np.flatnonzero(np.max(np.abs(lam_hat / lam2 - 1.0), axis=-1) > 0.05)
    if len(bad) == 0:
        return 0.0
    return np.inf if bad[-1] == len(lam_hat) - 1 else (bad[-1] + 1) * dt


def test_pi_consensus_estimator_reaches_5_percent_on_random_geometric_graphs():
    # N = 6 in a 3 m box, bump weights (0.7, 2.3), smooth consensus graph, 10 ms, 60 s
    layouts = []
    seed = 0
    while len(layouts) < 12:
        xy = np.random.default_rng(seed).uniform(0.0, 3.0, (6, 2))
        if lambda2_of_positions(xy, RHO1, RHO2) > 1e-3:
            layouts.append(xy)
        seed += 1
    lam2 = np.array([lambda2_of_positions(xy, RHO1, RHO2) for xy in layouts])
    assert lam2.min() < 0.3 < 1.0 < lam2.max()  # a spread of sparse and dense graphs
    lam_hat = run_decentralized(layouts, t_end=60.0)
    t5 = [time_to_5_percent(lam_hat[:, g], lam2[g]) for g in range(len(layouts))]
    assert max(t5) < 50.0, t5  # settled with margin (measured worst ≈ 19 s)
    assert np.median(t5) < 5.0, t5
    final_rel = np.abs(lam_hat[-1] / lam2[:, None] - 1.0)
    assert final_rel.max() < 1e-3


def test_complete_graph_k6_estimate_is_six():
    xy = np.random.default_rng(0).uniform(0.0, 0.4, (6, 2))  # every pair inside ρ1: w = 1
    assert lambda2_of_positions(xy, RHO1, RHO2) == pytest.approx(6.0)
    lam_hat = run_decentralized([xy], t_end=20.0)
    np.testing.assert_allclose(lam_hat[-1, 0], 6.0, atol=1e-3)


def test_weighted_consensus_graph_is_slower_than_smooth_near_binary():
    # §1.6: consensus on the bump weights is as weak as the weakest edge
    xy = connected_layout(5)
    lam2 = lambda2_of_positions(xy, RHO1, RHO2)
    t_smooth = time_to_5_percent(run_decentralized([xy], 30.0)[:, 0], lam2)
    t_weighted = time_to_5_percent(run_decentralized([xy], 30.0, consensus="weighted")[:, 0], lam2)
    assert t_smooth < t_weighted


def test_zero_initial_state_is_an_equilibrium_stuck_at_k3_over_k2():
    # why y(0) must be random: y = 0 never escapes and over-estimates λ2 (controller off)
    xy = connected_layout(2)
    lam_hat = run_decentralized([xy], t_end=10.0, state0=np.zeros((6, 5)))
    np.testing.assert_array_equal(lam_hat[-1], RECOMMENDED.k3 / RECOMMENDED.k2)
    assert lambda2_of_positions(xy, RHO1, RHO2) < 6.0


def test_initial_estimator_state_is_random_but_deterministic_per_rng():
    a = initial_estimator_state(np.random.default_rng(42))
    b = initial_estimator_state(np.random.default_rng(42))
    np.testing.assert_array_equal(a, b)
    draws = np.stack([initial_estimator_state(np.random.default_rng(s)) for s in range(500)])
    y = draws[:, 0]
    assert len(np.unique(y)) == 500
    assert np.all(np.abs(y) <= 1.0)
    assert y.min() < -0.9 and y.max() > 0.9  # ~ U(−1, 1), not a constant
    np.testing.assert_array_equal(draws[:, 1], y)  # z1 = y
    np.testing.assert_array_equal(draws[:, 2], y * y)  # z2 = y², so λ̂(0) ≥ 0
    np.testing.assert_array_equal(draws[:, 3:], 0.0)  # ω = 0


def test_estimator_step_substeps_equal_repeated_small_steps():
    rng = np.random.default_rng(3)
    s = rng.uniform(-1, 1, (4, 5))
    nb = rng.uniform(-1, 1, (4, 3, 5))
    a, c = rng.uniform(0, 1, (4, 3)), rng.uniform(0, 1, (4, 3))
    two = estimator_step(s, nb, a, c, RECOMMENDED, 0.01, substeps=2)
    one = estimator_step(
        estimator_step(s, nb, a, c, RECOMMENDED, 0.005), nb, a, c, RECOMMENDED, 0.005
    )
    np.testing.assert_allclose(two, one, rtol=1e-14, atol=1e-15)


def test_estimator_step_matches_the_written_equations():
    # one Euler step of §1.1 written out for a single agent with two neighbours
    g = RECOMMENDED
    rng = np.random.default_rng(9)
    s = rng.uniform(-1, 1, 5)
    nb = rng.uniform(-1, 1, (2, 5))
    a, c = np.array([0.3, 0.8]), np.array([0.9, 1.0])
    y, z1, z2, w1, w2 = s
    dy = -g.k1 * z1 - g.k2 * np.sum(a * (y - nb[:, 0])) - g.k3 * (z2 - 1) * y
    dz1 = (
        g.gamma * (y - z1)
        - g.K_P * np.sum(c * (z1 - nb[:, 1]))
        + g.K_I * np.sum(c * (w1 - nb[:, 3]))
    )
    dz2 = (
        g.gamma * (y * y - z2)
        - g.K_P * np.sum(c * (z2 - nb[:, 2]))
        + g.K_I * np.sum(c * (w2 - nb[:, 4]))
    )
    dw1 = -g.K_I * np.sum(c * (z1 - nb[:, 1]))
    dw2 = -g.K_I * np.sum(c * (z2 - nb[:, 2]))
    expected = s + DT * np.array([dy, dz1, dz2, dw1, dw2])
    got = estimator_step(s[None], nb[None], a[None], c[None], g, DT)[0]
    np.testing.assert_allclose(got, expected, rtol=1e-13, atol=1e-15)
    assert lambda2_estimate(got, g) == pytest.approx(7.0 * (1.0 - got[2]))


# ---------------------------------------------------------------------------------------------
# gain validation


def test_validate_gains_accepts_the_recommended_set_at_10ms():
    validate_gains(RECOMMENDED, dt=0.01, lambda2_max=6.0, lambda_max=6.0)


MARKERS = {"k1": "k1/k2 =", "k3": "k3/k2 =", "gamma": "γ =", "euler": "Euler step"}


@pytest.mark.parametrize(
    ("gains", "dt", "violated"),
    [
        (replace(RECOMMENDED, k1=12.0), 0.01, "k1"),  # k1/k2 = 6 ≤ λ2max
        (replace(RECOMMENDED, k1=10.0), 0.01, "k1"),
        (replace(RECOMMENDED, k3=12.0), 0.01, "k3"),
        (replace(RECOMMENDED, gamma=12.0), 0.01, "gamma"),  # γ = k2 λ2max
        (replace(RECOMMENDED, gamma=10.0), 0.01, "gamma"),  # the K6 limit cycle of §1.2
        (RECOMMENDED, 0.025, "euler"),  # PI-consensus Euler bound ≈ 21 ms
    ],
)
def test_validate_gains_rejects_each_violated_condition_by_name(gains, dt, violated):
    with pytest.raises(EstimatorGainError) as err:
        validate_gains(gains, dt=dt, lambda2_max=6.0, lambda_max=6.0)
    msg = str(err.value)
    for key, marker in MARKERS.items():
        assert (marker in msg) == (key == violated), msg  # that condition, and only that one


def test_validate_gains_rejects_a_power_iteration_step_too_big():
    with pytest.raises(EstimatorGainError, match=r"dt·\(k2·λ_N \+ k1\)"):
        validate_gains(RECOMMENDED, dt=0.05, lambda2_max=6.0, lambda_max=6.0)


def test_validate_gains_reports_every_violation_at_once():
    bad = EstimatorGains(k1=2.0, k2=2.0, k3=2.0, gamma=2.0)
    with pytest.raises(EstimatorGainError) as err:
        validate_gains(bad, dt=0.01, lambda2_max=6.0, lambda_max=6.0)
    for name in ("k1/k2", "k3/k2", "γ"):
        assert name in str(err.value)


def test_rejected_gamma_really_oscillates_and_accepted_one_converges():
    # the γ > k2 λ2 condition is not cosmetic: with γ = 10 on K6 (k2 λ2 = 12) λ̂ cycles
    xy = np.random.default_rng(0).uniform(0.0, 0.4, (6, 2))
    bad = run_decentralized([xy], 30.0, gains=replace(RECOMMENDED, gamma=10.0))[:, 0]
    tail = bad[-500:]
    assert tail.max() - tail.min() > 1.0
    good = run_decentralized([xy], 30.0, gains=replace(RECOMMENDED, gamma=15.0))[:, 0]
    assert np.max(np.abs(good[-500:] - 6.0)) < 1e-3


# ---------------------------------------------------------------------------------------------
# rounds that integrate their wall-clock span (round_ticks, docs/decisions.md §36)


def run_rounds(xy: np.ndarray, span: int, t_end: float, bounded: bool) -> np.ndarray:
    """Synchronous rounds of `span` ticks: each agent integrates k ticks with its neighbours'
    round-r states held (k = round_ticks if bounded, else span). Returns λ̂ (rounds, N)."""
    n = xy.shape[0]
    others = np.array([[j for j in range(n) if j != k] for k in range(n)])
    d = np.take_along_axis(pairwise_distances(xy), others, 1)
    a = bump(d, RHO1, RHO2)
    c = consensus_weights(d, RHO1, RHO2, "smooth", RHO2 - 0.3) * (d < RHO2)
    s = np.stack([initial_estimator_state(np.random.default_rng([0, k])) for k in range(n)])
    mats = estimator_matrices(RECOMMENDED)
    out = np.empty((int(round(t_end / (span * DT))), n))
    for r in range(out.shape[0]):
        nb = s[others]
        rows = []
        for i in range(n):
            k = round_ticks(span, RECOMMENDED.k3 * (1.0 - s[i, 2]), float(c[i].sum()),
                            RECOMMENDED, DT) if bounded else span
            rows.append(estimator_step(s[i:i + 1], nb[i:i + 1], a[i:i + 1], c[i:i + 1],
                                       RECOMMENDED, k * DT, k, mats)[0])
        s = np.array(rows)
        out[r] = lambda2_estimate(s, RECOMMENDED)
    return out


def test_round_ticks_bound_follows_the_mean_mode_condition():
    g = RECOMMENDED
    assert round_ticks(1, 0.0, 5.0, g, DT) == 1
    assert round_ticks(6, 7.2, 5.0, g, DT) == 1  # dense (formation start, λ2 = 3.6): one tick
    assert round_ticks(6, 0.84, 2.0, g, DT) == 6  # sparse (Table V.1 grid, λ2 = 0.42): all
    assert round_ticks(500, 0.84, 2.0, g, DT) <= 16  # a stalled round is not integrated whole
    for span in (3, 8, 12):
        k = round_ticks(span, 2.0, 3.0, g, DT)
        assert round_mean_gamma(np.array([k * DT]), np.array([3.0]), g)[0] >= 1.5 * 2.0
        if k < span:
            assert round_mean_gamma(np.array([(k + 1) * DT]), np.array([3.0]), g)[0] < 3.0


def test_rounds_integrating_their_span_converge_where_whole_spans_do_not():
    """Rounds of 6 ticks (5 ticks of delay). Integrating every round's whole span with the
    neighbours held breaks the mean mode on dense graphs (γ_eff < k2 λ2: K6 never settles);
    the bounded step settles two dense layouts and two sparse ones alike."""
    assert lambda2_of_positions(connected_layout(4, box=1.2), RHO1, RHO2) > 3.0
    dense = [np.random.default_rng(0).uniform(0.0, 0.4, (6, 2)), connected_layout(4, box=1.2)]
    sparse = [connected_layout(11), connected_layout(5)]
    for xy in dense + sparse:
        lam2 = lambda2_of_positions(xy, RHO1, RHO2)
        with np.errstate(all="ignore"):
            good = run_rounds(xy, 6, 30.0, bounded=True)
        assert np.isfinite(good).all()
        assert time_to_5_percent(good, lam2, 6 * DT) < 20.0, lam2
    with np.errstate(all="ignore"):
        bad = run_rounds(dense[0], 6, 30.0, bounded=False)
    assert time_to_5_percent(np.nan_to_num(bad, nan=0.0), 6.0, 6 * DT) == np.inf
