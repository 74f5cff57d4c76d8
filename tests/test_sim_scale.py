"""Issue 19, λ2 at scale: a tracked λ2 is the exact one within its certified tolerance.

From TRACK_FROM robots on, each link-state view's λ2 is tracked (agent.core.linkstate,
kernels.tracked_lambda2): last tick's Ritz vectors refined by LOBPCG on the sparse Laplacian
and accepted only under a Temple or Lehmann bound, else solved exactly. On random moving
fleets with views that gain and lose nodes, and on the symmetric grid whose λ2 is double, each
value must lie in [λ2, λ2·(1 + LAMBDA2_TOL)] of numpy's eigvalsh (up to rounding); rows of a
batch are the bits each view's own tracker gives (so `simulate` equals `fiedler agent`); a
split graph is solved exactly; and tracking must actually spare solves where the fleet moves
smoothly, which is what it is for.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from fiedler.agent.cli.common import preflight
from fiedler.agent.config import load_config, parse_config
from fiedler.agent.core import exchange, kernels, linkstate
from fiedler.agent.core.exchange import AgentEstimator
from fiedler.agent.core.graph import lambda2_of_positions, laplacian, weight_matrix
from fiedler.agent.core.linkstate import LAMBDA2_TOL, TRACK_FROM, Lambda2Tracker
from fiedler.agent.core.tick import initial_agent_state
from fiedler.agent.params import agent_params, stage_settings
from fiedler.agent.sim import simulator as sim
from fiedler.agent.sim.scenarios import formation_grid
from hypothesis import given, settings
from hypothesis import strategies as st

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
RHO1, RHO2 = 0.7, 2.3


def _exact(xy: np.ndarray, include: np.ndarray) -> np.ndarray:
    return np.array([lambda2_of_positions(xy[b][include[b]], RHO1, RHO2)
                     if include[b].sum() >= 2 else 0.0 for b in range(xy.shape[0])])


def _assert_certified(lam: np.ndarray, exact: np.ndarray, n: int) -> None:
    rounding = 1e-12 * n
    assert np.all(lam >= exact - rounding), lam - exact  # a Ritz value: never below λ2
    assert np.all(lam <= exact * (1 + LAMBDA2_TOL) + rounding), (lam - exact) / exact


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_robots=st.integers(2, 40), n_views=st.integers(1, 5),
       step_m=st.sampled_from([0.0, 0.001, 0.01, 0.05]))
def test_tracked_lambda2_is_exact_within_its_tolerance_on_random_moving_fleets(
        seed: int, n_robots: int, n_views: int, step_m: float) -> None:
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.0, 1.0 * np.sqrt(n_robots), (n_robots, 2))
    vel = rng.normal(0.0, step_m, pos.shape)
    batch = Lambda2Tracker(n_views, n_robots, RHO1, RHO2)
    own = [Lambda2Tracker(1, n_robots, RHO1, RHO2) for _ in range(n_views)]
    include = np.ones((n_views, n_robots), dtype=bool)
    for _ in range(25):
        pos = pos + vel + rng.normal(0.0, step_m / 4, pos.shape)
        xy = pos[None] + rng.normal(0.0, 0.002, (n_views, n_robots, 2))
        flip = rng.random((n_views, n_robots)) < 0.03  # nodes leave and come back
        include = np.where(flip, ~include, include)
        lam = batch(xy, include)
        _assert_certified(lam, _exact(xy, include), n_robots)
        for b in range(n_views):  # a row of the batch is that view's own tracker
            assert own[b](xy[b:b + 1], include[b:b + 1])[0] == lam[b]


def test_the_double_lambda2_of_a_moving_grid_is_tracked_without_solves() -> None:
    """A square grid's λ2 is double (its x and y modes): Temple's bound cannot separate it,
    Lehmann's for the pair does. Over 200 ticks of a smooth drift with 2 mm of noise, one
    exact solve (the first) and then none, each value certified."""
    rng = np.random.default_rng(7)
    pos = np.array([[0.75 * i, 0.75 * j] for i in range(8) for j in range(8)], float)
    exact0 = np.linalg.eigvalsh(_laplacian(pos))
    assert exact0[2] - exact0[1] < 1e-9  # double, as the test claims
    tracker = Lambda2Tracker(1, 64, RHO1, RHO2)
    include = np.ones((1, 64), dtype=bool)
    for t in range(200):
        xy = (pos + np.array([0.002 * t, 0.001 * t]))[None] + rng.normal(0.0, 0.002, (1, 64, 2))
        lam = tracker(xy, include)
        if t % 20 == 0:
            _assert_certified(lam, _exact(xy, include), 64)
    assert tracker.solves <= 2


def _laplacian(xy: np.ndarray) -> np.ndarray:
    return laplacian(weight_matrix(xy, RHO1, RHO2))


def test_a_split_graph_is_solved_exactly_every_time() -> None:
    rng = np.random.default_rng(3)
    left = rng.uniform(0, 2, (10, 2))
    xy0 = np.concatenate([left, left + np.array([30.0, 0.0])])  # two clusters 28 m apart
    tracker = Lambda2Tracker(1, 20, RHO1, RHO2)
    include = np.ones((1, 20), dtype=bool)
    for t in range(5):
        xy = xy0[None] + 0.001 * t
        lam = tracker(xy, include)
        assert lam[0] == kernels.view_lambda2(xy, include, RHO1, RHO2)[0]
        assert lam[0] <= 1e-9
    assert tracker.solves == 5


def test_a_tracker_weighing_only_the_moved_entries_gives_what_weighing_all_gives(
        monkeypatch) -> None:
    """The last call's graph kept (linkstate.GRAPH_KEPT_MAX): between two deliveries a view
    moves in its own entry alone, at a delivery in all of them, and sometimes not at all. Only
    the moved entries' pairs are weighed again, and an unmoved view returns its last value:
    each value certified against eigvalsh; the bits of a tracker that weighs every pair each
    call until the first unmoved tick (that tracker refines its vectors once more there, so
    from then on the two differ by rounding), the same exact solves, and none for an unmoved
    view."""
    rng = np.random.default_rng(11)
    side = 7
    base = np.array([[0.75 * i, 0.75 * j] for i in range(side) for j in range(side)], float)
    n, views = base.shape[0], 4
    include = np.ones((views, n), dtype=bool)
    include[3, 9] = False  # a view without one robot: its graph is the others'
    kept = Lambda2Tracker(views, n, RHO1, RHO2)
    monkeypatch.setattr(linkstate, "GRAPH_KEPT_MAX", 0)
    again = Lambda2Tracker(views, n, RHO1, RHO2)
    assert kept.state[7].shape == (views, n, n) and again.state[7].shape == (1, 1, 1)
    xy = np.repeat(base[None], views, axis=0)
    for t in range(80):
        still = t % 20 == 7  # never a delivery tick (7, 27, … ≡ 3 mod 4)
        if t % 4 == 1:  # a delivery: every entry newer
            xy = xy + rng.normal(0.0, 0.01, xy.shape)
        elif not still:  # each view's own entry (robot b of view b) alone
            for b in range(views):
                xy[b, b] += rng.normal(0.0, 0.004, 2)
        solves = kept.solves
        lam, every = kept(xy, include), again(xy, include)
        if t < 7:
            np.testing.assert_array_equal(lam, every)
        np.testing.assert_allclose(lam, every, rtol=1e-13, atol=0)
        _assert_certified(lam, _exact(xy, include), n)
        if still:
            assert kept.solves == solves  # nothing moved: the last values, no solve
    assert kept.solves == again.solves and kept.solves < kept.asked / 4


def _grid(side: int, **over: object):
    data = formation_grid(yaml.safe_load((CONFIGS / "formation.yaml").read_text()), side, side)
    data.update(over)
    return parse_config(data)


def test_a_still_fleet_is_solved_while_its_views_fill_in_and_then_never(monkeypatch) -> None:
    cfg = _grid(6, release={"hold_s": 1.0})  # held 100 ticks: nobody moves
    assert len(cfg.robots) >= TRACK_FROM
    made = []
    start = sim._Agents.start

    def keep(*args, **kw):
        agents = start(*args, **kw)
        made.append((agents.tracker, agents.truth))
        return agents

    monkeypatch.setattr(sim._Agents, "start", keep)
    short = sim.simulate(cfg, n_ticks=30)
    res = sim.simulate(cfg, n_ticks=60)
    (early, early_truth), (tracker, truth) = made
    assert not res.released.any()
    assert tracker.asked == 60 * 36
    # Each view is solved when its set of nodes changes (the first few ticks), then tracked.
    assert tracker.solves == early.solves < 36 * 5
    assert truth.solves == early_truth.solves == 1
    exact = lambda2_of_positions(res.pose[0, :, :2], RHO1, RHO2)
    np.testing.assert_allclose(res.lambda2, exact, rtol=LAMBDA2_TOL, atol=0)
    assert short.lambda2_hat.shape[0] == 30


def test_the_grid_of_a_hundred_is_formation_with_a_hundred_robots() -> None:
    cfg = _grid(10)
    preflight(cfg, "formation_grid(10, 10)")  # what every command checks before it starts
    base = load_config(CONFIGS / "formation.yaml")
    assert len(cfg.robots) == 100 and cfg.duration_s == 30.0
    assert cfg.estimator.kind == "linkstate" and cfg.control == base.control
    xy = np.array([[r.start.x, r.start.y] for r in cfg.robots])
    goals = np.array([r.goal for r in cfg.robots])
    np.testing.assert_allclose(np.linalg.norm(goals - xy, axis=1), 0.3)
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + 9 * np.eye(100)
    assert d.min() == pytest.approx(0.75)


def test_the_numpy_loop_is_the_experiment_simulate_runs() -> None:
    """bench/numpy_loop.py, the yardstick of simulate's speed, runs formation as simulate
    does: the same poses to 1e-6 m and λ2 of each view to 1e-9 over 5 s."""
    path = Path(__file__).resolve().parents[1] / "bench" / "numpy_loop.py"
    spec = importlib.util.spec_from_file_location("numpy_loop", path)
    loop = importlib.util.module_from_spec(spec)
    sys.modules["numpy_loop"] = loop  # its dataclass looks its module up there
    spec.loader.exec_module(loop)
    cfg = load_config(CONFIGS / "formation.yaml").with_overrides(duration_s=5.0)
    mine, ref = loop.run(cfg), sim.simulate(cfg)
    np.testing.assert_allclose(mine.pose, ref.pose, rtol=0, atol=1e-6)
    np.testing.assert_allclose(mine.lambda2[1:], ref.lambda2_hat[1:], rtol=0, atol=1e-9)
    assert ref.released[1:].all() and not ref.released[0].any()


FIELDS = ("pose", "lambda2", "d_min", "lambda2_hat", "released", "command", "health",
          "final_pose")


def test_the_batched_simulator_tracks_each_view_as_the_agent_process_does() -> None:
    """`simulate`'s batched views and the per-agent engine (each agent its own
    AgentEstimator, as in `fiedler agent`) give the same run, bit for bit, while tracking."""
    cfg = _grid(6, sim={"pose_noise_m": 0.002})
    a = sim.simulate(cfg, n_ticks=80)
    b = sim.simulate(cfg, engine="per-agent", n_ticks=80)
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_a_tracked_run_stays_with_the_exactly_solved_one(monkeypatch) -> None:
    cfg = _grid(6)
    a = sim.simulate(cfg, n_ticks=150)
    monkeypatch.setattr(sim, "TRACK_FROM", 10**6)  # every view and the truth solved exactly
    b = sim.simulate(cfg, n_ticks=150)
    assert a.released[-1].all() and b.released[-1].all()
    np.testing.assert_allclose(a.lambda2_hat, b.lambda2_hat, rtol=2 * LAMBDA2_TOL, atol=1e-12)
    np.testing.assert_allclose(a.pose, b.pose, rtol=0, atol=1e-6)


def test_yangs_audit_tracks_the_reference_lambda2_of_a_large_view(monkeypatch) -> None:
    """The audit's reference (λ2 of the agent's link-state view) is tracked as link state's is:
    within the certified tolerance of eigvalsh, with the exact solve only at the first tick.
    (Formation's six robots, tracked as from TRACK_FROM: the Yang gains of formation.yaml are
    validated for its six, not for a 36-robot grid.)"""
    monkeypatch.setattr(exchange, "TRACK_FROM", 6)
    cfg = load_config(CONFIGS / "formation.yaml").with_overrides(
        "test", estimator={"kind": "yang", "audit": True}, state_every=1)
    rid = cfg.robot_ids[0]
    params = agent_params(cfg, rid)
    stage = AgentEstimator(params, cfg.robot_ids, stage_settings(cfg),
                           initial_agent_state(params, cfg.seed).est)
    assert stage.tracker is not None
    base = np.array([[r.start.x, r.start.y] for r in cfg.robots])
    rng = np.random.default_rng(2)
    for k in range(40):
        stage.view.xy[0] = base + np.array([0.001 * k, 0.0]) + rng.normal(0.0, 0.002, base.shape)
        stage.view.stamp[0] = k
        own = stage.view.xy[0, stage.index[rid]]
        stage.step(k, (float(own[0]), float(own[1])), frozenset(), False)
        exact = lambda2_of_positions(stage.view.xy[0], RHO1, RHO2)
        _assert_certified(np.array([stage.lam_view]), np.array([exact]), 6)
    assert stage.tracker.solves == 1


def test_a_tracker_keeping_its_references_weights_gives_the_same_bits(monkeypatch) -> None:
    """The reference's pair weights kept (linkstate.REF_WEIGHTS_MAX) or computed again from its
    positions each call: the same λ2, bit for bit, and the same exact solves."""
    rng = np.random.default_rng(5)
    side = 7
    base = np.array([[0.75 * i, 0.75 * j] for i in range(side) for j in range(side)], float)
    n = base.shape[0]
    include = np.ones((3, n), dtype=bool)
    include[2, 5] = False
    kept = Lambda2Tracker(3, n, RHO1, RHO2)
    monkeypatch.setattr(linkstate, "REF_WEIGHTS_MAX", 0)
    again = Lambda2Tracker(3, n, RHO1, RHO2)
    assert kept.ref_w.shape == (3, n, n) and again.ref_w.shape == (1, 1, 1)
    for t in range(60):
        xy = base[None] + 0.004 * t * rng.normal(size=(3, n, 2)) * (t % 7 != 0)
        np.testing.assert_array_equal(kept(xy, include), again(xy, include))
    assert kept.solves == again.solves and kept.solves < kept.asked
