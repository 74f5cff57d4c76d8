"""Tracker UDP datagram parser: layout, checks, heading, fuzzing (docs/vicon.md#udp-datagram)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from fiedler.mocap.errors import (
    BadItemName,
    BadItemSize,
    DegenerateHeading,
    ItemCountMismatch,
    MocapParseError,
    NonFiniteValue,
    TruncatedHeader,
    UnknownItemId,
)
from fiedler.mocap.vicon_datagram import (
    ViconItem,
    item_pose2d,
    pack_datagram,
    parse_datagram,
    yaw_from_euler_xyz,
)
from hypothesis import given, settings
from hypothesis import strategies as st


def independent_pack(frame: int, objects: list[tuple[str, tuple[float, ...]]],
                     *, item_id: int = 0, size: int = 72) -> bytes:
    """Byte-by-byte packer written from the offset table, independent of pack_datagram."""
    out = bytearray(frame.to_bytes(4, "little"))
    out.append(len(objects))
    for name, values in objects:
        out.append(item_id)
        out += size.to_bytes(2, "little")
        raw = name.encode("ascii")
        out += raw + b"\x00" * (24 - len(raw))
        for v in values:
            out += struct.pack("<d", v)
    return bytes(out)


def test_single_object_is_80_bytes_with_documented_offsets() -> None:
    d = independent_pack(7, [("create1", (1.0, 2.0, 3.0, 0.1, 0.2, 0.3))])
    assert len(d) == 80
    assert struct.unpack_from("<d", d, 32)[0] == 1.0  # x at 32 (yambati03)
    assert struct.unpack_from("<d", d, 72)[0] == 0.3  # rz at 72
    f = parse_datagram(d)
    assert f.frame_number == 7
    assert f.items == (ViconItem("create1", (1.0, 2.0, 3.0), (0.1, 0.2, 0.3)),)


def test_multi_object_frame_parses_every_item_in_order() -> None:
    objs = [(f"create{i}", (100.0 * i, -50.0 * i, 80.0, 0.0, 0.0, 0.1 * i)) for i in range(1, 14)]
    f = parse_datagram(independent_pack(123456, objs))
    assert f.frame_number == 123456
    assert [it.name for it in f.items] == [o[0] for o in objs]
    assert f.items[12].translation_mm == (1300.0, -650.0, 80.0)
    assert f.items[12].rotation_rad == (0.0, 0.0, pytest.approx(1.3))


def test_empty_frame_is_valid() -> None:
    assert parse_datagram(independent_pack(5, [])).items == ()


def test_pose2d_is_in_metres_and_radians() -> None:
    f = parse_datagram(independent_pack(1, [("r", (1500.0, -250.0, 90.0, 0.0, 0.0, 1.0))]))
    p = item_pose2d(f.items[0])
    assert (p.x, p.y, p.theta) == (1.5, -0.25, pytest.approx(1.0))


def test_truncated_header_raises_with_length() -> None:
    with pytest.raises(TruncatedHeader) as e:
        parse_datagram(b"\x01\x00\x00")
    assert e.value.value == 3


def test_item_count_mismatch_raises() -> None:
    d = independent_pack(1, [("a", (0.0,) * 5 + (1.0,))])
    with pytest.raises(ItemCountMismatch) as e:
        parse_datagram(d[:-1])
    assert e.value.value == (1, 79)
    with pytest.raises(ItemCountMismatch):
        parse_datagram(d + b"\x00")


def test_item_data_size_other_than_72_raises() -> None:
    with pytest.raises(BadItemSize) as e:
        parse_datagram(independent_pack(1, [("a", (1.0,) * 6)], size=71))
    assert e.value.value == 71


def test_unknown_item_id_raises() -> None:
    with pytest.raises(UnknownItemId):
        parse_datagram(independent_pack(1, [("a", (1.0,) * 6)], item_id=3))


@pytest.mark.parametrize("raw", [b"A" * 24, b"cr\xe9ate\x00".ljust(24, b"\x00"),
                                 b"\x00" * 24, b"a\tb\x00".ljust(24, b"\x00")])
def test_bad_names_raise(raw: bytes) -> None:
    d = bytearray(independent_pack(1, [("x", (1.0,) * 6)]))
    d[8:32] = raw
    with pytest.raises(BadItemName):
        parse_datagram(bytes(d))


def test_duplicate_names_raise() -> None:
    with pytest.raises(BadItemName):
        parse_datagram(independent_pack(1, [("a", (1.0,) * 6), ("a", (2.0,) * 6)]))


def test_garbage_after_the_terminator_is_padding() -> None:
    d = bytearray(independent_pack(1, [("ab", (1.0,) * 6)]))
    d[11:32] = b"\xff" * 21  # name bytes 3..23 after 'ab\0'
    assert parse_datagram(bytes(d)).items[0].name == "ab"


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_values_raise_with_value(bad: float) -> None:
    with pytest.raises(NonFiniteValue) as e:
        parse_datagram(independent_pack(1, [("a", (1.0, 2.0, bad, 0.0, 0.0, 0.0))]))
    assert not math.isfinite(e.value.value)
    assert "TransZ" in str(e.value)


def _rot(rx: float, ry: float, rz: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = (math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry),
                              math.cos(rz), math.sin(rz))
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rx @ Ry @ Rz


@given(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-math.pi, math.pi))
@settings(max_examples=200, deadline=None)
def test_yaw_is_heading_of_body_x_axis(rx: float, ry: float, rz: float) -> None:
    x_axis = _rot(rx, ry, rz)[:, 0]
    expected = math.atan2(x_axis[1], x_axis[0])
    assert abs(math.remainder(yaw_from_euler_xyz(rx, ry, rz) - expected, math.tau)) < 1e-9


def test_yaw_equals_rz_without_roll_and_pitch() -> None:
    for rz in (-3.0, -1.0, 0.0, 0.5, 3.1):
        assert yaw_from_euler_xyz(0.0, 0.0, rz) == pytest.approx(rz)


def test_yaw_differs_from_rz_when_tilted() -> None:
    # Rolled 90° then yawed: rz alone would say 45°, the body x-axis points elsewhere.
    assert abs(yaw_from_euler_xyz(math.pi / 2, 0.3, math.pi / 4) - math.pi / 4) > 0.05


def test_vertical_x_axis_has_no_heading() -> None:
    with pytest.raises(DegenerateHeading):
        yaw_from_euler_xyz(0.0, math.pi / 2, 0.0)


def test_pack_round_trips_through_the_parser() -> None:
    items = [ViconItem("create1", (1.0, 2.0, 3.0), (0.1, -0.2, 0.3)),
             ViconItem("create2", (-4.0, 5.5, 6.0), (0.0, 0.0, -3.0))]
    d = pack_datagram(42, items)
    assert d == independent_pack(42, [(i.name, (*i.translation_mm, *i.rotation_rad))
                                      for i in items])
    assert parse_datagram(d).items == tuple(items)


@pytest.mark.parametrize("name", ["", "x" * 24, "créate", "a\nb"])
def test_pack_refuses_unrepresentable_names(name: str) -> None:
    with pytest.raises(ValueError):
        pack_datagram(1, [(name, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))])


@given(st.binary(max_size=400))
@settings(max_examples=300, deadline=None)
def test_random_bytes_parse_or_raise_a_parse_error(data: bytes) -> None:
    try:
        f = parse_datagram(data)
    except MocapParseError:
        return
    assert len(data) == 5 + 75 * len(f.items)


@given(st.integers(0, 79), st.integers(1, 4))
@settings(max_examples=200, deadline=None)
def test_every_truncation_raises(cut: int, n: int) -> None:
    d = independent_pack(9, [(f"o{i}", (1.0,) * 6) for i in range(n)])
    with pytest.raises(MocapParseError):
        parse_datagram(d[:cut] if cut < 5 else d[: len(d) - 1 - (cut % 75)])
