"""Neighbour-scoped hearing (runtime.peer_scope_m, docs/decisions.md §24): an agent hears only
the peers the mocap puts near, and still avoids every real robot, and no robot where it is not.

A real `fiedler agent` process (robot 1) on a real Zenoh session; this test's own session
plays the rest of the world: the fleet's MocapFrames at 100 Hz, the states of agents 2–6
with their liveliness tokens, and it reads robot 1's commands and status. Six robots stand
in a chain 0.48 m apart: inside ρ1 (edge weight 1, so no connectivity pull) and outside R
(no avoidance), with each goal at its start, so robot 1's command is exactly zero unless
something is within R of it. Robot 6, 2.4 m away, is past reach + 2·peer_scope_m.

- No missed obstacle: robot 6, whose agent is silent, is put by the mocap 0.38 m behind
  robot 1 (within R). Robot 1 must back away from it (v > 0), though it never heard robot 6's
  state there. Before scoping, only peers heard were ever avoided.
- No ghost: robot 6 speaks from there, falls silent, and the mocap puts it back 2.4 m away.
  Robot 1's command must return to zero: the place robot 6 last announced, within R, is
  not an obstacle. Before, a peer's last state stayed an obstacle for good.

Margins: the agent's first command may take 60 s (imports, JIT cache, a loaded 2-core
machine); each phase change must show within 3 s, against 0.1 s of rescope period plus a
subscription's propagation (docs/decisions.md §24), so a loaded machine has 30× room.
"""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import pytest
import zenoh
from e2e_support import RecordTap, StatusBoard, plain_config, wait_for
from fiedler.agent.config import ConfigError, load_config
from fiedler.agent.core.exchange import peer_scope
from fiedler.agent.net import wire
from fiedler.agent.net.transport import free_tcp_ports
from hypothesis import given, settings
from hypothesis import strategies as st

SPACING = 0.48  # [m] < rho1 (weight 1) and > R (no avoidance)
BEHIND = (-0.38, 0.0)  # within R = 0.45 of robot 1 (facing +x), outside r = 0.3
CONFIG = f"""\
name: scope_chain
description: "six robots in a chain; robot 6 beyond robot 1's scope"
robots:
{chr(10).join(f'  - {{id: {i}, start: {{x: {SPACING * (i - 1):.2f}, y: 0.0, theta_deg: 0}}, '
              f'goal: [{SPACING * (i - 1):.2f}, 0.0]}}' for i in range(1, 7))}
control: {{k_c: 1.0, k_f: 1.0, k_a: 0.1, K_theta: 5.0, k_p: 1.0, alpha_bar: 0.1,
          alpha_lower: 0.0, rho1: 0.5, rho2: 0.9, R: 0.45, r: 0.3}}
limits: {{v_max: 0.3, omega_max: 3.0}}
release: {{hold_s: 0.5, window_s: 0.5}}
runtime: {{peer_scope_m: 0.3, neighbor_max_age_s: 0.2}}
rate_hz: 100
duration_s: 600
seed: 1
"""
FIRST_S = 60.0
PHASE_S = 3.0


class World:
    """Mocap frames and peers' states at 100 Hz, as the test sets robot 6 and its voice."""

    def __init__(self, session: zenoh.Session, keys: wire.KeySpace) -> None:
        self.s, self.k = session, keys
        self.xy = {i: (SPACING * (i - 1), 0.0) for i in range(1, 7)}
        self.speaking = {2, 3, 4, 5}  # robot 6 silent until the test lets it speak
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.frame = 0
        self.tokens = [session.liveliness().declare_token(keys.alive("agent", i))
                       for i in range(2, 7)]
        self.thread = threading.Thread(target=self._run, daemon=True)

    def set6(self, xy: tuple[float, float], speaking: bool) -> None:
        with self.lock:
            self.xy[6] = xy
            (self.speaking.add if speaking else self.speaking.discard)(6)

    def _run(self) -> None:
        t_next = time.monotonic()
        while not self.stop.is_set():
            with self.lock:
                xy, speaking = dict(self.xy), set(self.speaking)
            n, now = self.frame, time.time()
            poses = [wire.encode(wire.MocapPose(i, n, now, now, x, y, 0.0))
                     for i, (x, y) in sorted(xy.items())]
            self.s.put(self.k.mocap, wire.encode_mocap_frame(poses))
            view = tuple((i, n, x, y) for i, (x, y) in sorted(xy.items()))
            for i in sorted(speaking):
                x, y = xy[i]
                cmd = wire.encode(wire.Command(i, n, n, now, now, 0.0, 0.0))
                state = wire.encode(wire.AgentState(i, n, n, now, now, x, y, 0.0,
                                                    (1.0, 0.0, 0.0, 0.0, 0.0), 0.27, True,
                                                    view=view))
                self.s.put(self.k.out(i), wire.encode_output(cmd, state))
            self.frame += 1
            t_next += 0.01
            time.sleep(max(0.0, t_next - time.monotonic()))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        for t in self.tokens:
            t.undeclare()


def _commands_since(tap: RecordTap, t0: float) -> list[Any]:
    return [c for _, c in tap.since(1, t0)]


