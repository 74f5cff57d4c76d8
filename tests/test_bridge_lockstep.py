"""The lockstep bridge steps each frame with that frame's own command (a run on
table_v1_exp3 ended 2e-6 rad off `simulate`: the agent's exit zero, stamped with the frame after
its last, arrived in the same wake-up as the last command, and the last step took the zero)."""

from __future__ import annotations

import threading

import zenoh
from e2e_support import plain_config
from fiedler.agent.core.state import Pose2D
from fiedler.agent.net import frames, wire
from fiedler.bridge.loopback import LoopbackCreate
from fiedler.bridge.service import BridgeService

RID = 1
DT = 0.01


def _bridge(session: zenoh.Session) -> BridgeService:
    backend = LoopbackCreate(Pose2D(0.0, 0.0, 0.0), wheel_base=0.26)
    return BridgeService(session, wire.KeySpace("lockstepunit"), RID, backend,
                         known_ids=frozenset({RID}), deadman_s=0.5, rate_hz=1 / DT,
                         lockstep=True, lockstep_timeout_s=30.0, stop=threading.Event())


def _mocap(frame: int) -> bytes:
    pose = wire.encode(wire.MocapPose(RID, frame, frame * DT, 0.0, 0.0, 0.0, 0.0))
    return frames.encode_mocap_frame([pose])


def _output(frame: int, v: float, omega: float) -> bytes:
    return frames.encode_output(wire.encode(wire.Command(RID, frame, frame, frame * DT, 0.0,
                                                         v, omega)))


def _steps_with(arrivals: list[list[tuple[int, float, float]]]) -> tuple[float, float, float]:
    """Feed each wake-up's commands (frame, v, ω) after its mocap frame; the final pose."""
    with zenoh.open(plain_config(listen=[], connect=[])) as session:
        b = _bridge(session)
        b.declare()
        try:
            for wake in arrivals:
                b._handle(b.keys.mocap, _mocap(b.sim.steps), 0.0)
                for frame, v, om in wake:
                    b._handle(b.keys.out(RID), _output(frame, v, om), 0.0)
                b._lockstep_advance(0.0)
            p = b.sim.pose
            return p.x, p.y, p.theta
        finally:
            b.undeclare()


def test_the_last_step_takes_the_last_command_when_the_exit_zero_arrives_with_it() -> None:
    drive = [(n, 0.2, 0.5) for n in range(3)]
    apart = _steps_with([[c] for c in drive] + [[(3, 0.0, 0.0)]])
    together = _steps_with([[c] for c in drive[:2]] + [[drive[2], (3, 0.0, 0.0)]])
    assert apart[0] > 0.005  # three steps of 0.2 m/s were taken
    assert together == apart
    zero_first = _steps_with([[c] for c in drive[:2]] + [[(3, 0.0, 0.0), drive[2]]])
    assert zero_first == apart  # the exit zero overtaking the last command changes nothing


def test_a_far_future_command_is_not_kept() -> None:
    with zenoh.open(plain_config(listen=[], connect=[])) as session:
        b = _bridge(session)
        b.declare()
        try:
            for frame in (10**6, 10**6 + 1, 5):
                b._handle(b.keys.out(RID), _output(frame, 0.1, 0.0), 0.0)
            assert b._frame_cmds == {}
        finally:
            b.undeclare()
