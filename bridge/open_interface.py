"""iRobot Create Open Interface (OI) codec: pure bytes in, bytes and values out.

Sources (see docs/create.md §9):
  - *iRobot Create 2 Open Interface (OI) Specification based on the iRobot Roomba 600*
    (2016-08-10), cited below as "Create 2 OI spec" with its section names;
  - *iRobot Create Open Interface v2* (original Create), cited as "Create OI spec";
  - AutonomyLab/libcreate for the model parameters and the stream-parser behaviour.

No I/O, no clock, no globals that change: the serial shell (`fiedler.bridge.create_backend`) and the
emulator (`fiedler.bridge.virtual_create`) both build on these functions.

Units: velocities on the wire are integer mm/s, radii integer mm, the host side is SI (m/s,
rad/s, m). Multi-byte values are two's complement, high byte first (Create 2 OI spec,
"Commands": "16-bit values are sent high byte first").
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from types import MappingProxyType
from typing import Literal

Model = Literal["create1", "create2"]

STREAM_HEADER = 19  # first byte of every stream frame (Create 2 OI spec, "Stream", opcode 148)
STREAM_PERIOD_S = 0.015  # [s] the robot sends one stream frame every 15 ms (same section)
VELOCITY_MAX_MM_S = 500  # [mm/s] Drive / Drive Direct range is −500…500
RADIUS_MAX_MM = 2000  # [mm] Drive radius range is −2000…2000, plus the special values
RADIUS_STRAIGHT = 0x8000  # Drive "straight" special radius (0x7FFF is also accepted by the OI)
RADIUS_STRAIGHT_ALT = 0x7FFF
RADIUS_TURN_CW = -1  # Drive: turn in place clockwise
RADIUS_TURN_CCW = 1  # Drive: turn in place counter-clockwise
ENCODER_MM_PER_COUNT = math.pi * 72.0 / 508.8  # [mm/count] Create 2: 72 mm wheel, 508.8 counts/rev

BAUD_RATE = {"create1": 57600, "create2": 115200}  # [baud] default OI rate, 8N1
BAUD_CODES = {
    300: 0,
    600: 1,
    1200: 2,
    2400: 3,
    4800: 4,
    9600: 5,
    14400: 6,
    19200: 7,
    28800: 8,
    38400: 9,
    57600: 10,
    115200: 11,
}  # Create 2 OI spec, "Baud" (opcode 129)


# --- errors ---------------------------------------------------------------------------------


class OIError(ValueError):
    """Base of every Open Interface codec error. `value` is the offending input."""

    def __init__(self, message: str, value: object) -> None:
        super().__init__(f"{message} (got {value!r})")
        self.value = value


class OIRangeError(OIError):
    """A command argument outside the range the OI spec allows (or not a finite number)."""


class UnknownPacketError(OIError):
    """A sensor packet id that is not in the packet table (or not available on the model)."""


class MalformedSensorDataError(OIError):
    """Sensor data bytes that do not match the packet table (truncated, trailing bytes)."""


# --- opcodes and enums ----------------------------------------------------------------------


class Opcode(IntEnum):
    """OI command opcodes (Create 2 OI spec, "Open Interface Command Reference")."""

    RESET = 7
    START = 128  # also "Passive": sending Start from Safe/Full returns to Passive
    BAUD = 129
    CONTROL = 130  # identical to SAFE
    SAFE = 131
    FULL = 132
    POWER = 133
    SPOT = 134
    CLEAN = 135
    MAX = 136
    DRIVE = 137
    MOTORS = 138
    LEDS = 139
    SONG = 140
    PLAY = 141
    SENSORS = 142
    SEEK_DOCK = 143
    PWM_MOTORS = 144
    DRIVE_DIRECT = 145
    DRIVE_PWM = 146
    DIGITAL_OUTPUTS = 147  # Create 1 only
    STREAM = 148
    QUERY_LIST = 149
    PAUSE_RESUME_STREAM = 150
    SEND_IR = 151  # Create 1 only
    SCRIPT = 152  # Create 1 only
    PLAY_SCRIPT = 153  # Create 1 only
    SHOW_SCRIPT = 154  # Create 1 only
    WAIT_TIME = 155  # Create 1 only
    WAIT_DISTANCE = 156  # Create 1 only
    WAIT_ANGLE = 157  # Create 1 only
    WAIT_EVENT = 158  # Create 1 only
    DIGIT_LEDS_RAW = 163
    DIGIT_LEDS_ASCII = 164
    BUTTONS = 165
    SCHEDULE = 167
    SET_DAY_TIME = 168
    STOP = 173  # Create 2 only (new in the Roomba 600 OI, Appendix A)


class OIMode(IntEnum):
    """Packet 35, OI Mode (Create 2 OI spec, "Modes")."""

    OFF = 0
    PASSIVE = 1
    SAFE = 2
    FULL = 3


def mode_label(mode: int) -> str:
    """"off" | "passive" | "safe" | "full" for an OI mode value, else its number as text."""
    try:
        return OIMode(mode).name.lower()
    except ValueError:
        return str(int(mode))


class ChargingState(IntEnum):
    """Packet 21, Charging State."""

    NOT_CHARGING = 0
    RECONDITIONING = 1
    FULL_CHARGING = 2
    TRICKLE_CHARGING = 3
    WAITING = 4
    FAULT = 5


# --- sensor packet table --------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PacketSpec:
    """One sensor packet: id, data size [bytes], two's-complement or not, spec name."""

    id: int
    size: int
    signed: bool
    name: str