@pytest.mark.e2e
def test_unheard_robots_are_avoided_where_they_are_and_nowhere_else(tmp_path: Path) -> None:
    cfg_path = tmp_path / "scope_chain.yaml"
    cfg_path.write_text(CONFIG)
    cfg = load_config(cfg_path)
    reach = max(cfg.control.rho2, cfg.control.R) + cfg.estimator.candidate_margin_m
    assert reach + 2 * 0.3 < SPACING * 5  # robot 6 starts past the drop distance
    assert math.dist(BEHIND, (0, 0)) < cfg.control.R
    fleet = f"scope{uuid.uuid4().hex[:8]}"
    keys = wire.KeySpace(fleet)
    (port,) = free_tcp_ports(1)
    endpoint = f"tcp/127.0.0.1:{port}"
    session = zenoh.open(plain_config(listen=[endpoint]))
    board, tap = StatusBoard(), RecordTap(wire.MsgType.COMMAND)
    subs = [session.declare_subscriber(keys.status("agent-1"), board.on_status),
            session.declare_subscriber(keys.out(1), tap.on_sample),
            session.declare_subscriber(keys.cmd(1), tap.on_sample)]
    world = World(session, keys)
    world.thread.start()
    agent = subprocess.Popen(
        [sys.executable, "-m", "fiedler.agent.cli", "agent", str(cfg_path), "--id", "1",
         "--fleet", fleet, "--connect", endpoint, "--log-level", "warning"],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        def view() -> dict[str, Any]:
            return board.status("agent-1")  # the live view is spread into the status

        def still(t0: float) -> bool:
            cmds = _commands_since(tap, t0)
            return len(cmds) >= 20 and all(abs(c.v) < 1e-9 for c in cmds[-20:])

        # Released, hearing 2–5 only, and standing still: nothing within R.
        wait_for(lambda: board.status("agent-1").get("state") == "released"
                 and view().get("peers_heard") == 4, FIRST_S, "agent 1 released, hearing 4")
        t_s = time.monotonic()
        wait_for(lambda: still(t_s), PHASE_S, "agent 1 standing still")
        assert 6 not in view()["peers_used"]

        # No missed obstacle: silent robot 6 appears behind robot 1.
        t0 = time.monotonic()
        world.set6(BEHIND, speaking=False)
        wait_for(lambda: any(c.v > 1e-3 for c in _commands_since(tap, t0)), PHASE_S,
                 "agent 1 backing away from a robot it does not hear (v > 0)")

        # It speaks from there (heard, used), then falls silent and is put back far away.
        world.set6(BEHIND, speaking=True)
        wait_for(lambda: 6 in view().get("peers_used", []), PHASE_S, "robot 6 heard")
        t1 = time.monotonic()
        world.set6((SPACING * 5, 0.0), speaking=False)
        wait_for(lambda: still(t1), PHASE_S,
                 "agent 1 still again: no ghost where robot 6 last said it was")
        wait_for(lambda: view().get("peers_heard") == 4, PHASE_S, "robot 6 dropped again")
        st_ = board.status("agent-1")
        assert st_["counters"]["scope_dropped"] >= 2 and st_["counters"]["scope_joined"] >= 1
    finally:
        world.close()
        if agent.poll() is None:
            agent.terminate()
        try:
            _, err = agent.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            agent.kill()
            _, err = agent.communicate()
        for s in subs:
            s.undeclare()
        session.close()
    assert b"Traceback" not in err, err.decode(errors="replace")


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=1, max_size=12),
       st.sets(st.integers(2, 13)), st.sets(st.integers(2, 13)),
       st.floats(0.0, 3.0), st.floats(0.0, 2.0))
def test_scope_hears_every_near_peer_and_no_far_one(
        pts: list[tuple[float, float]], heard: set[int], unseen: set[int], join: float,
        extra: float) -> None:
    peers = frozenset(range(2, 2 + len(pts)))
    heard &= peers
    seen = {rid: p for rid, p in zip(sorted(peers), pts, strict=True) if rid not in unseen}
    drop = join + extra
    j, d = peer_scope((0.0, 0.0), seen, heard, peers, join, drop)
    after = (heard | set(j)) - set(d)
    for rid in peers:
        p = seen.get(rid)
        dist = math.inf if p is None else math.hypot(*p)
        if p is None or dist <= join:
            assert rid in after  # near or unknown: heard
        elif dist > drop:
            assert rid not in after  # known far: not heard
        else:
            assert (rid in after) == (rid in heard)  # in between: no flapping
    assert not set(j) & heard and set(d) <= heard


def test_a_scope_too_small_for_the_speed_is_refused(tmp_path: Path) -> None:
    """Two robots at v_max close 0.3 m in PEER_SCOPE_LEAD_S: a smaller scope could let a
    peer reach us before its first state does."""
    path = tmp_path / "small.yaml"
    path.write_text(CONFIG.replace("peer_scope_m: 0.3", "peer_scope_m: 0.2"))
    with pytest.raises(ConfigError, match=r"peer_scope_m = 0.2 m.*0.3 m"):
        load_config(path)
    path.write_text(CONFIG.replace("peer_scope_m: 0.3", "peer_scope_m: null"))
    assert load_config(path).runtime.peer_scope_m is None
