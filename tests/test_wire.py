"""The wire schema: round trips, key space, and validation that drops instead of raising."""

from __future__ import annotations

import dataclasses
import math
import struct

import pytest
from fiedler.agent.net import wire
from hypothesis import given, settings
from hypothesis import strategies as st

KNOWN = frozenset({1, 2, 3})
KEYS = wire.KeySpace("testfleet")

RECORDS: list[tuple[wire.Record, wire.MsgType, object]] = [
    (wire.MocapPose(2, 17, 0.17, 1.7e9, 0.5, -1.25, 3.0), wire.MsgType.MOCAP_POSE, 2),
    (wire.MocapPose(2, 18, 0.18, 1.7e9, math.nan, math.nan, math.nan, occluded=True),
     wire.MsgType.MOCAP_POSE, 2),
    (wire.AgentState(3, 9, 17, 0.17, 1.7e9, 0.1, 0.2, -0.3, (1.0, 2.0, 3.0, 4.0, 5.0), 0.8,
                     True), wire.MsgType.AGENT_STATE, 3),
    (wire.Command(1, 4, 17, 0.17, 1.7e9, 0.25, -1.5), wire.MsgType.COMMAND, 1),
    (wire.TruePose(1, 200, 2.0, 0.1, 0.2, 0.3, 0.0, 0.0), wire.MsgType.TRUE_POSE, 1),
    (wire.Estop(True, 1.7e9), wire.MsgType.ESTOP, None),
    (wire.Status("agent-1", {"state": "warm-up", "counters": {"ticks": 3}}),
     wire.MsgType.STATUS, "agent-1"),
    (wire.Diag(2, 5, {"lambda2_hat": 1.5, "tau": [0.1, 0.2]}), wire.MsgType.DIAG, 2),
]


@pytest.mark.parametrize(("rec", "mtype", "key_id"), RECORDS)
def test_every_record_round_trips(rec: wire.Record, mtype: wire.MsgType, key_id: object) -> None:
    data = wire.encode(rec)
    got, reason = wire.decode(data, mtype, key_id, KNOWN)  # type: ignore[arg-type]
    assert reason is None
    if isinstance(rec, wire.MocapPose) and rec.occluded:
        assert isinstance(got, wire.MocapPose) and got.occluded and math.isnan(got.x)
    else:
        assert got == rec


def test_floats_travel_as_float64_bit_exact() -> None:
    x = 0.1 + 0.2  # not representable in float32
    rec = wire.MocapPose(1, 0, 0.0, 0.0, x, -x, math.pi)
    got, _ = wire.decode(wire.encode(rec), wire.MsgType.MOCAP_POSE, 1, KNOWN)
    assert isinstance(got, wire.MocapPose) and got.x == x and got.theta == math.pi


def test_encode_refuses_non_finite_values() -> None:
    with pytest.raises(ValueError, match="non-finite"):
        wire.encode(wire.MocapPose(1, 0, 0.0, 0.0, math.nan, 0.0, 0.0))
    with pytest.raises(ValueError, match="non-finite"):
        wire.encode(wire.Command(1, 0, 0, 0.0, 0.0, math.inf, 0.0))


def test_status_json_drops_non_finite_floats_to_null() -> None:
    data = wire.encode(wire.Status("mocap", {"latency": math.nan}))
    got, _ = wire.decode(data, wire.MsgType.STATUS, "mocap")
    assert isinstance(got, wire.Status) and got.body == {"latency": None}


def _raw_mocap(rid: int, x: float, flags: int = 0) -> bytes:
    body = struct.pack("<HBQdd3d", rid, flags, 1, 0.0, 0.0, x, 0.0, 0.0)
    return wire.HEADER.pack(wire.MAGIC, wire.VERSION, int(wire.MsgType.MOCAP_POSE)) + body


@pytest.mark.parametrize(
    ("payload", "key_id", "reason"),
    [
        (b"", 1, "size"),
        (b"FD\x01", 1, "size"),
        (b"XX" + _raw_mocap(1, 0.0)[2:], 1, "magic"),
        (b"FD\x09" + _raw_mocap(1, 0.0)[3:], 1, "version"),
        (_raw_mocap(1, 0.0)[:-1], 1, "size"),
        (_raw_mocap(1, 0.0) + b"\x00", 1, "size"),
        (_raw_mocap(1, math.nan), 1, "nonfinite"),
        (_raw_mocap(1, math.inf), 1, "nonfinite"),
        (_raw_mocap(1, 0.0, flags=0x80), 1, "flags"),
        (_raw_mocap(2, 0.0), 1, "id"),
        (_raw_mocap(42, 0.0), 42, "unknown_id"),
        (wire.encode(wire.Command(1, 0, 0, 0.0, 0.0, 0.0, 0.0)), 1, "type"),
        (b"\x00" * 100_000, 1, "size"),
    ],
)
def test_invalid_mocap_payloads_are_rejected_with_a_reason(
    payload: bytes, key_id: int, reason: str
) -> None:
    rec, why = wire.decode(payload, wire.MsgType.MOCAP_POSE, key_id, KNOWN)
    assert rec is None and why == reason


