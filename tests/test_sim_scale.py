"""Issue 19, λ2 at scale: simulate's shared solves give each agent the λ2 of its own view.

agent.sim.shared solves each distinct link-state graph once (and not again while it is
unchanged from the last call). On random moving fleets, whose views share some graphs and
not others, every agent's λ2 must be the bits `kernels.view_lambda2` gives for its view alone
(what `fiedler agent` computes) and equal numpy's eigvalsh to ~1e-12; the stage's complete
flags and health bits must be `kernels.linkstate_estimate`'s. A whole simulation with the
shared solver equals one where every view is solved on its own, bit for bit, with and
without delay, loss and noise; and a still fleet costs one solve a tick, then none.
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
from fiedler.agent.core import kernels
from fiedler.agent.core.graph import lambda2_of_positions
from fiedler.agent.sim import shared as shared_mod
from fiedler.agent.sim import simulator as sim
from fiedler.agent.sim.scenarios import formation_grid
from fiedler.agent.sim.shared import SharedLambda2, linkstate_estimate
from hypothesis import given, settings
from hypothesis import strategies as st

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
RHO1, RHO2 = 0.7, 2.3


def _moving_views(seed: int, n_robots: int, n_views: int, ticks: int):
    """Views of a random fleet over `ticks` ticks: a random walk of the positions; each view
    copies one of a few sources (so some views share a graph), with random stale entries."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.0, 1.2 * np.sqrt(n_robots), (n_robots, 2))
    stamp = np.zeros((n_views, n_robots), dtype=np.int64)
    for t in range(ticks):
        moved = rng.random(n_robots) < 0.5  # some robots still this tick
        pos = pos + moved[:, None] * rng.normal(0.0, 0.05, pos.shape)
        sources = rng.integers(0, max(1, n_views // 2), n_views)
        xy = np.repeat(pos[None], n_views, axis=0)
        xy += rng.normal(0.0, 0.01, xy.shape)[sources] * (rng.random(n_views) < 0.5)[:, None,
                                                                                    None]
        stamp = np.where(rng.random((n_views, n_robots)) < 0.7, t, stamp)
        stamp[rng.random((n_views, n_robots)) < 0.05] = -1
        yield t, xy, stamp


@settings(max_examples=60)
@given(seed=st.integers(0, 2**32 - 1), n_robots=st.integers(2, 14), n_views=st.integers(1, 9),
       max_age=st.integers(0, 3))
def test_shared_lambda2_equals_each_views_own_solve_on_random_moving_fleets(
        seed: int, n_robots: int, n_views: int, max_age: int) -> None:
    solve = SharedLambda2(RHO1, RHO2)
    released = np.random.default_rng(seed).random(n_views) < 0.5
    with pytest.MonkeyPatch.context() as m:
        m.setattr(shared_mod, "SHARE_FROM", 0)  # share at every size
        for t, xy, stamp in _moving_views(seed, n_robots, n_views, ticks=6):
            _check_stage(solve, xy, stamp, t, max_age, released)
    assert solve.solved <= solve.asked


def _check_stage(solve, xy, stamp, t, max_age, released) -> None:
    truth = xy[0] + 0.001
    lam, complete, health, lam_truth = linkstate_estimate(
        solve, xy, stamp, t, max_age, released, 1e-6, 16, 32, truth)
    assert lam_truth == kernels.view_lambda2(truth[None], np.ones((1, len(truth)), bool),
                                             RHO1, RHO2)[0]
    ref_lam, ref_complete, ref_health = kernels.linkstate_estimate(
        xy, stamp, t, max_age, RHO1, RHO2, released, 1e-6, 16, 32)
    np.testing.assert_array_equal(lam, ref_lam)  # bit for bit
    np.testing.assert_array_equal(complete, ref_complete)
    np.testing.assert_array_equal(health, ref_health)
    include = (stamp != -1) & (t - stamp <= max_age)
    for b in range(xy.shape[0]):
        nodes = xy[b][include[b]]
        exact = lambda2_of_positions(nodes, RHO1, RHO2) if len(nodes) >= 2 else 0.0
        assert lam[b] == pytest.approx(exact, rel=1e-12, abs=1e-12 * len(nodes))


def test_equal_graphs_are_solved_once_and_an_unchanged_graph_not_again() -> None:
    rng = np.random.default_rng(4)
    pos = rng.uniform(0, 3, (8, 2))
    xy = np.repeat(pos[None], 5, axis=0)
    include = np.ones((5, 8), dtype=bool)
    include[4, 3] = False
    xy[4, 3] = 99.0  # what a left-out entry holds does not matter
    xy[3, 3] = 99.0  # ... and a graph with it is another graph
    solve = SharedLambda2(RHO1, RHO2)
    lam = solve(xy, include)
    assert solve.solved == 3 and solve.asked == 5
    np.testing.assert_array_equal(lam, kernels.view_lambda2(xy, include, RHO1, RHO2))
    again = solve(xy.copy(), include.copy())
    assert solve.solved == 3  # nothing new
    np.testing.assert_array_equal(again, lam)


def _unshared(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every view solved on its own (the simulator before the shared solver)."""
    def each(self, xy, include):
        self.asked += xy.shape[0]
        self.solved += xy.shape[0]
        return kernels.view_lambda2(np.ascontiguousarray(xy), include, self.rho1, self.rho2)
    monkeypatch.setattr(shared_mod.SharedLambda2, "__call__", each)


FIELDS = ("pose", "lambda2", "d_min", "lambda2_hat", "released", "command", "health",
          "final_pose")


@pytest.mark.parametrize("sim_over", [
    {},
    {"delay_ticks": 3, "loss_probability": 0.2, "pose_noise_m": 0.005},
    {"oracle": True},
])
def test_a_simulation_with_shared_solves_is_the_one_without(monkeypatch, sim_over) -> None:
    cfg = load_config(CONFIGS / "formation.yaml")
    if sim_over:
        cfg = cfg.with_overrides("test", sim=sim_over)
    monkeypatch.setattr(shared_mod, "SHARE_FROM", 0)  # formation's 6 views shared too
    a = sim.simulate(cfg, n_ticks=400, fleet_every=3)
    with monkeypatch.context() as m:
        _unshared(m)
        b = sim.simulate(cfg, n_ticks=400, fleet_every=3)
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_a_moving_grid_with_shared_solves_is_the_one_without(monkeypatch) -> None:
    cfg = _grid(5)  # 25 robots, released at once: every view its own graph but some
    a = sim.simulate(cfg, n_ticks=60)
    _unshared(monkeypatch)
    b = sim.simulate(cfg, n_ticks=60)
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def _grid(side: int, **over: object):
    data = formation_grid(yaml.safe_load((CONFIGS / "formation.yaml").read_text()), side, side)
    data.update(over)
    return parse_config(data)


def test_a_still_fleet_costs_one_solve_then_none(monkeypatch) -> None:
    cfg = _grid(4, release={"hold_s": 1.0})  # held 100 ticks: nobody moves
    solvers = []
    start = sim._Agents.start

    def keep(*args, **kw):
        agents = start(*args, **kw)
        solvers.append(agents.shared)
        return agents

    monkeypatch.setattr(sim._Agents, "start", keep)
    sim.simulate(cfg, n_ticks=10)
    res = sim.simulate(cfg, n_ticks=60)
    early, solver = solvers
    assert not res.released.any()
    assert solver.asked == 60 * 17  # 16 views and the true positions a tick
    # The views fill in over the first few ticks (each a new graph); from then on the 16 views
    # and the truth are one graph, solved once, and then not again.
    assert solver.solved == early.solved < 17 * 5
    assert np.all(np.diff(res.lambda2) == 0)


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
