"""The compiled tick (agent.core.kernels inside fleet_tick) equals the numpy reference tick.

tests/reference_tick.py is the numpy implementation the kernels replaced; every output a
shell uses (v, ω, τ, the estimator state, every diagnostic) must agree to ~1e-12, on random
fleets with and without obstacles, invalid and non-finite peers, far peers, every control
mode and local graph, with and without an estimator stage. λ2 of a link-state view (the
kernel's tridiagonal bisection) must equal numpy's eigvalsh.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
from fiedler.agent.config import parse_config
from fiedler.agent.core import kernels
from fiedler.agent.core.linkstate import view_lambda2
from fiedler.agent.core.tick import AgentState, EstimateInput, TickParams, fleet_tick
from fiedler.agent.params import fleet_params
from fiedler.agent.sim import kernels as sim_kernels

from tests.reference_tick import reference_fleet_tick, reference_view_lambda2


def _fleet(n: int, rng: np.random.Generator, **control) -> TickParams:
    robots = [  # a connected line, 1 m apart (the config refuses colliding or split starts)
        {"id": i + 1, "start": {"x": 1.0 * i, "y": 0.0}, "goal": list(rng.uniform(-2, 2, 2))}
        for i in range(n)
    ]
    robots[1].pop("goal")
    robots[-1]["pinned"] = True
    data = {"name": "kernels", "robots": robots, "release": {"hold_s": 0.1, "window_s": 0.1},
            "control": control, "seed": 3,
            "estimator": {"lambda2_max": 6.5, "lambda_max": 12.0, "substeps": 2}}
    return fleet_params(parse_config(copy.deepcopy(data)))


def _inputs(n: int, m: int, rng: np.random.Generator, spread: float, window: int):
    pose = np.column_stack([rng.uniform(-spread, spread, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
    peer_xy = pose[:, None, :2] + rng.uniform(-spread, spread, (n, m, 2))
    peer_est = rng.uniform(-1.0, 1.0, (n, m, 5))
    valid = rng.random((n, m)) > 0.2
    released = rng.random(n) > 0.3
    state = AgentState(est=rng.uniform(-1, 1, (n, 5)), released=released,
                       hist=rng.uniform(0.5, 0.6, (n, window)), ticks=500,
                       n_new=np.full(n, 500))
    return pose, peer_xy, peer_est, valid, state


def _assert_same(a, b) -> None:
    for name in ("v", "omega", "tau"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a.state.est, b.state.est, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(a.state.released, b.state.released)
    for f in dataclasses.fields(a.diag):
        if f.name == "packed":  # the compiled tick's rows behind the fields (none in the reference)
            continue
        x, y = getattr(a.diag, f.name), getattr(b.diag, f.name)
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12, err_msg=f.name)


CASES = [
    dict(n=6, m=5, spread=1.5, control={}),
    dict(n=6, m=5, spread=1.5, control={"local_graph": "star"}),
    dict(n=5, m=4, spread=1.0, control={"mode": "centralized"}),
    dict(n=5, m=4, spread=1.0, control={"mode": "logdet"}),
    dict(n=4, m=30, spread=3.0, control={}),  # many peers, most out of reach
    dict(n=8, m=7, spread=0.6, control={}),  # crowded: avoidance near r
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c['n']}x{c['m']}-{c['control']}")
@pytest.mark.parametrize("seed", range(4))
def test_compiled_tick_equals_numpy_reference(case, seed):
    rng = np.random.default_rng(seed)
    p = _fleet(case["n"], rng, **case["control"])
    pose, peer_xy, peer_est, valid, state = _inputs(
        case["n"], case["m"], rng, case["spread"], p.window_ticks)
    override = rng.uniform(0.1, 3.0, case["n"]) if seed % 2 else None
    obstacles = None
    if seed >= 2:
        obstacles = pose[:, None, :2] + rng.uniform(-0.8, 0.8, (case["n"], 3, 2))
        obstacles[0, 1] = np.nan  # a NaN row is ignored
    args = (pose, peer_xy, peer_est, valid, p, state, override, obstacles)
    got, want = fleet_tick(*args), reference_fleet_tick(*args)
    _assert_same(got, want)
    assert np.any(got.v != 0.0) or case["control"].get("mode")  # moving robots were compared
    # with an estimator stage (link state): λ̂2 from the stage, no synchronous Yang step
    est = EstimateInput(est=np.zeros((case["n"], 5)), lam_hat=rng.uniform(0.2, 2.0, case["n"]),
                        advanced=np.ones(case["n"], bool), agree=rng.random(case["n"]) > 0.2,
                        health=np.where(rng.random(case["n"]) > 0.8, 2, 0), settle=False)
    _assert_same(fleet_tick(*args, estimate=est), reference_fleet_tick(*args, estimate=est))


def test_compiled_tick_equals_reference_with_bad_inputs():
    rng = np.random.default_rng(11)
    p = _fleet(6, rng)
    pose, peer_xy, peer_est, valid, state = _inputs(6, 5, rng, 1.5, p.window_ticks)
    pose[2, 0] = np.nan  # an unusable own pose: the robot holds, its estimator freezes
    peer_xy[0, 1, 1] = np.inf  # a non-finite peer is ignored
    peer_est[3, 2, 4] = np.nan
    args = (pose, peer_xy, peer_est, valid, p, state, None, None)
    got = fleet_tick(*args)
    _assert_same(got, reference_fleet_tick(*args))
    assert got.v[2] == 0.0 and got.omega[2] == 0.0


@pytest.mark.parametrize("n", [1, 2, 3, 6, 10, 25, 60])
def test_view_lambda2_equals_eigvalsh(n):
    rng = np.random.default_rng(n)
    xy = rng.uniform(0.0, 1.2 * np.sqrt(n), (16, n, 2))
    include = rng.random((16, n)) < 0.85
    xy[0, :] = xy[0, :1]  # every robot at one point: all weights 1, λ2 = m
    xy[1, :, 0] = np.arange(n) * 3.0  # all apart: split, λ2 = 0
    got = view_lambda2(xy, include, 0.7, 2.3)
    want = reference_view_lambda2(xy, include, 0.7, 2.3)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * max(n, 1))
    if n > 1:
        assert got[0] == pytest.approx(include[0].sum() if include[0].sum() >= 2 else 0.0)
        assert abs(got[1]) < 1e-12


def test_warm_compiles_every_kernel_it_names():
    sim_kernels.warm()  # the agent's kernels and the simulator's
    for name in ("all_finite", "tick_terms", "view_lambda2", "linkstate_estimate"):
        assert getattr(kernels, name).signatures, name  # a compiled (or cache-loaded) signature
    for name in ("deliver", "step_unicycles", "det_m", "min_distance"):
        assert getattr(sim_kernels, name).signatures, name


def test_compiled_world_step_equals_the_loopback_bridge_functions():
    from fiedler.agent.core.unicycle import integrate_unicycle, limit_wheel_speeds

    rng = np.random.default_rng(5)
    n = 64
    x = np.column_stack([rng.uniform(-3, 3, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
    v = rng.uniform(-0.6, 0.6, n)
    omega = np.where(rng.random(n) < 0.2, 0.0, rng.uniform(-3, 3, n))
    omega[:4] = [1e-10, -1e-10, 0.0, np.pi]  # straight-line branch and a wrap
    base = rng.uniform(0.2, 0.3, n)
    got = sim_kernels.step_unicycles(x, v, omega, base, 0.5, 0.01)
    for k in range(n):
        vk, wk = limit_wheel_speeds(float(v[k]), float(omega[k]), float(base[k]), 0.5)
        want = integrate_unicycle(float(x[k, 0]), float(x[k, 1]), float(x[k, 2]), vk, wk, 0.01)
        np.testing.assert_allclose(got[k], want, rtol=0, atol=1e-15)


def test_delivery_keeps_the_newest_position_and_merges_views_as_merge_views():
    """sim.kernels.deliver against AgentEstimator.receive's rules written in numpy: copies
    arriving now from senders within reach, oldest publication first; the newest position per
    sender, and each view merged entry by entry (linkstate.merge_views, ties keep the own)."""
    from fiedler.agent.core.linkstate import UNKNOWN, LinkView, merge_views

    rng = np.random.default_rng(6)
    depth, n, step, reach = 4, 9, 7, 2.0
    ring_tick = rng.permutation(depth).astype(np.int64) + step - depth
    ring_pos = rng.uniform(0, 3, (depth, n, 2))
    measured = np.column_stack([rng.uniform(0, 3, (n, 2)), np.zeros(n)])
    arrive = np.where(rng.random((depth, n, n)) < 0.6, step, step + 1).astype(np.int64)
    arrive[rng.random((depth, n, n)) < 0.1] = -1  # lost
    ring_vxy = rng.uniform(0, 5, (depth, n, n, 2))
    ring_vstamp = rng.integers(-1, 20, (depth, n, n))
    view = LinkView(rng.uniform(0, 5, (n, n, 2)), rng.integers(-1, 20, (n, n)))
    rx_xy, rx_frame = rng.uniform(0, 3, (n, n, 2)), rng.integers(-1, step, (n, n))
    frame0 = rx_frame.copy()

    want_view, want_xy, want_frame = view, rx_xy.copy(), rx_frame.copy()
    for slot in np.argsort(ring_tick, kind="stable"):
        for j in range(n):
            near = np.hypot(*(ring_pos[slot, j] - measured[:, :2]).T) < reach
            got_it = (arrive[slot, :, j] == step) & near  # receivers i of j's copy
            newer = got_it & (ring_tick[slot] > want_frame[:, j])
            want_frame[newer, j] = ring_tick[slot]
            want_xy[newer, j] = ring_pos[slot, j]
            stamp = np.where(got_it[:, None], ring_vstamp[slot, j][None, :], UNKNOWN)
            want_view = merge_views(want_view, np.broadcast_to(ring_vxy[slot, j], (n, n, 2)),
                                    stamp)
    vxy, vst = view.xy.copy(), view.stamp.copy()
    sim_kernels.deliver(step, arrive, ring_tick, ring_pos, measured, reach * reach, rx_xy,
                        rx_frame, True, vxy, vst, ring_vxy, ring_vstamp)
    np.testing.assert_array_equal(rx_frame, want_frame)
    np.testing.assert_array_equal(rx_xy, want_xy)
    np.testing.assert_array_equal(vst, want_view.stamp)
    np.testing.assert_array_equal(vxy, want_view.xy)
    # the draw exercises every branch: updates, copies not newer, out of reach, not yet due
    assert (rx_frame != frame0).any() and (vst != view.stamp).any()
    assert ((arrive == step) & (ring_tick[:, None, None] <= frame0[None])).any()


@pytest.mark.parametrize("n", [1, 2, 3, 6, 12, 30])
def test_det_m_equals_the_matrix_tree_minor_by_numpy(n):
    """sim.kernels.det_m (the simulator's logged det M) against graph.det_reduced_laplacian of the
    numpy Laplacian, over random fleets: connected, sparse and split."""
    from fiedler.agent.core.graph import det_reduced_laplacian, laplacian, weight_matrix

    rng = np.random.default_rng(n)
    rho1, rho2 = 0.7, 2.3
    seen_zero = seen_positive = False
    for spread in (1.0, 3.0, 10.0) * 20:
        xy = rng.random((n, 2)) * spread
        lap = laplacian(weight_matrix(xy, rho1, rho2))
        want = det_reduced_laplacian(lap) if n > 1 else 0.0
        got = sim_kernels.det_m(np.ascontiguousarray(xy), rho1, rho2)
        # Near a split both are rounding noise: compare on the scale of Hadamard's bound.
        hadamard = n * np.prod(np.linalg.norm(lap[1:, 1:], axis=1)) if n > 1 else 0.0
        assert got == pytest.approx(want, rel=1e-9, abs=1e-12 * hadamard)
        seen_zero |= got == 0.0
        seen_positive |= got > 0.0
    assert seen_positive or n == 1
    assert seen_zero or n <= 3  # large spreads split the bigger fleets


def test_the_law_cache_gives_the_bits_of_computing_every_neighbour_pair() -> None:
    """tick_terms with a law_cache (the compiled simulator's) against the same call without:
    peers that did not move since an agent's last call lend it their pair weights, peers that
    moved, neighbour sets that change (the agents drive) and more neighbours than the cache
    holds are weighed again. Every output the same, bit for bit; and the weights are read
    from the cache (spoiled, they spoil the next unchanged call)."""
    rng = np.random.default_rng(4)
    n = 30
    p = _fleet(n, rng, local_graph="induced", alpha_bar=1.0)
    cache = kernels.law_cache(n, n - 1)
    small = kernels.law_cache(n, n - 1)
    small = (small[0], small[1][:, :3].copy(), small[2][:, :3].copy(),
             small[3][:, :3, :3].copy())  # holds three neighbours: most agents have more
    peers = rng.uniform(0.0, 4.0, (n, n - 1, 2))
    own = np.column_stack([rng.uniform(0.0, 4.0, (n, 2)), rng.uniform(-3, 3, n)])
    yes = np.ones(n, dtype=bool)
    valid = rng.random((n, n - 1)) < 0.9

    def args() -> tuple:  # λ2 0.9 < ᾱ = 1: β2 < 0, so the pair weights act on τ_c
        return (own, peers, valid, np.zeros((n, 0, 2)), np.full(n, 0.9), p.goals, p.fgain,
                yes, yes, yes, yes, p.no_tau_c, p.no_beta, True, True, *p.kernel_args)

    for t in range(12):
        step = 0.2 if t % 4 == 0 else 1e-3  # neighbour sets change mostly at deliveries
        if t % 4 == 0:  # a delivery: every peer position newer
            peers = peers + rng.normal(0.0, 0.05, peers.shape)
        own = own + np.column_stack([rng.normal(0.0, step, (n, 2)), np.zeros(n)])
        plain = kernels.tick_terms(*args(), kernels.NO_LAW_CACHE)
        np.testing.assert_array_equal(kernels.tick_terms(*args(), cache), plain)
        np.testing.assert_array_equal(kernels.tick_terms(*args(), small), plain)
    cache[3][:] = np.nan  # the same inputs again: a weight read from the cache is NaN
    spoiled = kernels.tick_terms(*args(), cache)
    held = cache[0] > 1
    assert np.any(plain[held, kernels.TAU_C] != 0.0)
    assert np.all(spoiled[held, kernels.TAU_C] != plain[held, kernels.TAU_C])
