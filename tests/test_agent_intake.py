"""The agent's intake of peer states (agent_loop `_absorb` → `_feed_stage`): a sender out
of reach has its view left unparsed, and one that turns out to be within reach at the tick
(we moved, e.g. after a stall) is parsed then, so the stage sees what a full decode gives.

The intake's state is set on a bare AgentLoop (no Zenoh session: the intake uses none)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from fiedler.agent.config import load_config
from fiedler.agent.core.exchange import AgentEstimator
from fiedler.agent.core.tick import initial_agent_state
from fiedler.agent.net import wire
from fiedler.agent.params import agent_params, stage_settings
from fiedler.agent.runtime.agent_loop import VIEW_SKIP_MARGIN_M, AgentCounters, AgentLoop, PeerBook

CFG = load_config(Path(__file__).parent / "configs" / "runtime_three.yaml")


def intake(own_xy: tuple[float, float] | None) -> AgentLoop:
    loop = AgentLoop.__new__(AgentLoop)
    params = agent_params(CFG, 1)
    loop.rid = 1
    loop.known = frozenset(CFG.robot_ids)
    loop.lockstep = False
    loop.stage = AgentEstimator(params, CFG.robot_ids, stage_settings(CFG),
                                initial_agent_state(params, seed=0).est)
    loop.peers = PeerBook(alive={2, 3})
    loop.pending = []
    loop.own_xy = own_xy
    loop.rejects = wire.RejectCounter()
    loop.counters = AgentCounters()
    return loop


def state(rid: int, x: float, frame: int = 5, x3: float = 0.7) -> bytes:
    """A peer's Output of one frame, carrying its state as it does on the wire."""
    view = ((2, frame, 0.9, 0.0), (3, frame, x3, 0.78))
    cmd = wire.encode(wire.Command(rid, frame, frame, 0.05, 1.7e9, 0.1, 0.0))
    return wire.encode_output(cmd, wire.encode(wire.AgentState(
        rid, frame, frame, 0.05, 1.7e9, x, 0.0, 0.0, (1.0, 0.0, 0.0, 0.0, 0.0), 1.0, True,
        view=view)))


def test_a_far_senders_view_is_skipped_and_a_near_ones_is_merged() -> None:
    loop = intake((0.0, 0.0))
    far = loop.stage.reach + VIEW_SKIP_MARGIN_M + 0.1
    loop._absorb({2: [state(2, 0.9)], 3: [state(3, far)]}, [])
    assert loop.counters.views_skipped == 1
    loop._feed_stage(6, (0.0, 0.0))
    assert loop.counters.views_redecoded == 0
    # robot 2's view was merged; robot 3's sender was out of reach, its view never read
    k2, k3 = loop.stage.index[2], loop.stage.index[3]
    assert loop.stage.view.stamp[0, k2] == 5 and loop.stage.view.stamp[0, k3] == 5
    np.testing.assert_allclose(loop.stage.view.xy[0, k3], (0.7, 0.78))  # from robot 2's view


def test_a_skipped_view_is_parsed_after_all_when_we_moved_into_reach() -> None:
    far_x = 3.5  # beyond reach + margin of (0, 0), within reach of (1.5, 0)
    loop = intake((0.0, 0.0))
    assert far_x >= loop.stage.reach + VIEW_SKIP_MARGIN_M and far_x - 1.5 < loop.stage.reach
    loop._absorb({3: [state(3, far_x, x3=far_x)]}, [])
    assert loop.counters.views_skipped == 1
    loop._feed_stage(6, (1.5, 0.0))  # a jump of 1.5 m, as after a stall
    assert loop.counters.views_redecoded == 1
    k2 = loop.stage.index[2]
    assert loop.stage.view.stamp[0, k2] == 5  # robot 2's entry came from robot 3's view
    np.testing.assert_allclose(loop.stage.view.xy[0, k2], (0.9, 0.0))


def test_before_the_first_frame_every_view_is_parsed() -> None:
    loop = intake(None)
    loop._absorb({3: [state(3, 50.0)]}, [])
    assert loop.counters.views_skipped == 0
    assert loop.pending[0][0].view != ()


def test_in_lockstep_a_peer_that_left_still_counts_at_the_frames_it_sent_states_for() -> None:
    """A peer done with its last frame leaves (its liveliness ends) before a slower agent's
    last tick; the simulator's agents use its last state there, so lockstep must too (a run of
    section3_logdet ended 2.6e-4 off simulate when the leave dropped it a frame early). At the
    first frame it has no state for, it is forgotten and avoided where it was last seen."""
    loop = intake((0.0, 0.0))
    loop.lockstep = True
    loop.state_every = 1
    loop.scope = None
    loop.seen_xy = {}
    loop.leaving = set()
    loop._absorb({2: [state(2, 0.9)], 3: [state(3, 0.5)]}, [(3, False)])  # state, then gone
    ids, xy, _, _, obstacles = loop._peer_arrays(6)  # uses the states of frame 5
    assert ids.tolist() == [2, 3] and obstacles.shape[0] == 0
    np.testing.assert_allclose(xy, [[0.9, 0.0], [0.5, 0.0]])
    assert loop.counters.peers_left == 1 and 3 not in loop.peers.alive
    loop._absorb({2: [state(2, 0.9, frame=6)]}, [])
    loop._retire_departed(6)  # frame 6: robot 3 sent nothing more
    ids, _, _, _, obstacles = loop._peer_arrays(7)
    assert ids.tolist() == [2] and 3 not in loop.leaving
    np.testing.assert_allclose(obstacles, [[0.5, 0.0]])  # its last place, avoided
