"""The per-agent tick (agent.tick) and config validation (agent.config)."""

from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from fiedler.agent.config import ConfigError, load_config, parse_config
from fiedler.agent.core.estimator import EstimatorGainError
from fiedler.agent.core.tick import (
    AgentState,
    agent_tick,
    fleet_tick,
    initial_agent_state,
)
from fiedler.agent.params import agent_params, fleet_params

BASE = {
    "name": "tick-test",
    "robots": [
        {"id": 1, "start": {"x": 0.0, "y": 0.0}, "goal": [1.0, 0.5]},
        {"id": 2, "start": {"x": 1.2, "y": 0.0}, "goal": [2.0, 0.0]},
        {"id": 3, "start": {"x": 0.4, "y": 1.1}, "goal": [0.0, 1.5]},
        {"id": 4, "start": {"x": -0.9, "y": 0.6}},
    ],
    "release": {"hold_s": 2.0, "window_s": 1.0},
    "seed": 7,
}


def make_cfg(**overrides):
    data = copy.deepcopy(BASE)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    return parse_config(data)


def start_pose(cfg, rid):
    s = cfg.robot(rid).start
    return np.array([s.x, s.y, s.theta])


def lockstep(cfg, n_ticks, *, override=None, poses=None):
    """Every robot runs agent_tick on static poses with the others' one-tick-old estimates."""
    ids = cfg.robot_ids
    params = {rid: agent_params(cfg, rid) for rid in ids}
    states = {rid: initial_agent_state(params[rid], cfg.seed) for rid in ids}
    poses = {rid: start_pose(cfg, rid) for rid in ids} if poses is None else poses
    published = {rid: states[rid].est[0].copy() for rid in ids}
    history = []
    for _ in range(n_ticks):
        outs = {}
        for rid in ids:
            peers = [j for j in ids if j != rid]
            outs[rid] = agent_tick(
                poses[rid],
                np.array(peers),
                np.array([poses[j][:2] for j in peers]),
                np.array([published[j] for j in peers]),
                params[rid],
                states[rid],
                override,
            )
        for rid in ids:
            states[rid] = outs[rid].state
            published[rid] = outs[rid].est
        history.append(outs)
    return history, states, params


# ---------------------------------------------------------------------------------------------
# robustness to bad inputs


def released_agent(cfg, rid=1):
    """An agent that has passed its release (oracle: hold time only)."""
    history, states, params = lockstep(cfg, 201, override=1.5)
    assert history[-1][rid].diag.released
    return params[rid], states[rid]


def peers_of(cfg, rid):
    peers = [j for j in cfg.robot_ids if j != rid]
    xy = np.array([start_pose(cfg, j)[:2] for j in peers])
    est = np.random.default_rng(rid).uniform(-0.5, 0.5, (len(peers), 5))
    return np.array(peers), xy, est


def test_nan_own_pose_commands_zero_and_freezes_the_estimator():
    cfg = make_cfg()
    params, state = released_agent(cfg)
    ids, xy, est = peers_of(cfg, 1)
    ok = agent_tick(start_pose(cfg, 1), ids, xy, est, params, state, 0.5)
    assert ok.v != 0.0 or ok.omega != 0.0  # it would move with a good pose
    for bad in ([math.nan, 0.0, 0.0], [0.0, 0.0, math.nan], [math.inf, 1.0, 0.0]):
        out = agent_tick(np.array(bad), ids, xy, est, params, state, 0.5)
        assert (out.v, out.omega) == (0.0, 0.0)
        np.testing.assert_array_equal(out.est, state.est[0])
        assert not out.diag.pose_ok
        assert np.all(np.isfinite(out.est))


