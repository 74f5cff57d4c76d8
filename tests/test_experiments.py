"""Closed loop: reference simulator, unicycles, estimated λ2 (docs/maths.md §7 C1–C8).

Every shipped experiment is simulated once per module (cached) and checked against what the
paper describes; plus random feasible/infeasible formations, the printed-IV.20-sign negative
test, the two simulator engines, and oracle / noise / delay / loss options.
"""

from __future__ import annotations

import copy
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from fiedler.agent.config import load_config, parse_config
from fiedler.agent.core.graph import lambda2_of_positions
from fiedler.agent.params import fleet_params
from fiedler.agent.sim.scenarios import random_case
from fiedler.agent.sim.simulator import SimResult, simulate

pytestmark = pytest.mark.slow

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
SHIPPED = sorted(p.stem for p in CONFIGS.glob("*.yaml"))


@cache
def run(name: str) -> SimResult:
    return simulate(load_config(CONFIGS / f"{name}.yaml"))


def test_every_expected_experiment_is_shipped():
    expected = {
        "formation",
        "dragged",
        "table_v1_exp1",
        "table_v1_exp3",
        "section3_logdet",
        "remark2_disconnected",
    }
    assert expected <= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_experiment_stays_connected_and_collision_free(name):
    res = run(name)
    cfg = res.config
    assert np.all(np.isfinite(res.lambda2)) and np.all(np.isfinite(res.final_pose))
    assert res.lambda2.min() > 0.0, res.lambda2.min()
    # a margin far above round-off: a barrier that merely delays disconnection would not pass
    assert res.lambda2.min() > 0.1
    assert res.d_min.min() > cfg.control.r, res.d_min.min()


def test_formation_experiment_reaches_the_hexagon():
    res = run("formation")
    errors = res.formation_errors()
    assert max(errors.values()) < 0.05, errors
    assert res.lambda2.min() > res.config.control.alpha_bar  # connectivity term never needed
    # λ2 is allowed to decrease (3.59 → 2.01), below the maximum possible 6
    assert res.lambda2[0] == pytest.approx(3.594, abs=0.01)
    assert res.lambda2[-1] == pytest.approx(2.007, abs=0.01)
    # link state releases once every view is complete (issue 18: it moves at once), every
    # robot within 0.1 s
    assert res.config.release.hold_s is None
    moving = np.abs(res.command).max(axis=-1) > 0.0  # (T, N)
    assert moving[: int(0.1 * res.config.rate_hz)].any(axis=0).all()


def test_table_v1_keeps_the_papers_release_at_9_s():
    res = run("table_v1_exp1")
    hold = int(9.0 * res.config.rate_hz)
    assert np.all(res.command[: hold - 1] == 0.0)  # the paper's robots held still ~9 s
    assert np.abs(res.command[hold + 1]).max() > 0.0


def test_dragged_robot_4_waits_until_lambda2_falls_below_alpha_bar():
    res = run("dragged")
    alpha = res.config.control.alpha_bar
    first_below = int(np.argmax(res.lambda2 < alpha))
    assert res.lambda2[first_below] < alpha and first_below > 0
    disp = res.displacement(4)
    assert disp[:first_below].max() < 0.01  # < 1 cm before λ2 < ᾱ
    assert disp[-1] > 1.0  # and then it is dragged along (≈ 2.6 m)
    assert res.lambda2[0] > 4.0  # "initial connectivity is high, λ2 > 4"
    assert res.lambda2.min() > 0.5  # "the minimum value of λ2 is above 0.5"
    # goals are infeasible for ᾱ = 1: residual errors of 0.2–0.3 m are the paper's maths
    errors = [e for rid, e in res.formation_errors().items() if rid != 4]
    assert 0.05 < max(errors) < 0.5


def test_connectivity_only_column_exp3_regulates_lambda2_into_alpha_band():
    res = run("table_v1_exp3")
    alpha = res.config.control.alpha_bar
    assert res.lambda2[0] < alpha  # it starts sparse
    # β2 vanishes at λ̂2 = ᾱ, so ᾱ is approached asymptotically from below (measured
    # 1 − 2.4e-10): allow 1e-6 of it, far less than any physical meaning
    assert alpha - 1e-6 <= res.lambda2[-1] <= alpha + 0.05
    # and motion has stopped (Proposition IV.3's set E)
    assert np.abs(res.command[-100:, :, 0]).max() < 0.01


def test_column_exp1_aggregates_to_lambda2_above_5():
    res = run("table_v1_exp1")
    assert res.lambda2[0] < 0.5
    assert res.lambda2.max() > 5.0
    assert res.lambda2[-1] < 6.0  # 6 is geometrically impossible with r = 0.4, ρ1 = 0.7


def test_section3_logdet_pulls_every_robot_inside_rho1_of_robot_1():
    res = run("section3_logdet")
    rho1 = res.config.control.rho1
    xy = res.final_pose[:, :2]
    dist = np.hypot(*(xy - xy[res.index(1)]).T)
    assert dist.max() <= rho1  # measured ≈ 0.16 m with ρ1 = 0.2 m
    assert res.lambda2[-1] == pytest.approx(5.0, abs=1e-3)  # complete graph, all weights 1
    k1 = res.index(1)
    assert np.all(res.pose[:, k1, :2] == res.pose[0, k1, :2])  # robot 1 is pinned


