"""Mutated bytes of every record type: `wire.decode` never raises, and what it accepts is inside
the bounds every consumer relies on (issue 17: a 64-bit frame number from a mutated packet
killed agents in the estimator's int64 stamps, a huge stamp killed the recorder in struct.pack).
"""

from __future__ import annotations

import math
import struct

import numpy as np
from fiedler.agent.core.exchange import AgentEstimator
from fiedler.agent.net import wire
from hypothesis import given
from hypothesis import strategies as st

KNOWN = frozenset({1, 2, 3})

SEEDS: list[tuple[wire.MsgType, int | str | None, bytes]] = [
    (wire.MsgType.MOCAP_POSE, 1, wire.encode(wire.MocapPose(1, 120, 1.2, 1.7e9, 0.5, -0.2, 0.1))),
    (wire.MsgType.AGENT_STATE, 2, wire.encode(wire.AgentState(
        2, 9, 120, 1.2, 1.7e9, 0.5, -0.2, 0.1, (0.1, 0.2, 0.3, 0.4, 0.5), 1.5, True, 3,
        (0.4, 0.1), (0.1, 0.1, 0.1, 0.1, 0.1), (0.3, 0.1), (0.2, 0.2, 0.2, 0.2, 0.2),
        ((1, 119, 0.0, 0.0), (3, 118, 1.0, 1.0))))),
    (wire.MsgType.COMMAND, 3, wire.encode(wire.Command(3, 9, 120, 1.2, 1.7e9, 0.1, -0.3))),
    (wire.MsgType.TRUE_POSE, 1, wire.encode(wire.TruePose(1, 120, 1.2, 0.5, 0.5, 0.0, 0.1, 0.0))),
    (wire.MsgType.ESTOP, None, wire.encode(wire.Estop(True, 1.7e9))),
    (wire.MsgType.ESTOP_ACK, 2, wire.encode(wire.EstopAck(2, True, 1.7e9, 1.7e9))),
    (wire.MsgType.STATUS, "agent-1", wire.encode(wire.Status("agent-1", {"state": "ok"}))),
    (wire.MsgType.DIAG, 1, wire.encode(wire.Diag(1, 120, {"lambda2_hat": 1.5}))),
]

_HUGE = [2**63 - 1, 2**64 - 1, 2**40 + 1]
_FLOATS = [math.nan, math.inf, -math.inf, 1e300, -1e300, 5e-324, -0.0, 1e11]


_OUT_PARTS = [raw for mtype, _rid, raw in SEEDS if mtype is wire.MsgType.AGENT_STATE]
OUTPUT_SEEDS = [
    (wire.MsgType.OUTPUT, 2, wire.encode_output(
        wire.encode(wire.Command(2, 9, 120, 1.2, 1.7e9, 0.1, -0.3)), *_OUT_PARTS,
        wire.encode(wire.Diag(2, 120, {"lambda2_hat": 1.5})))),
]


@st.composite
def mutated(draw: st.DrawFn, seeds: list = SEEDS) -> tuple[wire.MsgType, int | str | None, bytes]:
    mtype, key_id, raw = draw(st.sampled_from(seeds))
    data = bytearray(raw)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "u64", "f64", "truncate", "pad"]))
        at = draw(st.integers(0, max(0, len(data) - 1)))
        if op == "flip" and data:
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "u64" and len(data) >= 8:
            at = min(at, len(data) - 8)
            data[at:at + 8] = struct.pack("<Q", draw(st.sampled_from(_HUGE)))
        elif op == "f64" and len(data) >= 8:
            at = min(at, len(data) - 8)
            data[at:at + 8] = struct.pack("<d", draw(st.sampled_from(_FLOATS)))
        elif op == "truncate":
            del data[at:]
        elif op == "pad":
            data += bytes(draw(st.integers(1, 40)))
    return mtype, key_id, bytes(data)


def _within(rec: wire.Record) -> None:
    """The bounds a consumer may rely on for an accepted record."""
    for name in ("frame", "seq", "step", "round"):
        v = getattr(rec, name, None)
        if v is not None:
            assert 0 <= v <= wire.MAX_FRAME, (name, v)
    for name in ("t_capture", "t_pub", "t_sim", "estop_t_pub"):
        v = getattr(rec, name, None)
        if v is not None:
            assert 0.0 <= v <= wire.MAX_TIME_S, (name, v)
    if isinstance(rec, wire.MocapPose) and rec.occluded:
        return
    for name in ("x", "y", "theta"):
        v = getattr(rec, name, None)
        if v is not None:
            assert abs(v) <= wire.MAX_POSITION_M, (name, v)
    if isinstance(rec, wire.AgentState):
        assert all(abs(v) <= wire.MAX_VALUE for v in (*rec.est, rec.lambda2_hat))
        for rid, stamp, x, y in rec.view:
            assert rid in KNOWN and -1 <= stamp <= wire.MAX_FRAME
            assert abs(x) <= wire.MAX_POSITION_M and abs(y) <= wire.MAX_POSITION_M