def test_status_must_be_a_json_object_naming_its_key() -> None:
    head = wire.HEADER.pack(wire.MAGIC, wire.VERSION, int(wire.MsgType.STATUS))
    for body, reason in [(b"[1,2]", "json"), (b"\xff\xfe", "json"), (b'{"process": 3}', "json"),
                         (b'{"process": "x", "v": NaN}', "json"),
                         (b'{"process": "bridge-2"}', "id")]:
        rec, why = wire.decode(head + body, wire.MsgType.STATUS, "bridge-1")
        assert rec is None and why == reason


def test_key_space_classifies_every_key() -> None:
    k = KEYS
    assert k.classify(k.mocap) == (wire.MsgType.MOCAP_FRAME, "")
    assert k.classify(k.ns + "/mocap/3") == (None, None)  # before one frame for the fleet
    assert k.classify(k.out(2)) == (wire.MsgType.OUTPUT, "2")
    assert k.classify(k.ns + "/agent/2/state") == (None, None)  # before one Output per frame
    assert k.classify(k.truth(1)) == (wire.MsgType.TRUE_POSE, "1")
    assert k.classify(k.status("agent-1")) == (wire.MsgType.STATUS, "agent-1")
    assert k.classify(k.estop) == (wire.MsgType.ESTOP, "")
    assert k.classify(k.alive("bridge", 4)) == (None, "bridge/4")
    assert k.classify("fiedler/other/mocap/1") == (None, None)
    assert k.classify(k.ns + "/mocap/1/extra") == (None, None)


def test_fleet_names_must_be_one_key_chunk() -> None:
    for bad in ("", "a/b", "a*", "x$", "sp ace"):
        with pytest.raises(ValueError, match="fleet"):
            wire.KeySpace(bad)


def test_decode_sample_counts_rejects_by_kind_and_reason() -> None:
    rejects = wire.RejectCounter()
    good = wire.encode_output(wire.encode(wire.Command(1, 0, 0, 0.0, 0.0, 0.1, 0.0)))
    assert wire.decode_sample(KEYS, KEYS.out(1), good, KNOWN, rejects) is not None
    assert wire.decode_sample(KEYS, KEYS.out(7), good, KNOWN, rejects) is None
    assert wire.decode_sample(KEYS, KEYS.out("x"), good, KNOWN, rejects) is None
    assert wire.decode_sample(KEYS, KEYS.out(2), good, KNOWN, rejects) is None
    assert wire.decode_sample(KEYS, KEYS.out(1), good[:-1], KNOWN, rejects) is None
    assert wire.decode_sample(KEYS, KEYS.ns + "/bogus", good, KNOWN, rejects) is None
    assert rejects.as_dict() == {"output.unknown_id": 2, "command.id": 1, "output.size": 1,
                                 "key.unknown": 1}


def _output_parts() -> tuple[bytes, bytes, bytes]:
    cmd = wire.encode(wire.Command(2, 5, 40, 0.4, 0.41, 0.2, -0.1))
    state = wire.encode(wire.AgentState(2, 5, 40, 0.4, 0.41, 1.0, 2.0, 0.5,
                                        (0.1, 0.2, 0.3, 0.4, 0.5), 1.7, True,
                                        view=((1, 39, 0.5, 0.5), (3, 38, 1.5, 2.5))))
    diag = wire.encode(wire.Diag(2, 40, {"lambda2_hat": 1.7}))
    return cmd, state, diag


