"""Vicon Tracker "UDP Object Stream" datagrams: a pure parser, a packer and the planar pose.

Format source: docs/vicon.md#udp-datagram, which collates BrainsOnBoard/bob_robotics
(include/vicon/udp.h, packed RawObjectData, `itemDataSize == 72`), yambati03/vicon_ros and
TheWorkshopByGM/Vicon_UDP_Stream. No official Vicon document was found; byte order is inferred
(little-endian: Tracker runs on x86 Windows and every public parser reads native x86 order).

    offset  size  type        field
    0       4     uint32 LE   FrameNumber
    4       1     uint8       ItemsInBlock (N)
    then N items of 75 bytes:
    +0      1     uint8       ItemID          (0 = object; the only one defined)
    +1      2     uint16 LE   ItemDataSize    (= 72 = 24 + 6 x 8)
    +3      24    char[24]    ItemName        (NUL-padded ASCII, no length field)
    +27     48    6 x float64 TransX, TransY, TransZ [mm], RotX, RotY, RotZ [rad, Euler XYZ]

Millimetres exist only in this module: `item_pose2d` returns Pose2D in metres and radians.
Nothing here does I/O; the UDP socket lives in udp_source.py.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable
from dataclasses import dataclass

from fiedler.agent.core.state import Pose2D
from fiedler.mocap.errors import (
    BadItemName,
    BadItemSize,
    DegenerateHeading,
    ItemCountMismatch,
    NonFiniteValue,
    TruncatedHeader,
    UnknownItemId,
)

HEADER = struct.Struct("<IB")  # FrameNumber, ItemsInBlock: 5 bytes
ITEM = struct.Struct("<BH24s6d")  # ItemID, ItemDataSize, ItemName, 6 doubles: 75 bytes
ITEM_DATA_SIZE = 72  # bytes after the 3-byte item header (BoB asserts exactly this)
OBJECT_ITEM_ID = 0
NAME_FIELD_BYTES = 24
MAX_NAME_CHARS = NAME_FIELD_BYTES - 1  # one byte is needed for the NUL terminator
MAX_ITEMS = 255  # ItemsInBlock is a uint8
TRACKER_BUFFER_BYTES = 1024  # BoB: "the maximum size supported by Vicon" -> 13 objects
MM_PER_M = 1000.0
_FIELDS = ("TransX", "TransY", "TransZ", "RotX", "RotY", "RotZ")


@dataclass(frozen=True, slots=True)
class ViconItem:
    """One object of one datagram, as sent: translation [mm], rotation [rad, Euler XYZ]."""

    name: str
    translation_mm: tuple[float, float, float]
    rotation_rad: tuple[float, float, float]

    def is_all_zero(self) -> bool:
        """True when all six values are exactly 0.0 (our occlusion sentinel, see udp_source)."""
        return all(v == 0.0 for v in (*self.translation_mm, *self.rotation_rad))


@dataclass(frozen=True, slots=True)
class ViconFrame:
    """One parsed datagram: Tracker's frame number and its objects in datagram order."""

    frame_number: int
    items: tuple[ViconItem, ...]


def _decode_name(raw: bytes, index: int) -> str:
    """A C string from the fixed 24-byte field; bytes after the first NUL are ignored (padding)."""
    end = raw.find(b"\x00")
    if end < 0:
        raise BadItemName(f"item {index}: name is not NUL-terminated within 24 bytes: {raw!r}", raw)
    name_bytes = raw[:end]
    if not name_bytes:
        raise BadItemName(f"item {index}: empty name", raw)
    if any(b < 0x20 or b > 0x7E for b in name_bytes):
        raise BadItemName(f"item {index}: name is not printable ASCII: {name_bytes!r}", name_bytes)
    return name_bytes.decode("ascii")