def test_remark2_disconnected_goals_never_disconnect_the_team():
    res = run("remark2_disconnected")
    cfg = res.config
    goals = np.array([cfg.robot(r).goal for r in cfg.robot_ids])
    assert lambda2_of_positions(goals, cfg.control.rho1, cfg.control.rho2) < 1e-9  # truly
    assert res.lambda2.min() > 0.3
    assert max(res.formation_errors().values()) > 1.0  # the barrier wins over the formation


def test_printed_iv20_sign_makes_the_formation_experiment_fail():
    cfg = load_config(CONFIGS / "formation.yaml")
    res = simulate(cfg, params=fleet_params(cfg).with_printed_iv20_sign())
    failed_connectivity = res.lambda2.min() < 1e-3
    collided = res.d_min.min() <= cfg.control.r
    large_error = max(res.formation_errors().values()) > 0.5
    assert failed_connectivity or collided or large_error
    assert large_error  # measured: λ2 → 0, d_min ≈ 1 mm, error ≈ 9.6 m


# ---------------------------------------------------------------------------------------------
# random feasible and infeasible formations


@pytest.mark.parametrize(
    ("seed", "feasible"), [(s, True) for s in range(10)] + [(s, False) for s in range(10, 20)]
)
def test_random_formations_stay_connected_and_collision_free(seed, feasible):
    cfg = parse_config(random_case(seed, feasible))
    res = simulate(cfg)
    assert res.lambda2.min() > 0.0, res.lambda2.min()
    assert res.d_min.min() > cfg.control.r, res.d_min.min()
    if feasible:
        assert max(res.formation_errors().values()) < 0.05
    else:
        assert max(res.formation_errors().values()) > 1.0  # goals really were out of reach


# ---------------------------------------------------------------------------------------------
# simulator engines and options


def test_batched_and_per_agent_engines_agree():
    cfg = load_config(CONFIGS / "formation.yaml").with_overrides(release={"hold_s": 2.0})
    a = simulate(cfg, engine="batched", n_ticks=600)
    b = simulate(cfg, engine="per-agent", n_ticks=600)
    assert a.released[-1].all()  # the compared run includes motion
    assert np.abs(a.pose[-1] - a.pose[0]).max() > 0.1
    np.testing.assert_allclose(b.pose, a.pose, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.lambda2_hat, a.lambda2_hat, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.command, a.command, rtol=0, atol=1e-9)


def test_simulation_is_deterministic_for_a_seed():
    cfg = load_config(CONFIGS / "formation.yaml").with_overrides(
        sim={"pose_noise_m": 0.002, "loss_probability": 0.1}
    )
    a = simulate(cfg, n_ticks=400)
    b = simulate(cfg, n_ticks=400)
    np.testing.assert_array_equal(a.pose, b.pose)
    c = simulate(cfg.with_overrides(seed=cfg.seed + 1), n_ticks=400)
    assert np.abs(c.lambda2_hat - a.lambda2_hat).max() > 1e-6


SIM_OPTIONS = {
    "oracle": {"oracle": True},
    "pose noise": {"pose_noise_m": 0.003, "pose_noise_rad": 0.01},
    "delay 1 tick": {"delay_ticks": 1},
    "loss 20 %": {"loss_probability": 0.2},
    "noise and delay": {"pose_noise_m": 0.002, "delay_ticks": 1},
}


@pytest.mark.parametrize("option", list(SIM_OPTIONS))
def test_simulator_options_run_and_stay_safe(option):
    base = load_config(CONFIGS / "formation.yaml")
    # a 2 s hold, so that the oracle's release on the hold time alone can be seen
    release = {"hold_s": 2.0} if option == "oracle" else {}
    cfg = base.with_overrides(sim=copy.deepcopy(SIM_OPTIONS[option]), release=release)
    res = simulate(cfg)
    assert res.lambda2.min() > 0.5
    assert res.d_min.min() > cfg.control.r
    assert max(res.formation_errors().values()) < 0.1
    if option == "oracle":
        # oracle robots release on the hold time alone and never look at λ̂
        hold = int(round(cfg.hold_s * cfg.rate_hz))
        assert not res.released[hold - 2].any() and res.released[hold].all()


class _DiagLog:
    """Collects the per-robot diagnostics the simulator logs (SimLog protocol)."""

    def __init__(self) -> None:
        self.n_neighbors: dict[tuple[float, int], int] = {}

    def event(self, *args, **kwargs) -> None: ...

    def ticks(self, block) -> None:
        for i, t in enumerate(block.t):
            for k, rid in enumerate(block.ids):
                self.n_neighbors[(round(float(t), 6), rid)] = int(
                    block.diagnostics["n_neighbors"][i, k])


def test_neighbour_information_is_one_tick_old():
    # frame 0: nobody has published yet, so every robot ticks with no neighbours; from frame 1
    # on each robot uses what its peers published after their previous tick
    cfg = load_config(CONFIGS / "formation.yaml")
    log = _DiagLog()
    simulate(cfg, log=log, n_ticks=3)
    assert all(log.n_neighbors[(0.0, r)] == 0 for r in cfg.robot_ids)
    assert all(log.n_neighbors[(0.01, r)] == 5 for r in cfg.robot_ids)  # all within ρ2