@given(mutated())
def test_decode_never_raises_and_accepts_only_bounded_records(case):
    mtype, key_id, data = case
    rec, reason = wire.decode(data, mtype, key_id, KNOWN)
    assert (rec is None) != (reason is None)
    if rec is not None:
        _within(rec)


FRAME_SEEDS = [(wire.MsgType.MOCAP_FRAME, None, wire.encode_mocap_frame([
    wire.encode(wire.MocapPose(1, 120, 1.2, 1.7e9, 0.5, -0.2, 0.1)),
    wire.encode(wire.MocapPose(2, 120, 1.2, 1.7e9, math.nan, math.nan, math.nan, occluded=True)),
    wire.encode(wire.MocapPose(3, 120, 1.2, 1.7e9, -0.5, 0.2, 3.0))]))]


@given(mutated(FRAME_SEEDS))
def test_a_mutated_mocap_frame_never_raises_and_yields_only_bounded_poses(case):
    _, _, data = case
    poses = wire.mocap_frame_poses(data, KNOWN)
    assert len({p.robot_id for p in poses}) == len(poses) <= 3
    for p in poses:
        _within(p)
    # The fleet's positions (obstacles, whom to hear): bounded, known, and every valid
    # unoccluded pose among them where it says it is.
    xy, reason = wire.mocap_frame_xy(data, KNOWN)
    assert (xy is None) != (reason is None)
    for rid, (x, y) in (xy or {}).items():
        assert rid in KNOWN and math.isfinite(x) and math.isfinite(y)
        assert max(abs(x), abs(y)) <= wire.MAX_POSITION_M
    for p in poses:
        if not p.occluded:
            assert xy is not None and xy[p.robot_id] == (p.x, p.y)
    for rid in KNOWN:
        rec, reason = wire.mocap_frame_pose(data, rid, KNOWN)
        assert (rec is None) != (reason is None)
        if rec is not None:
            assert rec.robot_id == rid
            _within(rec)


@given(mutated(OUTPUT_SEEDS))
def test_a_mutated_output_never_raises_and_yields_only_bounded_records(case):
    """An agent Output is split, then each part decoded alone: no mutation of the framing or
    of a part raises, and every record it yields is bounded and of the sender's own id."""
    _, key_id, data = case
    keys = wire.KeySpace("fuzz")
    rejects = wire.RejectCounter()
    recs = wire.decode_samples(keys, keys.out(key_id), data, KNOWN, rejects)
    assert len(recs) <= len(wire.OUTPUT_PARTS)
    assert len({type(r) for r in recs}) == len(recs)
    for rec in recs:
        assert rec.robot_id == key_id
        _within(rec)


def test_every_seed_is_accepted_unmutated():
    keys = wire.KeySpace("fuzz")
    for _, key_id, data in OUTPUT_SEEDS:
        assert len(wire.decode_samples(keys, keys.out(key_id), data, KNOWN)) == 3
    for mtype, key_id, data in SEEDS:
        _rec, reason = wire.decode(data, mtype, key_id, KNOWN)
        assert reason is None, (mtype, reason)


def test_a_64_bit_frame_number_is_rejected_as_out_of_range():
    bad = wire.encode(wire.MocapPose(1, 2**64 - 1, 1.2, 1.7e9, 0.5, -0.2, 0.1))
    assert wire.decode(bad, wire.MsgType.MOCAP_POSE, 1, KNOWN) == (None, "range")


@given(mutated())
def test_an_accepted_mutated_state_never_breaks_the_estimator_stage(case):
    """Whatever decode lets through, the agent's estimator stage takes without raising."""
    mtype, key_id, data = case
    if mtype is not wire.MsgType.AGENT_STATE:
        return
    rec, _ = wire.decode(data, mtype, key_id, KNOWN)
    if rec is None:
        return
    from fiedler.agent.config import ExperimentConfig
    from fiedler.agent.params import agent_params, stage_settings

    cfg = ExperimentConfig.model_validate({"name": "fuzz", "robots": [
        {"id": i, "start": {"x": 0.8 * i, "y": 0.0, "theta_deg": 0.0}, "goal": [0.8 * i, 0.0]}
        for i in (1, 2, 3)]})
    params = agent_params(cfg, 1)
    stage = AgentEstimator(params, cfg.robot_ids, stage_settings(cfg), np.zeros(5))
    stage.receive(rec, (0.8, 0.0))  # as the agent hands it over: the decoded record itself
    est = stage.step(rec.frame + 1, (0.8, 0.0), frozenset({2}), False)
    assert est is not None
