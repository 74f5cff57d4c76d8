"""λ2 estimation that no delay, jitter, loss or pose noise can break (issue 7).

The simulator models the network per link (sim.delay_ticks, jitter_ticks, loss_probability)
and runs the very estimator stage the agent process runs (agent.core.exchange). The grid here
is a representative subset; `bench/robustness.py` runs the whole grid of the issue.
Each run must: release every robot, keep the true λ2 > 0 and d_min > r, bring feasible goals
within 5 cm, and track λ2 once released (p95 |λ̂2 − λ2|/λ2 ≤ 0.3 per run, median ≤ 0.1).
"""

from __future__ import annotations

from dataclasses import replace
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from fiedler.agent.config import ExperimentConfig, load_config, parse_config
from fiedler.agent.core.exchange import AgentEstimator, PeerMessage
from fiedler.agent.core.graph import lambda2_of_positions
from fiedler.agent.core.linkstate import empty_views, merge_views, view_lambda2
from fiedler.agent.core.rounds import ROUND_KINDS, RoundBook, RoundData
from fiedler.agent.core.tick import HEALTH_AUDIT, initial_agent_state
from fiedler.agent.params import stage_settings, tick_params
from fiedler.agent.sim.scenarios import grid_case, random_case
from fiedler.agent.sim.simulator import SimResult, simulate

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def with_network(cfg: ExperimentConfig, kind: str, delay: int, loss: float, noise: float,
                 **extra: object) -> ExperimentConfig:
    data = cfg.model_dump()
    data["estimator"]["kind"] = kind
    if kind in ROUND_KINDS:
        data["state_every"] = 1  # the Yang iteration needs every tick's states (decisions §23)
    data["sim"].update(delay_ticks=delay, loss_probability=loss, pose_noise_m=noise)
    for section, values in extra.items():
        data[section].update(values)  # type: ignore[arg-type]
    return parse_config(data)


def p95_tracking(res: SimResult) -> float:
    """p95 over released ticks of |λ̂2 − λ2|/λ2 (every robot's estimate)."""
    rel = np.abs(res.lambda2_hat - res.lambda2[:, None]) / res.lambda2[:, None]
    return float(np.nanpercentile(rel[res.released], 95))


def assert_paper_claims(res: SimResult, feasible: bool) -> None:
    cfg = res.config
    assert res.released[-1].all(), f"never released: {np.flatnonzero(~res.released[-1])}"
    assert res.lambda2.min() > 0.0, res.lambda2.min()
    assert res.d_min.min() > cfg.control.r, res.d_min.min()
    if feasible:
        errors = res.formation_errors()
        assert max(errors.values()) < 0.05, errors


TRACKING: dict[str, float] = {}

GRID = [
    # (config, kind, delay_ticks, loss, pose noise [m], duration [s])
    ("formation", "linkstate", 5, 0.3, 0.01, 40.0),
    ("formation", "linkstate", 3, 0.2, 0.002, 40.0),
    ("dragged", "linkstate", 5, 0.3, 0.01, 40.0),
    ("dragged", "linkstate", 2, 0.0, 0.0, 40.0),
    ("formation", "yang", 2, 0.2, 0.0, 60.0),
    ("formation", "yang", 1, 0.3, 0.002, 40.0),
    # 6-tick rounds: released at 15.2 s now, 15.4–51.4 s when a round integrated one tick
    ("formation", "yang", 5, 0.0, 0.0, 40.0),
]


@pytest.mark.slow
@pytest.mark.parametrize(("name", "kind", "delay", "loss", "noise", "duration"), GRID)
def test_shipped_experiment_holds_under_delay_loss_and_noise(name, kind, delay, loss, noise,
                                                             duration):
    base = load_config(CONFIGS / f"{name}.yaml").with_overrides(duration_s=duration)
    cfg = with_network(base, kind, delay, loss, noise)
    res = simulate(cfg)
    assert_paper_claims(res, feasible=name == "formation")
    if name == "dragged":
        # robot 4 has no goal: it holds until λ2 < ᾱ, then is dragged (the paper's claim)
        assert res.displacement(4).max() > 1.0
    p95 = p95_tracking(res)
    TRACKING[f"{name}-{kind}-{delay}-{loss}-{noise}"] = p95
    assert p95 <= 0.3, p95


@pytest.mark.slow
@pytest.mark.parametrize(("seed", "feasible"), [(0, True), (3, True), (7, True), (12, False)])
def test_random_formations_hold_under_the_worst_network(seed, feasible):
    cfg = with_network(parse_config(random_case(seed, feasible)), "linkstate", 5, 0.3, 0.01)
    res = simulate(cfg)
    assert_paper_claims(res, feasible)
    if not feasible:
        assert max(res.formation_errors().values()) > 1.0  # the goals really are out of reach
    p95 = p95_tracking(res)
    TRACKING[f"random-{seed}"] = p95
    assert p95 <= 0.3, p95


