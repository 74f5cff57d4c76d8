"""The simulated VICON never reports an old pose as new (decisions §30, issue 17).

A real Zenoh session delivers true poses to `SimMocapSource` as a loopback bridge publishes
them. While a live bridge's true pose is late, its robot is not seen; a dead bridge's robot
stays where it last was; a robot seen again after a late pose is handed to the gate for
re-acquisition where it is (`take_found`), since in the simulator a jump is the network's.
"""

from __future__ import annotations

import math
import time
import uuid

import zenoh
from e2e_support import CONFIGS, plain_config
from fiedler.agent.config import load_config
from fiedler.agent.net import wire
from fiedler.mocap.service import STALE_TRUTH_S, SimMocapSource


class Bridges:
    def __init__(self, alive: set[int]) -> None:
        self.alive = alive

    def snapshot(self) -> set[int]:
        return set(self.alive)


def _truth(rid: int, step: int, x: float) -> bytes:
    return wire.encode(wire.TruePose(rid, step, step * 0.01, x, 0.0, 0.0, 0.0, 0.0))


def _body(src: SimMocapSource, rid: int):
    frame = src.read(0.5)
    assert frame is not None
    return next(b.pose for b in frame.bodies if b.name == src.subject[rid])


def test_a_late_true_pose_is_not_seen_and_the_robot_is_reacquired_where_it_is() -> None:
    cfg = load_config(CONFIGS / "runtime_three.yaml")
    keys = wire.KeySpace(f"s{uuid.uuid4().hex[:8]}")
    bridges = Bridges({1})
    with zenoh.open(plain_config(listen=[], connect=[])) as session:
        src = SimMocapSource(session, keys, cfg, lockstep=False, bridges=bridges)
        pub = session.declare_publisher(keys.truth(1))

        def seen_now(step: int, x: float):
            pub.put(_truth(1, step, x))
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:  # until the sample is in (local delivery)
                pose = _body(src, 1)
                if pose is not None and math.isclose(pose.x, x):
                    return pose
            raise AssertionError(f"true pose x={x} never seen")

        seen_now(1, 0.0)
        assert src.take_found() == {}
        time.sleep(2 * STALE_TRUTH_S)  # the bridge is alive, its pose late: not seen
        assert _body(src, 1) is None
        pose = seen_now(2, 0.5)  # back, 0.5 m on: seen, and handed over for re-acquisition
        assert src.take_found() == {1: pose} and src.take_found() == {}

        bridges.alive.clear()  # a dead bridge's robot cannot move: it stays where it was
        time.sleep(2 * STALE_TRUTH_S)
        held = _body(src, 1)
        assert held is not None and math.isclose(held.x, 0.5)
        assert src.counters["stale_truth"] >= 2
        src.close()
        pub.undeclare()


def test_a_read_waits_for_the_next_frame_instead_of_the_whole_timeout() -> None:
    """Real time: read(timeout) returns the next frame when it falls due within the timeout.
    It compared Unix time with the monotonic clock, so every call made before a frame was
    due slept the whole timeout and returned nothing: `fiedler mocap` sent its frames in
    bursts of five every 50 ms instead of one every 10 ms (issue 17)."""
    cfg = load_config(CONFIGS / "runtime_three.yaml")
    keys = wire.KeySpace(f"s{uuid.uuid4().hex[:8]}")
    with zenoh.open(plain_config(listen=[], connect=[])) as session:
        src = SimMocapSource(session, keys, cfg, lockstep=False, bridges=Bridges(set()))
        first = src.read(0.5)
        assert first is not None  # frame 0 is due at once
        nxt = src.read(0.5)  # frame 1 falls due 10 ms later, well within the timeout
        assert nxt is not None and nxt.frame > first.frame
        src.close()