def _table(rows: Iterable[tuple[int, int, bool, str]]) -> Mapping[int, PacketSpec]:
    return MappingProxyType({r[0]: PacketSpec(*r) for r in rows})


# Create 2 OI spec, "Sensor Packets" tables; ids 7-42 have the same sizes on the Create OI v2
# (the original Create renames some: 15/16 unused, 32/33 user digital/analog inputs).
# Encoders 43/44 are unsigned and roll over 65535 -> 0 (spec packets 43/44; 43 is LEFT).
SENSOR_PACKETS: Mapping[int, PacketSpec] = _table(
    [
        (7, 1, False, "bumps_wheel_drops"),
        (8, 1, False, "wall"),
        (9, 1, False, "cliff_left"),
        (10, 1, False, "cliff_front_left"),
        (11, 1, False, "cliff_front_right"),
        (12, 1, False, "cliff_right"),
        (13, 1, False, "virtual_wall"),
        (14, 1, False, "wheel_overcurrents"),
        (15, 1, False, "dirt_detect"),
        (16, 1, False, "unused_16"),
        (17, 1, False, "ir_char_omni"),
        (18, 1, False, "buttons"),
        (19, 2, True, "distance_mm"),
        (20, 2, True, "angle_deg"),
        (21, 1, False, "charging_state"),
        (22, 2, False, "voltage_mV"),
        (23, 2, True, "current_mA"),
        (24, 1, True, "temperature_C"),
        (25, 2, False, "battery_charge_mAh"),
        (26, 2, False, "battery_capacity_mAh"),
        (27, 2, False, "wall_signal"),
        (28, 2, False, "cliff_left_signal"),
        (29, 2, False, "cliff_front_left_signal"),
        (30, 2, False, "cliff_front_right_signal"),
        (31, 2, False, "cliff_right_signal"),
        (32, 1, False, "unused_32"),
        (33, 2, False, "unused_33"),
        (34, 1, False, "charging_sources"),
        (35, 1, False, "oi_mode"),
        (36, 1, False, "song_number"),
        (37, 1, False, "song_playing"),
        (38, 1, False, "stream_packet_count"),
        (39, 2, True, "requested_velocity"),
        (40, 2, True, "requested_radius"),
        (41, 2, True, "requested_right_velocity"),
        (42, 2, True, "requested_left_velocity"),
        (43, 2, False, "left_encoder_counts"),
        (44, 2, False, "right_encoder_counts"),
        (45, 1, False, "light_bumper"),
        (46, 2, False, "light_bump_left_signal"),
        (47, 2, False, "light_bump_front_left_signal"),
        (48, 2, False, "light_bump_center_left_signal"),
        (49, 2, False, "light_bump_center_right_signal"),
        (50, 2, False, "light_bump_front_right_signal"),
        (51, 2, False, "light_bump_right_signal"),
        (52, 1, False, "ir_char_left"),
        (53, 1, False, "ir_char_right"),
        (54, 2, True, "left_motor_current_mA"),
        (55, 2, True, "right_motor_current_mA"),
        (56, 2, True, "main_brush_motor_current_mA"),
        (57, 2, True, "side_brush_motor_current_mA"),
        (58, 1, False, "stasis"),
    ]
)