@pytest.mark.slow
def test_twenty_five_robots_release_and_hold_under_delay_and_loss():
    cfg = with_network(parse_config(grid_case(5, 5, duration=15.0)), "linkstate", 3, 0.2, 0.002)
    res = simulate(cfg)
    assert_paper_claims(res, feasible=False)  # 15 s is too short to arrive; safety holds
    assert max(res.formation_errors().values()) < 0.45  # every robot made way to its goal
    TRACKING["grid25"] = p95_tracking(res)
    assert TRACKING["grid25"] <= 0.3


@pytest.mark.slow
def test_median_tracking_error_over_the_grid_is_within_ten_percent():
    if len(TRACKING) < 6:
        pytest.skip("runs after the grid tests in the same session")
    assert float(np.median(list(TRACKING.values()))) <= 0.1, TRACKING


# ---------------------------------------------------------------------------------------------
# the estimator stage's rules


def test_a_view_keeps_the_newest_entry_robot_by_robot():
    view = empty_views(1, 3)
    view = merge_views(view, np.array([[[1.0, 0.0], [2.0, 0.0], [0.0, 0.0]]]),
                       np.array([[5, 2, -1]]))
    view = merge_views(view, np.array([[[9.0, 9.0], [3.0, 0.0], [4.0, 0.0]]]),
                       np.array([[4, 6, 1]]))
    np.testing.assert_array_equal(view.stamp, [[5, 6, 1]])
    np.testing.assert_array_equal(view.xy[0], [[1.0, 0.0], [3.0, 0.0], [4.0, 0.0]])


def test_view_lambda2_is_lambda2_of_the_included_subgraph():
    rng = np.random.default_rng(4)
    for _ in range(20):
        n = int(rng.integers(3, 9))
        xy = rng.uniform(-1.5, 1.5, (1, n, 2))
        keep = rng.random(n) > 0.3
        keep[:2] = True
        got = view_lambda2(xy, keep[None], 0.7, 2.3)[0]
        assert got == pytest.approx(lambda2_of_positions(xy[0][keep], 0.7, 2.3), abs=1e-9)


def test_a_round_waits_for_a_candidate_then_gives_up_after_the_timeout():
    book = RoundBook()
    book.add(2, 0, RoundData(1.0, 0.0, (0.1, 0.1, 0.01, 0.0, 0.0)))
    book.add(3, 1, RoundData(9.0, 0.0, (0.2, 0.2, 0.04, 0.0, 0.0)))  # far away: not waited for
    assert book.inputs(1, (0.0, 0.0), {2, 3}, 2.8, timeout_ticks=2) is None  # 2 is at round 0
    assert book.inputs(1, (0.0, 0.0), {2, 3}, 2.8, timeout_ticks=2) is None
    late = book.inputs(1, (0.0, 0.0), {2, 3}, 2.8, timeout_ticks=2)
    assert late is not None and late.ids == [] and late.late == [2]
    book.add(2, 1, RoundData(1.0, 0.0, (0.3, 0.3, 0.09, 0.0, 0.0)))
    on_time = book.inputs(1, (0.0, 0.0), {2, 3}, 2.8, timeout_ticks=2)
    assert on_time is not None and on_time.ids == [2] and on_time.late == []
    np.testing.assert_array_equal(on_time.est[0], (0.3, 0.3, 0.09, 0.0, 0.0))


def test_a_peer_two_rounds_ahead_without_our_round_is_not_waited_for():
    book = RoundBook()
    book.add(2, 7, RoundData(1.0, 0.0, (0.1,) * 5))
    got = book.inputs(4, (0.0, 0.0), {2}, 2.8, timeout_ticks=50)
    assert got is not None and got.ids == [] and got.late == []


def test_a_candidate_whose_messages_are_dropped_as_out_of_reach_is_not_waited_for():
    """Last seen 2.7 m from our round position (within the 2.8 m reach), but its messages now
    arrive from ≥ 2.8 m and are dropped (`saw`): its round would never come. It stalled
    random-10 for the 0.5 s timeout a few times a minute (issue 20)."""
    book = RoundBook()
    book.add(2, 4, RoundData(1.0, 0.0, (0.1,) * 5))
    book.saw(3, 2.7, 0.0)
    got = book.inputs(4, (0.0, 0.0), {2, 3}, 2.8, timeout_ticks=50)
    assert got is not None and got.ids == [2] and got.late == []
    book.add(3, 5, RoundData(2.2, 0.0, (0.2,) * 5))  # heard again, from within reach
    book.add(2, 6, RoundData(1.0, 0.0, (0.1,) * 5))
    assert book.inputs(6, (0.0, 0.0), {2, 3}, 2.8, timeout_ticks=50) is None  # waits for 3