def parse_datagram(data: bytes) -> ViconFrame:
    """Parse one Tracker UDP datagram (layout in the module docstring).

    Raises a MocapParseError subclass (carrying the bad value) when the datagram is shorter
    than its header, its length disagrees with ItemsInBlock, an item is not a 72-byte object,
    a name is not a terminated printable-ASCII string or repeats, or a value is not finite.
    A datagram with N = 0 is valid and yields no items.
    """
    data = bytes(data)
    if len(data) < HEADER.size:
        raise TruncatedHeader(f"datagram of {len(data)} bytes is shorter than the 5-byte header",
                              len(data))
    frame_number, n_items = HEADER.unpack_from(data, 0)
    expected = HEADER.size + n_items * ITEM.size
    if len(data) != expected:
        raise ItemCountMismatch(
            f"ItemsInBlock={n_items} needs {expected} bytes, datagram has {len(data)}",
            (n_items, len(data)),
        )
    items: list[ViconItem] = []
    seen: set[str] = set()
    for i in range(n_items):
        item_id, size, raw_name, *values = ITEM.unpack_from(data, HEADER.size + i * ITEM.size)
        if size != ITEM_DATA_SIZE:
            raise BadItemSize(f"item {i}: ItemDataSize={size}, expected {ITEM_DATA_SIZE}", size)
        if item_id != OBJECT_ITEM_ID:
            # Only ItemID 0 (object) is defined; a different id means a layout we do not know.
            raise UnknownItemId(f"item {i}: ItemID={item_id}, only 0 (object) is known", item_id)
        name = _decode_name(raw_name, i)
        if name in seen:
            # Two objects with one name: we could not tell which one is the robot.
            raise BadItemName(f"item {i}: duplicate object name {name!r}", name)
        seen.add(name)
        for field_name, v in zip(_FIELDS, values, strict=True):
            if not math.isfinite(v):
                raise NonFiniteValue(f"object {name!r}: {field_name}={v!r} is not finite", v)
        items.append(ViconItem(name, (values[0], values[1], values[2]),
                               (values[3], values[4], values[5])))
    return ViconFrame(frame_number, tuple(items))


def yaw_from_euler_xyz(rx: float, ry: float, rz: float, *, min_horizontal: float = 1e-6) -> float:
    """Heading [rad, (-pi, pi]] of the body x-axis projected on the world x-y plane.

    Vicon's EulerXYZ is R = Rx(rx)·Ry(ry)·Rz(rz) (DataStream SDK MatrixToEulerXYZ,
    docs/vicon.md#datastream-sdk). The body x-axis in the world is R's first column:

        R[:,0] = (cy·cz,  cx·sz + sx·sy·cz,  sx·sz − cx·sy·cz)

    so yaw = atan2(cx·sz + sx·sy·cz, cy·cz), which is rz when rx = ry = 0. Using rz alone would
    be wrong once the body is rolled or pitched (e.g. markers mounted on a tilted plate).
    Raises DegenerateHeading when the x-axis is within `min_horizontal` of vertical.
    """
    cx, sx = math.cos(rx), math.sin(rx)
    cy, sy = math.cos(ry), math.sin(ry)
    cz, sz = math.cos(rz), math.sin(rz)
    hx = cy * cz
    hy = cx * sz + sx * sy * cz
    if math.hypot(hx, hy) < min_horizontal:
        raise DegenerateHeading(f"body x-axis is vertical (rx={rx}, ry={ry}, rz={rz})",
                                (rx, ry, rz))
    return math.atan2(hy, hx)


def item_pose2d(item: ViconItem) -> Pose2D:
    """The planar pose [m, m, rad; Vicon world frame] of one object (mm -> m here, once)."""
    tx, ty, _tz = item.translation_mm
    return Pose2D(tx / MM_PER_M, ty / MM_PER_M, yaw_from_euler_xyz(*item.rotation_rad))


def pack_datagram(
    frame_number: int,
    items: Iterable[ViconItem | tuple[str, tuple[float, float, float], tuple[float, float, float]]],
) -> bytes:
    """Build one Tracker UDP datagram (for the emulator). Items: ViconItem or (name, t_mm, r_rad).

    Raises ValueError for values the format cannot carry (frame outside uint32, more than 255
    items, names that are empty, longer than 23 characters or not printable ASCII).
    """
    if not 0 <= frame_number <= 0xFFFFFFFF:
        raise ValueError(f"frame number {frame_number} does not fit in uint32")
    parts: list[bytes] = []
    for it in items:
        name, t, r = (it.name, it.translation_mm, it.rotation_rad) if isinstance(it, ViconItem) \
            else it
        encoded = name.encode("ascii", errors="replace")
        if not name or len(encoded) > MAX_NAME_CHARS or not name.isascii() \
                or not name.isprintable():
            raise ValueError(f"object name {name!r}: need 1..23 printable ASCII characters")
        parts.append(ITEM.pack(OBJECT_ITEM_ID, ITEM_DATA_SIZE, encoded, *t, *r))
    if len(parts) > MAX_ITEMS:
        raise ValueError(f"{len(parts)} items do not fit in the uint8 ItemsInBlock")
    return HEADER.pack(frame_number, len(parts)) + b"".join(parts)