def test_output_carries_each_part_and_every_consumer_takes_its_own() -> None:
    cmd, state, diag = _output_parts()
    out = wire.encode_output(cmd, state, diag)
    parts, why = wire.split_output(out)
    assert why is None and parts == {wire.MsgType.COMMAND: cmd, wire.MsgType.AGENT_STATE: state,
                                     wire.MsgType.DIAG: diag}
    recs = wire.decode_samples(KEYS, KEYS.out(2), out, KNOWN)
    assert [type(r).__name__ for r in recs] == ["Command", "AgentState", "Diag"]
    assert recs[1].view == ((1, 39, 0.5, 0.5), (3, 38, 1.5, 2.5))  # type: ignore[union-attr]
    # the state alone (a lockstep re-send) and the command alone (a zero command)
    assert list(wire.split_output(wire.encode_output(None, state))[0]) == \
        [wire.MsgType.AGENT_STATE]  # type: ignore[arg-type]
    assert isinstance(wire.decode_sample(KEYS, KEYS.out(2), wire.encode_output(cmd), KNOWN),
                      wire.Command)


def test_output_framing_is_checked_before_any_part_is_read() -> None:
    cmd, state, _diag = _output_parts()
    out = wire.encode_output(cmd, state)
    status = wire.encode(wire.Status("agent-2", {}))
    bad = {
        "repeat": wire.encode_output(cmd, cmd),
        "type": wire.encode_output(cmd, status),  # a Status smuggled into an Output
        "size": out + b"\0",  # trailing bytes
    }
    for reason, payload in bad.items():
        assert wire.split_output(payload) == (None, reason), reason
    assert wire.split_output(out[:4] + b"\0")[1] == "size"  # no parts
    assert wire.split_output(out[:4] + b"\4" + out[5:])[1] == "size"  # more parts than types
    assert wire.split_output(out[:6] + b"\xff" + out[7:])[1] == "size"  # a part too long
    assert wire.split_output(cmd)[1] == "type"  # a bare record is no Output
    # a part that frames well but is itself bad is rejected as that record, alone
    rejects = wire.RejectCounter()
    other = wire.encode(wire.Command(3, 5, 40, 0.4, 0.41, 0.2, -0.1))
    recs = wire.decode_samples(KEYS, KEYS.out(2), wire.encode_output(other, state), KNOWN,
                               rejects)
    assert [type(r).__name__ for r in recs] == ["AgentState"]
    assert rejects.as_dict() == {"command.id": 1}


@settings(max_examples=400, deadline=None)
@given(payload=st.binary(max_size=200), mtype=st.sampled_from(list(wire.MsgType)))
def test_random_bytes_never_raise(payload: bytes, mtype: wire.MsgType) -> None:
    rec, reason = wire.decode(payload, mtype, 1, KNOWN)
    assert (rec is None) != (reason is None)


@settings(max_examples=200, deadline=None)
@given(rec=st.sampled_from([r for r, _, _ in RECORDS]), data=st.data())
def test_mutated_records_never_raise_and_never_carry_non_finite_poses(
    rec: wire.Record, data: st.DataObject
) -> None:
    raw = bytearray(wire.encode(rec))
    i = data.draw(st.integers(0, len(raw) - 1))
    raw[i] = data.draw(st.integers(0, 255))
    mtype = next(m for r, m, _ in RECORDS if r is rec)
    got, _ = wire.decode(bytes(raw), mtype, None, KNOWN)
    if isinstance(got, wire.MocapPose) and not got.occluded:
        assert all(math.isfinite(v) for v in (got.x, got.y, got.theta))
    if isinstance(got, wire.Command):
        assert math.isfinite(got.v) and math.isfinite(got.omega)


def _state_with_view(x: float, y: float, view: tuple[tuple[int, int, float, float], ...]
                     ) -> wire.AgentState:
    return wire.AgentState(3, 9, 17, 0.17, 1.7e9, x, y, -0.3, (1.0, 2.0, 3.0, 4.0, 5.0), 0.8,
                           True, view=view)


@settings(max_examples=200, deadline=None)
@given(x=st.floats(-20, 20), y=st.floats(-20, 20), d=st.floats(0.0, 30.0),
       n=st.integers(0, 3))
def test_a_far_senders_view_is_left_unparsed_and_everything_else_is_the_same(
    x: float, y: float, d: float, n: int
) -> None:
    """decode(view_within=(0, 0, d)): the same record as a full decode, with an empty view
    exactly when the sender stands d or farther from (0, 0) (issue 9: the agent's intake)."""
    view = tuple((i, 100 + i, 0.5 * i, -0.5 * i) for i in sorted(KNOWN)[:n])
    raw = wire.encode(_state_with_view(x, y, view))
    full, _ = wire.decode(raw, wire.MsgType.AGENT_STATE, 3, KNOWN)
    lazy, _ = wire.decode(raw, wire.MsgType.AGENT_STATE, 3, KNOWN, (0.0, 0.0, d))
    assert isinstance(full, wire.AgentState) and isinstance(lazy, wire.AgentState)
    far = math.hypot(x, y) >= d
    assert lazy.view == (() if far else full.view)
    assert dataclasses.replace(lazy, view=full.view) == full
    assert wire.state_view_count(raw) == n