def _message(stage: AgentEstimator, frame: int, xy: tuple[float, float]) -> PeerMessage:
    return stage.message(frame, xy, 0.0, False)


def _two_agents(delay: int, ticks: int, integrate_span: bool, apart: float = 1.0
                ) -> tuple[dict[int, list[np.ndarray]], dict[int, np.ndarray], int]:
    """Two Yang stages `apart` metres apart, messages `delay` ticks late: each agent's state
    after every round, its state at the last tick, and the window entries agent 1 made."""
    cfg = load_config(CONFIGS / "formation.yaml").with_overrides(estimator={"kind": "yang"},
                                                                  state_every=1)
    cfg = cfg.model_copy(update={"robots": cfg.robots[:2]})
    settings = replace(stage_settings(cfg), integrate_span=integrate_span)
    fleet = tick_params(cfg, [1, 2])
    pos = {1: (0.0, 0.0), 2: (apart, 0.0)}
    stages = {k: AgentEstimator(fleet.agent(k), [1, 2], settings,
                                initial_agent_state(fleet.agent(k), cfg.seed).est)
              for k in range(2)}
    inflight: list[tuple[int, int, PeerMessage]] = []
    by_round: dict[int, list[np.ndarray]] = {1: [], 2: []}
    entries = 0
    for t in range(ticks):
        for _, to, msg in [m for m in inflight if m[0] == t]:
            stages[to].receive(msg, pos[to + 1])
        inflight = [m for m in inflight if m[0] > t]
        for k, st in stages.items():
            before = st.round
            got = st.step(t, pos[k + 1], frozenset({2 - k}), False)
            entries += int(k == 0 and got.advanced[0])
            if st.round > before:
                by_round[k + 1].append(st.est.copy())
        for k, st in stages.items():
            inflight.append((t + 1 + delay, 1 - k, _message(st, t, pos[k + 1])))
    return by_round, {k + 1: st.est.copy() for k, st in stages.items()}, entries


def test_rounds_make_the_yang_iteration_independent_of_delay():
    """Rounds that integrate one tick each (integrate_span off): with 0 and with 7 ticks of
    one-way delay, round r of each agent holds the same state to the last bit; delay only
    changes when round r is reached (the α-synchronizer alone, decisions §17)."""
    fast, _, _ = _two_agents(0, 60, integrate_span=False)
    slow, _, _ = _two_agents(7, 60 * 8, integrate_span=False)
    r = min(len(slow[1]), len(fast[1]))
    assert r >= 40
    for k in (1, 2):
        np.testing.assert_array_equal(np.array(slow[k][:r]), np.array(fast[k][:r]))


def test_a_round_integrates_the_wall_clock_time_it_spans():
    """With 5 ticks of delay a round lasts 6 ticks. Integrating its span (round_ticks, decisions
    §36) the estimate keeps the robots' pace: after 3 s it is where the undelayed one is, and
    the release window holds an entry per tick of ODE time; at one tick a round it is 6× behind
    and still far off. Two agents 2 m apart (λ2 = 0.143, a sparse edge: the bound allows it)."""
    ticks = 300
    _, ref, ref_entries = _two_agents(0, ticks, integrate_span=True, apart=2.0)
    _, span, span_entries = _two_agents(5, ticks, integrate_span=True, apart=2.0)
    _, one, one_entries = _two_agents(5, ticks, integrate_span=False, apart=2.0)
    assert ref_entries == ticks - 1  # tick 0 has no peer round yet
    assert one_entries <= ticks / 6 and span_entries >= 3 * one_entries
    lam = {name: float(7.0 * (1.0 - s[1][0, 2])) for name, s in
           (("ref", ref), ("span", span), ("one", one))}
    assert abs(lam["span"] - lam["ref"]) <= 0.01 * lam["ref"], lam
    assert abs(lam["one"] - lam["ref"]) > 0.2 * lam["ref"], lam  # the slowness it removes