# Group packets: id -> the single packets it contains, in order (Create 2 OI spec, "Group
# Packets"). Groups 0-6 exist on both models; 100-107 only on the Create 2.
GROUP_PACKETS: Mapping[int, tuple[int, ...]] = MappingProxyType(
    {
        0: tuple(range(7, 27)),
        1: tuple(range(7, 17)),
        2: tuple(range(17, 21)),
        3: tuple(range(21, 27)),
        4: tuple(range(27, 35)),
        5: tuple(range(35, 43)),
        6: tuple(range(7, 43)),
        100: tuple(range(7, 59)),
        101: tuple(range(43, 59)),
        106: tuple(range(46, 52)),
        107: tuple(range(54, 59)),
    }
)

_MAX_PACKET_ID = {"create1": 42, "create2": 58}  # encoders and later are new in the Create 2
_GROUPS = {"create1": (0, 1, 2, 3, 4, 5, 6), "create2": tuple(GROUP_PACKETS)}

# What the bridge streams: safety bits, battery, OI mode, and odometry (Create 1: distance and
# angle 19/20; Create 2: encoders 43/44, because 19/20 are wrong on old Create 2 firmware).
# 29 bytes per frame every 15 ms: well under ~86 bytes (57600) and ~172 bytes (115200).
STREAM_PACKETS: Mapping[str, tuple[int, ...]] = MappingProxyType(
    {
        "create1": (7, 19, 20, 21, 22, 23, 24, 25, 26, 35),
        "create2": (7, 21, 22, 23, 24, 25, 26, 35, 43, 44),
    }
)


def packet_available(packet_id: int, model: Model) -> bool:
    """True if the model's OI defines sensor packet `packet_id` (single or group)."""
    if packet_id in GROUP_PACKETS:
        return packet_id in _GROUPS[model]
    return packet_id in SENSOR_PACKETS and packet_id <= _MAX_PACKET_ID[model]


def packet_size(packet_id: int) -> int:
    """Data size [bytes] of a single or group packet; UnknownPacketError otherwise."""
    spec = SENSOR_PACKETS.get(packet_id)
    if spec is not None:
        return spec.size
    group = GROUP_PACKETS.get(packet_id)
    if group is not None:
        return sum(SENSOR_PACKETS[i].size for i in group)
    raise UnknownPacketError("unknown sensor packet id", packet_id)


# --- command encoders -----------------------------------------------------------------------