@pytest.mark.parametrize(
    "corrupt",
    [
        ("xy", 0, math.nan),
        ("xy", 1, math.inf),
        ("est", 0, math.nan),
        ("est", 2, -math.inf),
    ],
)
def test_non_finite_peer_data_is_ignored(corrupt):
    cfg = make_cfg()
    params, state = released_agent(cfg)
    ids, xy, est = peers_of(cfg, 1)
    kind, col, value = corrupt
    bad_xy, bad_est = xy.copy(), est.copy()
    (bad_xy if kind == "xy" else bad_est)[1, col] = value  # peer 3 is within ρ2 of robot 1
    with_bad = agent_tick(start_pose(cfg, 1), ids, bad_xy, bad_est, params, state)
    keep = [0, 2]
    without = agent_tick(start_pose(cfg, 1), ids[keep], xy[keep], est[keep], params, state)
    assert with_bad.v == pytest.approx(without.v, abs=1e-12)
    assert with_bad.omega == pytest.approx(without.omega, abs=1e-12)
    np.testing.assert_allclose(with_bad.est, without.est, rtol=0, atol=1e-12)
    assert with_bad.diag.n_neighbors == without.diag.n_neighbors
    # and the corrupt peer did matter when it was clean (so the test can fail)
    full = agent_tick(start_pose(cfg, 1), ids, xy, est, params, state)
    assert np.max(np.abs(full.est - without.est)) > 1e-6


def test_mismatched_peer_arrays_are_rejected():
    cfg = make_cfg()
    params = agent_params(cfg, 1)
    state = initial_agent_state(params, 0)
    with pytest.raises(ValueError, match="peer arrays disagree"):
        agent_tick(np.zeros(3), np.array([2, 3]), np.zeros((1, 2)), np.zeros((2, 5)), params, state)


# ---------------------------------------------------------------------------------------------
# release


def test_not_released_before_the_hold_time_even_when_settled():
    cfg = make_cfg()
    hold_ticks = int(cfg.release.hold_s * cfg.rate_hz)
    history, _, _ = lockstep(cfg, hold_ticks - 1, override=1.5)  # oracle: hold time only
    for outs in history:
        for out in outs.values():
            assert not out.diag.released
            assert (out.v, out.omega) == (0.0, 0.0)
    history, _, _ = lockstep(cfg, hold_ticks, override=1.5)
    assert all(out.diag.released for out in history[-1].values())


def test_estimator_mode_waits_for_the_settling_window_and_neighbour_agreement():
    cfg = make_cfg(release={"hold_s": 0.5, "window_s": 1.0, "tolerance": 0.01})
    history, _, _ = lockstep(cfg, 1500)
    first = {}
    for n, outs in enumerate(history):
        for rid, out in outs.items():
            if out.diag.released and rid not in first:
                first[rid] = n
                # at release: settled (< 1 % spread over the last second) and agrees with peers
                window = [history[m][rid].diag.lambda2_hat for m in range(n - 99, n + 1)]
                assert max(window) - min(window) <= 0.01 * abs(out.diag.lambda2_hat) + 1e-12
                lam_k = out.diag.lambda2_hat
                for j in cfg.robot_ids:  # every peer is within ρ2 here, so all must agree
                    if j != rid:
                        lam_j = history[n - 1][j].diag.lambda2_hat  # what k received
                        assert abs(lam_j - lam_k) <= 0.01 * abs(lam_k) + 1e-12
            if not out.diag.released:
                assert (out.v, out.omega) == (0.0, 0.0)
    assert set(first) == set(cfg.robot_ids), first  # everyone is released eventually
    assert min(first.values()) >= 99  # not before the window is full, however short the hold
    # at release the estimate is within a few per cent of the true λ2
    from fiedler.agent.core.graph import lambda2_of_positions

    xy = np.array([start_pose(cfg, r)[:2] for r in cfg.robot_ids])
    lam2 = lambda2_of_positions(xy, cfg.control.rho1, cfg.control.rho2)
    for rid, n in first.items():
        assert history[n][rid].diag.lambda2_hat == pytest.approx(lam2, rel=0.03)


def test_release_is_latched():
    cfg = make_cfg()
    params, state = released_agent(cfg)
    ids, xy, est = peers_of(cfg, 1)
    out = agent_tick(start_pose(cfg, 1), ids, xy, est, params, state, None)  # no override now
    assert out.diag.released