def test_a_released_neighbour_vouches_for_an_estimate_that_agrees_with_it():
    """The release wave (decisions §36): once a neighbour released, an agent whose λ̂2 agrees
    with every neighbour's needs no settling window of its own (settle False); while no
    neighbour is released, or when they disagree, the window applies."""
    cfg = load_config(CONFIGS / "formation.yaml").with_overrides(estimator={"kind": "yang"},
                                                                  state_every=1)
    cfg = cfg.model_copy(update={"robots": cfg.robots[:2]})
    fleet = tick_params(cfg, [1, 2])
    pos = [(0.0, 0.0), (2.0, 0.0)]
    stages = [AgentEstimator(fleet.agent(k), [1, 2], stage_settings(cfg),
                             initial_agent_state(fleet.agent(k), cfg.seed).est) for k in range(2)]

    def tick(t: int, released2: bool) -> bool:
        msgs = [st.message(t - 1, pos[k], 0.0, released2 and k == 1)
                for k, st in enumerate(stages)]
        for k, st in enumerate(stages):
            st.receive(msgs[1 - k], pos[k])
        got = [st.step(t, pos[k], frozenset({2 - k}), False) for k, st in enumerate(stages)]
        assert got[0].health[0] == 0 or t < 300, got[0].health  # healthy once converged
        return got[0].settle

    assert all(tick(t, False) for t in range(1, 400))  # converged, nobody released: window
    assert not tick(400, True)  # neighbour released and agreeing: vouched for
    stages[0].est[0, 2] += 0.0005  # λ̂2 2.4 % below the neighbour's (> 1 %): no vouching
    assert tick(401, True)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["table_v1_exp1", "table_v1_exp3"])
def test_table_v1_with_yang_releases_within_one_and_a_half_times_link_state(name):
    """Table V.1 Exp 1 and Exp 3 (the paper's 9 s hold; link state releases at 8.99 s): every
    robot released by 1.5 × 8.99 s with kind yang (31.8 s and 35.3 s before issue 20: the first
    robots to settle moved and kept the last ones' windows from settling; the release wave)."""
    base = load_config(CONFIGS / f"{name}.yaml").with_overrides(duration_s=14.0)
    res = simulate(with_network(base, "yang", 0, 0.0, 0.0))
    if name == "table_v1_exp1":  # robot by robot as the agent process runs it: the wave is
        per_agent = simulate(with_network(base, "yang", 0, 0.0, 0.0), engine="per-agent")
        np.testing.assert_array_equal(per_agent.released, res.released)  # per agent there too
    assert res.released[-1].all(), np.flatnonzero(~res.released[-1])
    assert res.released.argmax(0).max() * res.config.dt <= 1.5 * 8.99
    assert res.lambda2.min() > 0.0 and res.d_min.min() > base.control.r


# ---------------------------------------------------------------------------------------------
# health: an estimate that cannot be trusted is never acted on


@pytest.mark.slow
def test_eigenvalue_crossing_raises_the_audit_flag_and_the_robot_holds():
    """Experiment 2 (dragged) with the Yang estimator: λ2 and λ3 cross while the robots move
    (docs/maths.md §1.7), the power iteration stays on the old eigenvalue (now λ3). The audit
    against the link-state view flags it; a flagged robot commands zero."""
    base = load_config(CONFIGS / "dragged.yaml").with_overrides(duration_s=30.0)
    off = simulate(with_network(base, "yang", 0, 0.0, 0.0, estimator={"audit": False}))
    over = (off.lambda2_hat - off.lambda2[:, None]) / off.lambda2[:, None]
    assert (over[off.released] > 0.3).any()  # the failure the flag is for does happen
    on = simulate(with_network(base, "yang", 0, 0.0, 0.0))
    flagged = (on.health & HEALTH_AUDIT) != 0
    assert flagged[on.released].any()
    held = flagged & on.released
    assert np.all(on.command[held] == 0.0)  # the safe reaction: hold
    assert on.lambda2.min() > 0.0 and on.d_min.min() > base.control.r


@cache
def _formation_release(**release: float) -> float:
    cfg = load_config(CONFIGS / "formation.yaml").with_overrides(duration_s=10.0,
                                                                 release=release)
    res = simulate(cfg)
    return float(res.released.argmax(0).max() * res.config.dt)


def test_linkstate_releases_the_formation_once_its_view_is_complete():
    """No fixed hold by default (decisions §31): tick 0 knows no peer yet, tick 1 holds every
    robot, and that is the release; a hold set in the config is kept to the tick."""
    assert _formation_release() == pytest.approx(0.01, abs=1e-9)
    assert _formation_release(hold_s=9.0) == pytest.approx(9.0, abs=0.02)


def test_health_changes_are_events_in_the_log(tmp_path):
    """At the first tick no agent knows the fleet yet (incomplete view): untrusted, then
    trusted once the first messages are in; both land on /events, per robot."""
    from fiedler.agent.log.reader import read_log
    from fiedler.agent.log.writer import LogWriter

    cfg = load_config(CONFIGS / "formation.yaml")
    with LogWriter(tmp_path / "h.mcap", cfg, source="simulate") as log:
        res = simulate(cfg, log=log, n_ticks=20)
    assert res.health[0].all() and not res.health[-1].any()
    events = [e for e in read_log(tmp_path / "h.mcap").events if e.kind == "estimate"]
    for rid in cfg.robot_ids:
        mine = [e.message for e in events if e.robot_id == rid]
        assert mine[0].startswith("estimate untrusted (incomplete"), mine
        assert mine[-1] == "estimate trusted again", mine