def test_a_bad_view_is_rejected_only_where_it_is_read() -> None:
    """A non-finite view entry rejects the record from a near sender; from a far one the
    view is not read, the rest of the record is checked as always."""
    good = wire.encode(_state_with_view(5.0, 0.0, ((1, 1, 7.25, 0.0),)))
    marker = struct.pack("<d", 7.25)
    assert good.count(marker) == 1  # the view entry's x, nowhere else
    bad = good.replace(marker, struct.pack("<d", math.nan))  # encode() refuses to write it
    assert wire.decode(bad, wire.MsgType.AGENT_STATE, 3, KNOWN, (0.0, 0.0, 10.0)) \
        == (None, "nonfinite")
    rec, _ = wire.decode(bad, wire.MsgType.AGENT_STATE, 3, KNOWN, (0.0, 0.0, 3.0))
    assert isinstance(rec, wire.AgentState) and rec.view == ()
    nan_pose = good.replace(struct.pack("<d", 5.0), struct.pack("<d", math.nan), 1)
    assert wire.decode(nan_pose, wire.MsgType.AGENT_STATE, 3, KNOWN, (0.0, 0.0, 3.0)) \
        == (None, "nonfinite")
    assert wire.state_view_count(b"\x00" * 3) == 0


def test_mocap_frame_carries_every_robot_and_each_agent_decodes_only_its_own() -> None:
    poses = [wire.MocapPose(1, 40, 0.4, 0.41, 1.0, 2.0, 0.5),
             wire.MocapPose(2, 40, 0.4, 0.41, math.nan, math.nan, math.nan, occluded=True),
             wire.MocapPose(3, 40, 0.4, 0.41, -1.0, 0.0, 3.0)]
    frame = wire.encode_mocap_frame([wire.encode(p) for p in poses])
    assert len(frame) == wire.HEADER.size + 2 + 3 * (len(wire.encode(poses[0])) - 4)
    got = wire.decode_samples(KEYS, KEYS.mocap, frame, KNOWN)
    assert got[0] == poses[0] and got[2] == poses[2] and got[1].occluded  # type: ignore[union-attr]
    assert wire.mocap_frame_pose(frame, 3, KNOWN) == (poses[2], None)
    assert wire.mocap_frame_pose(frame, 2, KNOWN)[0].occluded  # type: ignore[union-attr]
    assert wire.mocap_frame_pose(wire.encode_mocap_frame([]), 3, KNOWN) == (None, "absent")
    # every position at once (obstacles, whom to hear): the occluded robot has none
    assert wire.mocap_frame_xy(frame, KNOWN) == ({1: (1.0, 2.0), 3: (-1.0, 0.0)}, None)
    assert wire.mocap_frame_xy(frame, frozenset({1})) == ({1: (1.0, 2.0)}, None)
    assert wire.mocap_frame_xy(frame[:-1], KNOWN) == (None, "size")


def test_mocap_frame_framing_and_entries_are_checked_apart() -> None:
    good = wire.encode(wire.MocapPose(1, 40, 0.4, 0.41, 1.0, 2.0, 0.5))
    bad = wire.encode(wire.MocapPose(3, 2**50, 0.4, 0.41, 1.0, 2.0, 0.5))  # frame out of range
    frame = wire.encode_mocap_frame([good, bad])
    rejects = wire.RejectCounter()
    assert [p.robot_id for p in wire.mocap_frame_poses(frame, KNOWN, rejects)] == [1]
    assert rejects.as_dict() == {"mocap_pose.range": 1}  # one bad entry costs only itself
    assert wire.mocap_frame_pose(frame, 1, KNOWN)[1] is None
    assert wire.mocap_frame_pose(frame, 3, KNOWN) == (None, "range")
    for payload, reason in [(wire.encode_mocap_frame([good, good]), "repeat"),
                            (frame[:-1], "size"), (frame + b"\0", "size"),
                            (frame[:4] + b"\x05\x00" + frame[6:], "size"), (good, "type")]:
        assert wire.mocap_frame_pose(payload, 1, KNOWN) == (None, reason), reason
        r = wire.RejectCounter()
        assert wire.mocap_frame_poses(payload, KNOWN, r) == []
        assert r.as_dict() == {f"mocap_frame.{reason}": 1}