def test_a_diverged_estimator_restarts_and_the_robot_stops_until_it_resettles():
    """Too much message delay can blow the estimator up (docs/maths.md §1.5): never stay stuck
    on NaN, never move on it."""
    cfg = make_cfg()
    params, state = released_agent(cfg)
    ids, xy, est = peers_of(cfg, 1)
    broken = dataclasses.replace(state, est=np.full_like(state.est, np.inf))
    out = agent_tick(start_pose(cfg, 1), ids, xy, est, params, broken)
    assert out.diag.estimator_reset
    assert (out.v, out.omega) == (0.0, 0.0)
    assert not out.diag.released
    assert np.all(np.isfinite(out.est)) and out.est[0] != 0.0
    healthy = agent_tick(start_pose(cfg, 1), ids, xy, est, params, state)
    assert not healthy.diag.estimator_reset


def test_after_release_the_command_moves_towards_the_goal():
    cfg = make_cfg()
    params, state = released_agent(cfg)
    ids, xy, est = peers_of(cfg, 1)
    goal = np.array(cfg.robot(1).goal)
    for theta in (0.0, 0.3, -0.3, 2.5):  # facing roughly towards the goal, or away
        pose = start_pose(cfg, 1)
        pose[2] = theta
        out = agent_tick(pose, ids, xy, est, params, state, 2.0)  # λ2 ≥ ᾱ: no connectivity
        heading = np.array([math.cos(theta), math.sin(theta)])
        to_goal = goal - pose[:2]
        assert out.v * (heading @ to_goal) >= 0.0  # forward if facing it, reverse never away
        if heading @ to_goal > 0.8 * np.linalg.norm(to_goal):
            assert out.v > 0.0
        # and it turns towards the goal heading
        e = math.atan2(
            math.sin(theta - math.atan2(*to_goal[::-1])),
            math.cos(theta - math.atan2(*to_goal[::-1])),
        )
        assert out.omega * e <= 0.0


def test_pinned_and_goal_less_robots():
    data = copy.deepcopy(BASE)
    data["robots"][0]["pinned"] = True
    cfg = parse_config(data)
    history, _, _ = lockstep(cfg, 202, override=0.3)  # λ2 < ᾱ: connectivity active
    assert (history[-1][1].v, history[-1][1].omega) == (0.0, 0.0)  # pinned holds still
    d4 = history[-1][4].diag
    assert d4.tau_f == (0.0, 0.0)  # robot 4 has no goal: no formation term
    assert d4.beta2 < 0.0 and math.hypot(*d4.tau_c) > 0.0


# ---------------------------------------------------------------------------------------------
# batched fleet_tick ≡ per-agent agent_tick


