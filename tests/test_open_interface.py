"""bridge.open_interface: exact bytes, the spec's worked examples, third-party vectors, parser."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import pytest
from fiedler.bridge import open_interface as oi
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

# Third-party OI byte vectors, each naming its source: tests/fixtures/PROVENANCE.md.
VECTORS_PATH = Path(__file__).resolve().parent / "fixtures" / "oi_vectors.json"


@pytest.fixture(scope="module")
def vectors() -> dict[str, dict]:
    data = json.loads(VECTORS_PATH.read_text(encoding="utf-8"))
    return {v["id"]: v for v in data["vectors"]} | {"__layout__": data}


# --- encoders -------------------------------------------------------------------------------


def test_spec_drive_example_reverse_arc() -> None:
    assert oi.drive(-200, 500) == bytes([137, 255, 56, 1, 244])


def test_drive_straight_and_turn_in_place_special_radii() -> None:
    assert oi.drive(300, oi.RADIUS_STRAIGHT) == bytes([137, 1, 44, 0x80, 0x00])
    assert oi.drive(300, oi.RADIUS_STRAIGHT_ALT) == bytes([137, 1, 44, 0x7F, 0xFF])
    assert oi.drive(100, oi.RADIUS_TURN_CW) == bytes([137, 0, 100, 0xFF, 0xFF])
    assert oi.drive(100, oi.RADIUS_TURN_CCW) == bytes([137, 0, 100, 0, 1])


@pytest.mark.parametrize(
    ("velocity", "radius"), [(501, 0), (-501, 0), (0, 2001), (0, -2001), (1.5, 0), (True, 0)]
)
def test_drive_out_of_range_raises_with_value(velocity: object, radius: object) -> None:
    with pytest.raises(oi.OIRangeError) as info:
        oi.drive(velocity, radius)  # type: ignore[arg-type]
    assert info.value.value in (velocity, radius)


def test_drive_direct_is_right_wheel_first_big_endian() -> None:
    assert oi.drive_direct(150, 300) == bytes([145, 0, 150, 1, 44])
    assert oi.drive_direct(250, -250) == bytes([145, 0, 250, 255, 6])
    assert oi.drive_direct(-500, 500) == struct.pack(">Bhh", 145, -500, 500)


def test_drive_direct_rejects_values_beyond_500_mm_s() -> None:
    with pytest.raises(oi.OIRangeError) as info:
        oi.drive_direct(501, 0)
    assert info.value.value == 501
    assert isinstance(info.value, oi.OIError)


# (v [m/s], ω [rad/s], wheel base [m]) -> (right, left) [mm/s] on the wire.
TWIST_CASES = [
    (0.0, 0.0, 0.258, (0, 0)),
    (0.2, 0.0, 0.258, (200, 200)),
    (-0.2, 0.0, 0.235, (-200, -200)),
    (0.0, 1.0, 0.258, (129, -129)),  # CCW spin: right forward
    (0.0, -1.0, 0.235, (-118, 118)),  # 117.5 rounds half away from zero
    (0.1, 0.5, 0.258, (165, 36)),  # 164.5 -> 165, 35.5 -> 36
    (0.0005, 0.0, 0.258, (1, 1)),  # half away from zero, not to even
    (-0.0005, 0.0, 0.258, (-1, -1)),
    (0.0285, 0.0, 0.258, (29, 29)),  # 28.5 -> 29 (Python's round() would give 28)
    (0.6, 0.0, 0.258, (500, 500)),  # clamp
    (-0.7, 0.0, 0.258, (-500, -500)),
    (0.4, 2.0, 0.258, (500, 142)),  # right 658 clamped on its own, left kept
    (0.0, -10.0, 0.235, (-500, 500)),
]


@pytest.mark.parametrize(("v", "omega", "b", "wheels"), TWIST_CASES)
def test_drive_direct_from_twist_exact_bytes(
    v: float, omega: float, b: float, wheels: tuple[int, int]
) -> None:
    assert oi.drive_direct_from_twist(v, omega, b) == struct.pack(">Bhh", 145, *wheels)


@pytest.mark.parametrize(
    ("v", "omega", "b"),
    [(math.nan, 0.0, 0.258), (0.0, math.inf, 0.258), (0.1, 0.0, 0.0), (0.1, 0.0, math.nan)],
)
def test_drive_direct_from_twist_rejects_non_finite(v: float, omega: float, b: float) -> None:
    with pytest.raises(oi.OIRangeError):
        oi.drive_direct_from_twist(v, omega, b)


def test_mode_and_stream_commands() -> None:
    assert oi.start() == oi.passive() == bytes([128])
    assert oi.safe() == bytes([131])
    assert oi.full() == bytes([132])
    assert oi.stop() == bytes([173])
    assert oi.reset() == bytes([7])
    assert oi.baud(57600) == bytes([129, 10])
    assert oi.baud(115200) == bytes([129, 11])
    assert oi.sensors(7) == bytes([142, 7])
    assert oi.query_list([7, 13]) == bytes([149, 2, 7, 13])
    assert oi.stream([29, 13]) == bytes([148, 2, 29, 13])
    assert oi.pause_resume_stream(False) == bytes([150, 0])
    assert oi.pause_resume_stream(True) == bytes([150, 1])


def test_bad_command_arguments_raise_oierror_carrying_the_value() -> None:
    with pytest.raises(oi.OIRangeError) as e1:
        oi.baud(12345)
    assert e1.value.value == 12345
    with pytest.raises(oi.UnknownPacketError) as e2:
        oi.stream([7, 99])
    assert e2.value.value == 99
    with pytest.raises(oi.OIRangeError):
        oi.query_list([])
    with pytest.raises(oi.OIRangeError):
        oi.sensors(300)


# --- third-party vectors (tests/fixtures/oi_vectors.json) -----------------------------------

ENCODER_VECTORS = {
    "spec2_drive_reverse_arc": lambda: oi.drive(-200, 500),
    "hagelund_cmd_drive_m200_r500": lambda: oi.drive(-200, 500),
    "spec2_stream_request_29_13": lambda: oi.stream([29, 13]),
    "hagelund_cmd_stream_29_13": lambda: oi.stream([29, 13]),
    "spec2_query_list_7_13": lambda: oi.query_list([7, 13]),
    "spec1_query_list_9_13": lambda: oi.query_list([9, 13]),
    "hagelund_cmd_query_list_35_15": lambda: oi.query_list([35, 15]),
    "hagelund_cmd_start": oi.start,
    "hagelund_cmd_safe": oi.safe,
    "hagelund_cmd_full": oi.full,
    "hagelund_cmd_control": lambda: bytes([oi.Opcode.CONTROL]),
    "hagelund_cmd_baud_57600": lambda: oi.baud(57600),
    "hagelund_cmd_drive_direct_L300_R150": lambda: oi.drive_direct(150, 300),
    "goirobot_cmd_drive_direct_Lm250_R250": lambda: oi.drive_direct(250, -250),
    "hagelund_cmd_pause_resume_on": lambda: oi.pause_resume_stream(True),
    "hagelund_cmd_pause_resume_off": lambda: oi.pause_resume_stream(False),
    # Drive with the straight radius, inside the spec's "Drive 40 cm and stop" script.
    "spec1_script_drive_40cm_stop": lambda: oi.drive(300, oi.RADIUS_STRAIGHT),
}


@pytest.mark.parametrize("vector_id", sorted(ENCODER_VECTORS))
def test_encoders_match_third_party_vectors(vectors: dict, vector_id: str) -> None:
    expected = bytes(vectors[vector_id]["bytes"])
    got = ENCODER_VECTORS[vector_id]()
    if vector_id == "spec1_script_drive_40cm_stop":
        assert expected[2:7] == got  # [152][13] then the Drive command
        assert expected[-5:] == oi.drive(0, 0)
    else:
        assert got == expected


def test_every_command_vector_starts_with_a_known_opcode(vectors: dict) -> None:
    commands = [v for v in vectors.values() if v.get("kind") == "command"]
    assert len(commands) > 30
    for v in commands:
        assert v["bytes"][0] in set(oi.Opcode), v["id"]


def test_spec_stream_frame_checks_out_and_decodes(vectors: dict) -> None:
    frame = bytes(vectors["spec2_stream_frame_29_13"]["bytes"])
    assert frame == bytes([19, 5, 29, 2, 25, 13, 0, 163])
    assert sum(frame) & 0xFF == 0
    assert oi.checksum(frame[:-1]) == 163
    got = oi.StreamParser([29, 13]).feed(frame)
    assert len(got) == 1
    # Bytes 2, 25 are 0x0219 = 537. The spec's prose says 549 (0x0225), i.e. it read "25" as
    # hex; the bytes and checksum are what the robot sends, so the bytes win.
    assert dict(got[0].values) == {29: 2 * 256 + 25, 13: 0}
    assert oi.encode_stream_frame([(29, 537), (13, 0)]) == frame


def test_packet_table_matches_the_spec_layout_in_the_fixture(vectors: dict) -> None:
    layout = vectors["__layout__"]["single_packet_layout_create2"]
    assert {int(k) for k in layout} == set(oi.SENSOR_PACKETS)
    for key, row in layout.items():
        spec = oi.SENSOR_PACKETS[int(key)]
        assert (spec.size, spec.signed, spec.name) == (row["bytes"], row["signed"], row["name"])
    for key, row in vectors["__layout__"]["group_packet_sizes_create2"].items():
        assert oi.packet_size(int(key)) == row["bytes"], key


@pytest.mark.parametrize(
    "vector_id",
    [
        "hagelund_packet100_payload",
        "hagelund_packet6_payload",
        "hagelund_packet107_payload",
        "goirobot_packet100_payload",
        "goirobot_packet2_payload",
    ],
)
def test_group_payloads_decode_as_the_spec_layout(vectors: dict, vector_id: str) -> None:
    v = vectors[vector_id]
    got = oi.decode_group(v["group"], bytes(v["bytes"]))
    expected = {int(k): row["value"] for k, row in v["decoded_per_spec_layout"].items()}
    assert got == expected


def test_encoders_43_left_44_right_per_spec_not_the_library_labels(vectors: dict) -> None:
    v = vectors["hagelund_packet100_payload"]
    s = oi.sensor_state(oi.decode_group(100, bytes(v["bytes"])), "create2")
    # The library calls 43 "right" (40000); the spec, and we, call 43 the LEFT encoder.
    assert s.left_encoder == 40000
    assert s.right_encoder == 50000
    assert (s.bump_left, s.bump_right, s.wheel_drop_left, s.wheel_drop_right) == (
        True,
        False,
        True,
        False,
    )
    assert s.voltage_mv == 17000 and s.battery_v == pytest.approx(17.0)
    assert s.current_ma == -4000 and s.temperature_c == 22
    assert (s.charge_mah, s.capacity_mah) == (5000, 10000)
    assert s.oi_mode is oi.OIMode.SAFE
    assert s.charging_state == oi.ChargingState.FULL_CHARGING
    assert (s.distance_mm, s.angle_deg) == (300, -90)


def test_single_packet_replies_decode(vectors: dict) -> None:
    bits = oi.decode_packet(7, bytes(vectors["hagelund_resp_sensors7"]["bytes"]))
    s = oi.sensor_state({7: bits}, "create2")
    assert s.bumped and s.wheel_dropped
    reply = bytes(vectors["hagelund_resp_query_35_15"]["bytes"])
    assert oi.decode_packet(35, reply[:1]) == oi.OIMode.SAFE
    assert oi.decode_packet(15, reply[1:]) == 42


# --- decoding -------------------------------------------------------------------------------


def test_sensor_state_fields_none_when_not_streamed_and_mode_out_of_range() -> None:
    s = oi.sensor_state({22: 15000, 35: 4}, "create2")
    assert s.bump_left is None and s.left_encoder is None
    assert s.oi_mode is None and s.raw[35] == 4  # a Roomba 6xx "mode + 1" report
    assert s.battery_v == pytest.approx(15.0)


def test_caster_drop_bit_counts_as_wheel_drop_on_create1_only() -> None:
    assert oi.sensor_state({7: 0b10000}, "create1").wheel_dropped
    assert not oi.sensor_state({7: 0b10000}, "create2").wheel_dropped


def test_encoder_delta_handles_rollover() -> None:
    assert oi.encoder_delta(65530, 4) == 10
    assert oi.encoder_delta(4, 65530) == -10
    assert oi.encoder_delta(100, 100) == 0


def test_decode_errors_carry_the_bad_bytes() -> None:
    with pytest.raises(oi.MalformedSensorDataError):
        oi.decode_packet(22, b"\x01")
    with pytest.raises(oi.UnknownPacketError) as info:
        oi.decode_stream_payload(bytes([200, 1]))
    assert info.value.value == 200
    with pytest.raises(oi.MalformedSensorDataError):
        oi.decode_stream_payload(bytes([22, 1]))
    with pytest.raises(oi.OIRangeError):
        oi.encode_packet(7, 300)


def test_packet_availability_per_model() -> None:
    assert oi.packet_available(19, "create1") and oi.packet_available(19, "create2")
    assert not oi.packet_available(43, "create1") and oi.packet_available(43, "create2")
    assert not oi.packet_available(100, "create1") and oi.packet_available(100, "create2")
    for model, ids in oi.STREAM_PACKETS.items():
        assert all(oi.packet_available(i, model) for i in ids)  # type: ignore[arg-type]
        # the frame fits the link budget: 86 bytes / 15 ms at 57600
        assert 3 + sum(1 + oi.packet_size(i) for i in ids) <= 86


# --- stream parser --------------------------------------------------------------------------

IDS = oi.STREAM_PACKETS["create2"]


def _frame(k: int) -> bytes:
    """A valid create2 stream frame whose values depend on k."""
    values = {7: k % 4, 21: 0, 22: 14000 + k, 23: -k, 24: 20, 25: k, 26: 3000, 35: 2}
    values |= {43: (k * 37) & 0xFFFF, 44: (k * 91) & 0xFFFF}
    return oi.encode_stream_frame([(i, values[i]) for i in IDS])


def test_parser_returns_frames_split_across_feeds() -> None:
    p = oi.StreamParser(IDS)
    data = _frame(1) + _frame(2)
    got = []
    for i in range(len(data)):
        got += p.feed(data[i : i + 1])
    assert [f.values[22] for f in got] == [14001, 14002]
    assert p.counters.frames == 2 and p.counters.skipped_bytes == 0


def test_parser_counts_a_corrupt_frame_and_keeps_the_next() -> None:
    p = oi.StreamParser(IDS)
    bad = bytearray(_frame(1))
    bad[5] ^= 0x40
    got = p.feed(_frame(0) + bytes(bad) + _frame(2))
    assert [f.values[22] for f in got] == [14000, 14002]
    assert p.counters.corrupt_frames == 1


def test_parser_resyncs_after_garbage_containing_false_headers() -> None:
    p = oi.StreamParser(IDS)
    garbage = bytes([19, 26, 7, 19, 19, 5, 0, 19, 255, 19])
    got = p.feed(garbage + _frame(3) + bytes([19]) + _frame(4))
    assert [f.values[22] for f in got] == [14003, 14004]
    assert p.counters.skipped_bytes == len(garbage) + 1


def test_parser_recovers_a_frame_that_starts_inside_a_truncated_one() -> None:
    p = oi.StreamParser(IDS)
    truncated = _frame(5)[:12]  # the cable glitched mid-frame
    got = p.feed(truncated + _frame(6))
    assert [f.values[22] for f in got] == [14006]


def test_parser_without_layout_uses_the_packet_table() -> None:
    p = oi.StreamParser()
    got = p.feed(b"\x00\x13\x00" + bytes([19, 5, 29, 2, 25, 13, 0, 163]))
    assert [dict(f.values) for f in got] == [{29: 537, 13: 0}]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.tuples(st.integers(0, 10_000), st.binary(max_size=40), st.integers(0, 3)),
        max_size=12,
    ),
    st.binary(max_size=40),
    st.lists(st.integers(1, 29), max_size=6),
)
def test_parser_recovers_every_valid_frame_among_random_garbage(
    chunks: list[tuple[int, bytes, int]], tail: bytes, cuts: list[int]
) -> None:
    """Garbage (including truncated frames) before each valid frame; random feed splits."""
    stream = bytearray()
    expected = []
    for k, garbage, mode in chunks:
        if mode == 1:
            garbage = garbage + _frame(k + 1)[: len(garbage) % 28]  # truncated frame
        elif mode == 2:
            bad = bytearray(_frame(k + 2))
            bad[len(garbage) % 28] ^= 0x11  # corrupt frame
            garbage = bytes(bad) + garbage
        stream += garbage
        f = _frame(k)
        stream += f
        expected.append(f[2:-1])
    stream += tail
    parser = oi.StreamParser(IDS)
    got: list[bytes] = []
    pos = 0
    for cut in cuts:
        got += [f.payload for f in parser.feed(bytes(stream[pos : pos + cut]))]
        pos += cut
    got += [f.payload for f in parser.feed(bytes(stream[pos:]))]
    assert got == expected
    assert parser.counters.frames == len(expected)


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=600))
def test_parser_never_crashes_on_random_bytes(data: bytes) -> None:
    for parser in (oi.StreamParser(IDS), oi.StreamParser()):
        frames = parser.feed(data)
        for f in frames:
            assert dict(f.values) == oi.decode_stream_payload(f.payload)
        assert parser.buffered <= len(data)
        c = parser.counters
        consumed = sum(len(f.payload) + 3 for f in frames)
        assert consumed + c.skipped_bytes + parser.buffered == len(data)