def _u8(value: int, what: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= 255:
        raise OIRangeError(f"{what} must be an integer 0..255", value)
    return value


def _int_in(value: int, lo: int, hi: int, what: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
        raise OIRangeError(f"{what} must be an integer {lo}..{hi}", value)
    return value


def start() -> bytes:
    """Start (128): Off -> Passive. Must be the first command after power-up."""
    return bytes([Opcode.START])


def passive() -> bytes:
    """Passive: the OI has no own opcode; Start (128) from Safe/Full returns to Passive."""
    return bytes([Opcode.START])


def safe() -> bytes:
    """Safe (131): actuators enabled, cliff/wheel-drop/charger safety kept (-> Passive)."""
    return bytes([Opcode.SAFE])


def full() -> bytes:
    """Full (132): actuators enabled, ALL safety features off (no cliff / wheel-drop stop)."""
    return bytes([Opcode.FULL])


def stop() -> bytes:
    """Stop (173, Create 2 only): -> Off, streams stop, robot may charge and sleep."""
    return bytes([Opcode.STOP])


def reset() -> bytes:
    """Reset (7): reboot as if the battery were reinserted (-> Off)."""
    return bytes([Opcode.RESET])


def baud(rate: int) -> bytes:
    """Baud (129) + code for `rate` [baud]. Wait 100 ms before sending at the new rate."""
    code = BAUD_CODES.get(rate) if isinstance(rate, int) else None
    if code is None:
        raise OIRangeError(f"baud rate must be one of {sorted(BAUD_CODES)}", rate)
    return bytes([Opcode.BAUD, code])


def drive(velocity_mm_s: int, radius_mm: int) -> bytes:
    """Drive (137): average velocity [mm/s] −500…500, radius [mm] −2000…2000 or special.

    Special radii: RADIUS_STRAIGHT (0x8000) or 0x7FFF, RADIUS_TURN_CW (−1), RADIUS_TURN_CCW (1).
    Positive velocity with positive radius drives forward turning left. Spec example:
    drive(−200, 500) == bytes([137, 255, 56, 1, 244]).
    """
    _int_in(velocity_mm_s, -VELOCITY_MAX_MM_S, VELOCITY_MAX_MM_S, "Drive velocity [mm/s]")
    if radius_mm in (RADIUS_STRAIGHT, RADIUS_STRAIGHT_ALT):
        # 0x8000 does not fit a signed 16-bit value: send the raw bit pattern.
        return struct.pack(">BhH", Opcode.DRIVE, velocity_mm_s, radius_mm)
    _int_in(radius_mm, -RADIUS_MAX_MM, RADIUS_MAX_MM, "Drive radius [mm]")
    return struct.pack(">Bhh", Opcode.DRIVE, velocity_mm_s, radius_mm)


def drive_direct(right_mm_s: int, left_mm_s: int) -> bytes:
    """Drive Direct (145): RIGHT wheel then LEFT wheel [mm/s], each −500…500, big-endian.

    Strict: out-of-range or non-integer input raises OIRangeError; use
    `drive_direct_from_twist` to convert and clamp SI commands.
    """
    _int_in(right_mm_s, -VELOCITY_MAX_MM_S, VELOCITY_MAX_MM_S, "Drive Direct right [mm/s]")
    _int_in(left_mm_s, -VELOCITY_MAX_MM_S, VELOCITY_MAX_MM_S, "Drive Direct left [mm/s]")
    return struct.pack(">Bhh", Opcode.DRIVE_DIRECT, right_mm_s, left_mm_s)


def mm_s_from_m_s(speed_m_s: float) -> int:
    """[m/s] -> [mm/s] integer, rounding half away from zero, clamped to ±500.

    Half-away-from-zero keeps the conversion odd-symmetric (forward and reverse commands of the
    same size give the same magnitude) and, unlike Python's round(), has no parity surprises.
    The rounding applies to the float product, so a speed within one ulp of a .5 tie may fall
    either way; that is far below the ~28.5 mm/s steps the robot's speed controller resolves
    (Create 2 OI spec, Drive).
    """
    if not math.isfinite(speed_m_s):
        raise OIRangeError("wheel speed [m/s] must be finite", speed_m_s)
    mm = speed_m_s * 1000.0
    mag = math.floor(abs(mm) + 0.5)
    mag = min(mag, VELOCITY_MAX_MM_S)
    return int(math.copysign(mag, mm)) if mag else 0


def drive_direct_from_twist(v: float, omega: float, wheel_base: float) -> bytes:
    """(v [m/s], ω [rad/s]) on a wheel base [m] -> Drive Direct (145) bytes.

    Wheel speeds v_r = v + ω·b/2, v_l = v − ω·b/2 (agent.unicycle.wheel_speeds), each converted
    by `mm_s_from_m_s` and clamped to ±500 mm/s separately, as the firmware would. Separate
    clamping bends the path; CreateBackend scales with limit_wheel_speeds first, so this clamp
    is only a last line of defence. Non-finite input raises OIRangeError (never moves a robot).
    """
    if not (math.isfinite(v) and math.isfinite(omega)):
        raise OIRangeError("twist (v, omega) must be finite", (v, omega))
    if not (math.isfinite(wheel_base) and wheel_base > 0.0):
        raise OIRangeError("wheel base [m] must be positive", wheel_base)
    half = 0.5 * wheel_base * omega
    return drive_direct(mm_s_from_m_s(v + half), mm_s_from_m_s(v - half))


def _packet_list(opcode: Opcode, packet_ids: Sequence[int]) -> bytes:
    ids = [_u8(i, "packet id") for i in packet_ids]
    if not ids:
        raise OIRangeError("at least one packet id is required", list(packet_ids))
    for i in ids:
        packet_size(i)  # raises UnknownPacketError for an id we could not parse back
    return bytes([opcode, _u8(len(ids), "packet count"), *ids])


def sensors(packet_id: int) -> bytes:
    """Sensors (142) [id]: ask for one packet (single or group) once."""
    packet_size(_u8(packet_id, "packet id"))
    return bytes([Opcode.SENSORS, packet_id])


def query_list(packet_ids: Sequence[int]) -> bytes:
    """Query List (149) [n][ids…]: ask for several packets once, data in the given order."""
    return _packet_list(Opcode.QUERY_LIST, packet_ids)


def stream(packet_ids: Sequence[int]) -> bytes:
    """Stream (148) [n][ids…]: the robot then sends a frame every 15 ms (see StreamParser)."""
    return _packet_list(Opcode.STREAM, packet_ids)


def pause_resume_stream(resume: bool) -> bytes:
    """Pause/Resume Stream (150) [0 = pause, 1 = resume]; keeps the requested packet list."""
    return bytes([Opcode.PAUSE_RESUME_STREAM, 1 if resume else 0])


# --- sensor data decoding -------------------------------------------------------------------


def decode_packet(packet_id: int, data: bytes) -> int:
    """The integer value of one single packet's data bytes (big-endian, spec signedness)."""
    spec = SENSOR_PACKETS.get(packet_id)
    if spec is None:
        raise UnknownPacketError("not a single sensor packet id", packet_id)
    if len(data) != spec.size:
        raise MalformedSensorDataError(f"packet {packet_id} takes {spec.size} bytes", bytes(data))
    return int.from_bytes(data, "big", signed=spec.signed)


def encode_packet(packet_id: int, value: int) -> bytes:
    """The data bytes of one single packet (the emulator's side of decode_packet)."""
    spec = SENSOR_PACKETS.get(packet_id)
    if spec is None:
        raise UnknownPacketError("not a single sensor packet id", packet_id)
    try:
        return int(value).to_bytes(spec.size, "big", signed=spec.signed)
    except OverflowError:
        raise OIRangeError(f"value does not fit packet {packet_id} ({spec.name})", value) from None


def decode_group(group_id: int, data: bytes) -> dict[int, int]:
    """A group packet's data bytes -> {single packet id: value} (Create 2 OI spec groups)."""
    members = GROUP_PACKETS.get(group_id)
    if members is None:
        raise UnknownPacketError("not a group packet id", group_id)
    if len(data) != packet_size(group_id):
        raise MalformedSensorDataError(
            f"group {group_id} takes {packet_size(group_id)} bytes", bytes(data)
        )
    out: dict[int, int] = {}
    pos = 0
    for pid in members:
        size = SENSOR_PACKETS[pid].size
        out[pid] = decode_packet(pid, data[pos : pos + size])
        pos += size
    return out


def decode_stream_payload(payload: bytes) -> dict[int, int]:
    """The bytes between a stream frame's N byte and its checksum -> {packet id: value}.

    The payload is a sequence of [id][data…]; group ids expand into their members.
    """
    out: dict[int, int] = {}
    pos = 0
    while pos < len(payload):
        pid = payload[pos]
        size = packet_size(pid)  # UnknownPacketError for an id the table does not know
        data = payload[pos + 1 : pos + 1 + size]
        if len(data) != size:
            raise MalformedSensorDataError(f"packet {pid} truncated", bytes(payload))
        if pid in GROUP_PACKETS:
            out.update(decode_group(pid, data))
        else:
            out[pid] = decode_packet(pid, data)
        pos += 1 + size
    return out


def checksum(frame_without_checksum: bytes) -> int:
    """The byte that makes the low byte of the sum of the whole frame 0 (spec, "Stream")."""
    return (-sum(frame_without_checksum)) & 0xFF


def encode_stream_frame(values: Sequence[tuple[int, int]]) -> bytes:
    """[(packet id, value), …] -> a complete stream frame [19][N][id][data]…[checksum]."""
    payload = bytearray()
    for pid, value in values:
        payload.append(pid)
        payload += encode_packet(pid, value)
    if len(payload) > 255:
        raise OIRangeError("stream payload longer than 255 bytes", len(payload))
    head = bytes([STREAM_HEADER, len(payload)]) + bytes(payload)
    return head + bytes([checksum(head)])


@dataclass(frozen=True, slots=True)
class SensorState:
    """Decoded sensor values of one frame; a field is None when its packet was not sent.

    Packet 7: bit0 bump right, bit1 bump left, bit2 wheel drop right, bit3 wheel drop left,
    bit4 caster drop (Create 1 only). Packet 35 values outside 0..3 (some Roomba 6xx report
    mode + 1, libcreate setModeReportWorkaround) give oi_mode None; the raw value is kept.
    """

    bump_right: bool | None = None
    bump_left: bool | None = None
    wheel_drop_right: bool | None = None
    wheel_drop_left: bool | None = None
    caster_drop: bool | None = None
    distance_mm: int | None = None  # [mm] since the previous frame (packet 19)
    angle_deg: int | None = None  # [deg] CCW since the previous frame (packet 20)
    charging_state: int | None = None  # packet 21, see ChargingState
    voltage_mv: int | None = None  # [mV] packet 22
    current_ma: int | None = None  # [mA] packet 23, negative = discharging
    temperature_c: int | None = None  # [°C] packet 24
    charge_mah: int | None = None  # [mAh] packet 25
    capacity_mah: int | None = None  # [mAh] packet 26
    oi_mode: OIMode | None = None  # packet 35
    left_encoder: int | None = None  # [counts] packet 43, uint16 rolling over
    right_encoder: int | None = None  # [counts] packet 44, uint16 rolling over
    raw: Mapping[int, int] = field(default_factory=dict)

    @property
    def bumped(self) -> bool:
        return bool(self.bump_left or self.bump_right)

    @property
    def wheel_dropped(self) -> bool:
        return bool(self.wheel_drop_left or self.wheel_drop_right or self.caster_drop)

    @property
    def battery_v(self) -> float | None:
        return None if self.voltage_mv is None else self.voltage_mv / 1000.0


def sensor_state(values: Mapping[int, int], model: Model = "create2") -> SensorState:
    """{packet id: value} (from decode_stream_payload) -> SensorState."""
    bits = values.get(7)
    mode_raw = values.get(35)
    mode = OIMode(mode_raw) if mode_raw is not None and 0 <= mode_raw <= 3 else None

    def bit(n: int) -> bool | None:
        return None if bits is None else bool(bits >> n & 1)

    return SensorState(
        bump_right=bit(0),
        bump_left=bit(1),
        wheel_drop_right=bit(2),
        wheel_drop_left=bit(3),
        caster_drop=bit(4) if model == "create1" else (None if bits is None else False),
        distance_mm=values.get(19),
        angle_deg=values.get(20),
        charging_state=values.get(21),
        voltage_mv=values.get(22),
        current_ma=values.get(23),
        temperature_c=values.get(24),
        charge_mah=values.get(25),
        capacity_mah=values.get(26),
        oi_mode=mode,
        left_encoder=values.get(43),
        right_encoder=values.get(44),
        raw=MappingProxyType(dict(values)),
    )


def encoder_delta(previous: int, current: int) -> int:
    """Signed count change between two uint16 encoder readings, handling the rollover."""
    d = (current - previous) & 0xFFFF
    return d - 0x10000 if d >= 0x8000 else d


# --- stream parser --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SensorFrame:
    """One checksum-valid stream frame: its payload bytes and the decoded packet values."""

    payload: bytes
    values: Mapping[int, int]


@dataclass(slots=True)
class StreamCounters:
    """Parser health: good frames, corrupt frames (checksum/layout), bytes thrown away."""

    frames: int = 0
    corrupt_frames: int = 0
    skipped_bytes: int = 0


class StreamParser:
    """State machine over the Stream (148) output: [19][N][id][data]…[checksum].

    Resynchronisation: scan for the header byte 19; a candidate must have a plausible N (equal
    to the requested layout's length when `packet_ids` is given, else ≤ 255 and > 0), the
    requested ids at their positions, and a valid checksum. A candidate that fails drops only
    its header byte and scanning restarts at the next byte, so a valid frame that follows
    garbage or a corrupt frame is never lost (at most the corrupt frame is). A frame whose N and
    layout matched but whose checksum failed counts as corrupt; bytes before a header and the
    header byte of every rejected or corrupt candidate count as skipped.

    With `packet_ids` (the list sent with Stream) the layout check makes a false lock on
    garbage need ~12 chance byte matches; without it, any layout the packet table can parse.
    """

    def __init__(self, packet_ids: Sequence[int] | None = None) -> None:
        self._buf = bytearray()
        self.counters = StreamCounters()
        self._n: int | None = None
        self._id_pos: tuple[tuple[int, int], ...] = ()
        if packet_ids is not None:
            positions = []
            pos = 2  # offsets in the frame: 0 = header, 1 = N, payload from 2
            for pid in packet_ids:
                positions.append((pos, pid))
                pos += 1 + packet_size(pid)
            self._n = pos - 2
            self._id_pos = tuple(positions)

    @property
    def buffered(self) -> int:
        """Bytes held while waiting for the rest of a candidate frame."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget buffered bytes (e.g. after a reconnect); the counters are kept."""
        self._buf.clear()

    def feed(self, data: bytes) -> list[SensorFrame]:
        """Add received bytes; return every complete valid frame, oldest first."""
        buf = self._buf
        buf += data
        frames: list[SensorFrame] = []
        while buf:
            start = buf.find(STREAM_HEADER)
            if start < 0:
                self.counters.skipped_bytes += len(buf)
                buf.clear()
                break
            if start:
                self.counters.skipped_bytes += start
                del buf[:start]
            verdict = self._check_candidate(buf)
            if verdict == "wait":
                break
            if isinstance(verdict, SensorFrame):
                frames.append(verdict)
                self.counters.frames += 1
                del buf[: len(verdict.payload) + 3]
                continue
            if verdict == "corrupt":
                self.counters.corrupt_frames += 1
            # Drop only the header byte: the real next frame may start inside this candidate.
            self.counters.skipped_bytes += 1
            del buf[:1]
        return frames

    @staticmethod
    def _layout_plausible(buf: bytearray, n: int) -> bool:
        """Walk [id][data]… over the bytes already here: known ids that end exactly at N."""
        pos, end = 2, n + 2
        while pos < end and pos < len(buf):
            spec = SENSOR_PACKETS.get(buf[pos])
            size = spec.size if spec is not None else None
            if size is None and buf[pos] in GROUP_PACKETS:
                size = packet_size(buf[pos])
            if size is None:
                return False
            pos += 1 + size
        return pos <= end

    def _check_candidate(self, buf: bytearray) -> SensorFrame | str:
        """'wait' (need more bytes), 'reject' (not a frame start), 'corrupt', or the frame."""
        if len(buf) < 2:
            return "wait"
        n = buf[1]
        if n == 0 or (self._n is not None and n != self._n):
            return "reject"
        for pos, pid in self._id_pos:  # early layout check on the bytes already here
            if pos < len(buf) and buf[pos] != pid:
                return "reject"
        if self._n is None and not self._layout_plausible(buf, n):
            return "reject"
        if len(buf) < n + 3:
            return "wait"
        if sum(buf[: n + 3]) & 0xFF:
            return "corrupt"
        payload = bytes(buf[2 : n + 2])
        try:
            values = decode_stream_payload(payload)
        except OIError:
            return "reject"  # a checksum collision on garbage, not a frame
        return SensorFrame(payload=payload, values=MappingProxyType(values))