@pytest.mark.parametrize("seed", range(5))
def test_fleet_tick_equals_agent_tick_for_every_agent(seed):
    rng = np.random.default_rng(seed)
    n = 6
    data = copy.deepcopy(BASE)
    data["robots"] = [
        # starts on a line 0.6 m apart: a valid start state (the tick is fed random poses)
        {"id": i + 1, "start": {"x": 0.6 * i, "y": 0.0}, "goal": list(rng.uniform(-2, 2, 2))}
        for i in range(n)
    ]
    data["robots"][2].pop("goal")
    cfg = parse_config(data)
    fleet = fleet_params(cfg)
    ids = cfg.robot_ids
    pose = np.column_stack([rng.uniform(-1.5, 1.5, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
    peer_xy = rng.uniform(-2.0, 2.0, (n, n - 1, 2))
    peer_est = rng.uniform(-1.0, 1.0, (n, n - 1, 5))
    valid = rng.random((n, n - 1)) > 0.2
    released = rng.random(n) > 0.3
    est0 = rng.uniform(-1.0, 1.0, (n, 5))
    hist0 = rng.uniform(0.5, 0.6, (n, fleet.window_ticks))
    state = AgentState(est=est0, released=released, hist=hist0, ticks=500,
                       n_new=np.full(n, 500))
    override = None if seed % 2 == 0 else rng.uniform(0.1, 3.0, n)
    out = fleet_tick(pose, peer_xy, peer_est, valid, fleet, state, override)
    for k, rid in enumerate(ids):
        params_k = agent_params(cfg, rid)
        st_k = AgentState(
            est=est0[k : k + 1], released=released[k : k + 1], hist=hist0[k : k + 1], ticks=500,
            n_new=np.full(1, 500),
        )
        peer_ids = np.array([j for j in ids if j != rid])[valid[k]]
        o = agent_tick(
            pose[k],
            peer_ids,
            peer_xy[k][valid[k]],
            peer_est[k][valid[k]],
            params_k,
            st_k,
            None if override is None else float(override[k]),
        )
        assert o.v == pytest.approx(out.v[k], abs=1e-12)
        assert o.omega == pytest.approx(out.omega[k], abs=1e-12)
        np.testing.assert_allclose(o.est, out.state.est[k], rtol=0, atol=1e-12)
        assert o.diag.released == out.diag.released[k]
        assert o.diag.n_neighbors == out.diag.n_neighbors[k]
        np.testing.assert_allclose(o.diag.tau, out.diag.tau[k], rtol=1e-12, atol=1e-12)
    assert np.any(out.v != 0.0)  # the comparison covered moving robots


# ---------------------------------------------------------------------------------------------
# config errors name the file and the field


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "experiment.yaml"
    p.write_text(text, encoding="utf-8")
    return p


GOOD_YAML = """\
name: t
robots:
  - {id: 1, start: {x: 0.0, y: 0.0}}
  - {id: 2, start: {x: 1.0, y: 0.0}}
"""


def test_a_good_yaml_file_loads(tmp_path):
    cfg = load_config(write(tmp_path, GOOD_YAML))
    assert cfg.robot_ids == [1, 2]


@pytest.mark.parametrize(
    ("text", "field"),
    [
        (GOOD_YAML + "control: {rho1: 0.7, rho2: [2.3\n", "line"),  # broken YAML: where
        (GOOD_YAML + "control: {k_c: 1.0, kc_typo: 2.0}\n", "control.kc_typo"),
        (GOOD_YAML + "control: {k_f: fast}\n", "control.k_f"),
        (GOOD_YAML + "duration_s: -1\n", "duration_s"),
        (GOOD_YAML + "control: {rho1: 2.3, rho2: 0.7}\n", "rho1"),
        (GOOD_YAML + "control: {rho1: 1.0, rho2: 1.0}\n", "rho1"),
        (GOOD_YAML + "control: {r: 0.8, R: 0.7}\n", "r (0.8) must be < R"),
        (GOOD_YAML.replace("id: 2", "id: 1"), "robot ids must be unique"),
        (GOOD_YAML + "estimator: {substeps: 1.5}\n", "estimator.substeps"),
        ("- just\n- a list\n", "mapping"),
    ],
)
def test_config_errors_name_the_file_and_the_field(tmp_path, text, field):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    assert str(path) in msg
    assert field in msg, msg


def test_missing_config_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "nope.yaml")


def test_robots_are_sorted_by_id_and_estimator_gains_are_validated():
    data = copy.deepcopy(BASE)
    data["robots"] = list(reversed(data["robots"]))
    cfg = parse_config(data)
    assert cfg.robot_ids == [1, 2, 3, 4]
    bad = make_cfg(estimator={"kind": "yang", "k1": 6.0})  # k1/k2 = 3 < N = 4
    with pytest.raises(EstimatorGainError, match="k1/k2"):
        fleet_params(bad)
    # Link state runs no Yang iteration, so those gains bind nothing (issue 19): a fleet
    # larger than the gains allow is not refused for them.
    assert fleet_params(make_cfg(estimator={"kind": "linkstate", "k1": 6.0})).kind == "linkstate"


def test_shipped_configs_load():
    root = Path(__file__).resolve().parent.parent / "configs"
    files = sorted(root.glob("*.yaml"))
    assert len(files) >= 6
    for f in files:
        cfg = load_config(f)
        fleet_params(cfg)  # gains valid for every shipped experiment
        assert dataclasses.is_dataclass(agent_params(cfg, cfg.robot_ids[0]))


def test_config_defaults_are_the_documented_choices():
    # docs/decisions.md: values the paper leaves open
    cfg = parse_config(copy.deepcopy(BASE))
    c, lim, est = cfg.control, cfg.limits, cfg.estimator
    assert c.k_p == 1.0 and c.K_theta == 5.0
    assert (lim.v_max, lim.omega_max, lim.wheel_speed_max) == (0.3, 3.0, 0.5)
    assert c.lambda_floor == 0.25 and c.weight_floor == 1e-12
    assert c.local_graph == "induced" and est.consensus == "smooth"
    assert (est.k1, est.k2, est.k3, est.gamma, est.K_P, est.K_I) == (14, 2, 14, 20, 25, 15)
    params = fleet_params(cfg)
    assert params.consensus_rho1 == pytest.approx(c.rho2 - 0.3)
    assert params.v_sign == 1.0 and params.with_printed_iv20_sign().v_sign == -1.0


@pytest.mark.parametrize(
    ("name", "column", "gains"),
    [
        ("formation", "Exp 4", {"k_f": 1.0, "k_a": 0.1, "alpha_bar": 1.0, "R": 0.7, "r": 0.4}),
        ("dragged", "Exp 2", {"k_f": 1.0, "k_a": 1.0, "alpha_bar": 1.0, "R": 1.0, "r": 0.45}),
        ("table_v1_exp1", "Exp 1", {"k_f": 0.0, "k_a": 0.1, "alpha_bar": 20.0, "R": 0.7}),
        ("table_v1_exp3", "Exp 3", {"k_f": 0.0, "k_a": 0.1, "alpha_bar": 1.0, "R": 0.7}),
    ],
)
def test_table_v1_columns_map_to_the_shipped_experiments(name, column, gains):
    cfg = load_config(Path(__file__).resolve().parent.parent / "configs" / f"{name}.yaml")
    assert cfg.paper.table_column == column
    c = cfg.control
    assert (c.k_c, c.K_theta, c.alpha_lower, c.rho1, c.rho2) == (1.0, 5.0, 0.0, 0.7, 2.3)
    for key, value in gains.items():
        assert getattr(c, key) == value, key
    if name == "dragged":  # text experiment 2 with N = 6; robot 4 has no goal
        assert len(cfg.robots) == 6
        assert cfg.robot(4).goal is None
        assert all(cfg.robot(r).goal is not None for r in (1, 2, 3, 5, 6))


def test_obstacles_repel_but_nan_obstacles_change_nothing():
    """The last known place of a robot whose agent died only repels (avoidance, IV.15)."""
    from fiedler.agent.core.unicycle import integrate_unicycle, limit_wheel_speeds

    cfg = parse_config(
        {
            "name": "obstacle",
            "robots": [
                {"id": 1, "start": {"x": 0.0, "y": 0.0}, "goal": [2.0, 0.05]},
                {"id": 2, "start": {"x": 0.0, "y": 2.0}},  # in range: a valid start graph
            ],
            "release": {"hold_s": 0.0},
        }
    )
    params = agent_params(cfg, 1)
    state = dataclasses.replace(initial_agent_state(params, 0), released=np.ones(1, bool))
    obstacle = np.array([[1.0, 0.0]])
    none = np.zeros((0,), int), np.zeros((0, 2)), np.zeros((0, 5))
    nan_out = agent_tick([0.0, 0.0, 0.0], *none, params, state, obstacle_xy=[[np.nan, np.nan]])
    plain = agent_tick([0.0, 0.0, 0.0], *none, params, state)
    assert (nan_out.v, nan_out.omega) == (plain.v, plain.omega)

    pose = np.array([0.0, 0.0, 0.0])
    closest = np.inf
    for _ in range(3000):
        out = agent_tick(pose, *none, params, state, obstacle_xy=obstacle)
        state = out.state
        v, w = limit_wheel_speeds(out.v, out.omega, 0.258, 0.5)
        pose = np.array(integrate_unicycle(*pose, v, w, cfg.dt))
        closest = min(closest, float(np.hypot(*(pose[:2] - obstacle[0]))))
    assert closest > cfg.control.r
    assert np.hypot(*(pose[:2] - [2.0, 0.05])) < 0.05  # it still gets round to its goal

