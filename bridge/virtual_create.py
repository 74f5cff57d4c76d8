"""A byte-exact iRobot Create Open Interface emulator, and a pseudo-terminal shell around it.

`VirtualCreate` is the pure core: host command bytes in (`feed`), physics (`step`), sensor
stream bytes out (`stream_bytes`). It follows the OI spec's mode rules (Create 2 OI spec,
"Modes"; docs/create.md §9.2): Start -> Passive; Safe/Full enable actuators; a wheel drop in Safe
-> Passive with the motors stopped; actuator commands are ignored in Passive and Off; Stop
(173, Create 2 only) and Reset -> Off, streams stop. Wheel speeds from Drive Direct (or Drive)
persist until replaced: the OI has no command watchdog.

`VirtualCreateShell` runs a core on `os.openpty()` so that pyserial (and so CreateBackend) can
open the slave end (e.g. /dev/pts/N, optionally behind a stable symlink) like a USB cable. A
pty ignores the baud rate, so "wrong baud" is emulated by sending garbage only.

Units: pose [m, m, rad; world frame], wheel speeds on the wire [mm/s], time [s].
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import os
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

from fiedler.agent.config import WHEEL_BASE_M
from fiedler.agent.core.state import Pose2D
from fiedler.agent.core.unicycle import body_twist, integrate_unicycle
from fiedler.agent.net import wire
from fiedler.bridge import open_interface as oi

log = logging.getLogger(__name__)

T = TypeVar("T")

# Data bytes after each opcode; None = variable length (handled in _command_length).
_FIXED_ARGS: dict[int, int] = {
    oi.Opcode.RESET: 0,
    oi.Opcode.START: 0,
    oi.Opcode.BAUD: 1,
    oi.Opcode.CONTROL: 0,
    oi.Opcode.SAFE: 0,
    oi.Opcode.FULL: 0,
    oi.Opcode.POWER: 0,
    oi.Opcode.SPOT: 0,
    oi.Opcode.CLEAN: 0,
    oi.Opcode.MAX: 0,
    oi.Opcode.DRIVE: 4,
    oi.Opcode.MOTORS: 1,
    oi.Opcode.LEDS: 3,
    oi.Opcode.PLAY: 1,
    oi.Opcode.SENSORS: 1,
    oi.Opcode.SEEK_DOCK: 0,
    oi.Opcode.PWM_MOTORS: 3,
    oi.Opcode.DRIVE_DIRECT: 4,
    oi.Opcode.DRIVE_PWM: 4,
    oi.Opcode.PAUSE_RESUME_STREAM: 1,
    oi.Opcode.DIGIT_LEDS_RAW: 4,
    oi.Opcode.DIGIT_LEDS_ASCII: 4,
    oi.Opcode.BUTTONS: 1,
    oi.Opcode.SCHEDULE: 15,
    oi.Opcode.SET_DAY_TIME: 3,
    oi.Opcode.STOP: 0,
}
_CREATE1_ONLY = {
    oi.Opcode.DIGITAL_OUTPUTS: 1,
    oi.Opcode.SEND_IR: 1,
    oi.Opcode.PLAY_SCRIPT: 0,
    oi.Opcode.SHOW_SCRIPT: 0,
    oi.Opcode.WAIT_TIME: 1,
    oi.Opcode.WAIT_DISTANCE: 2,
    oi.Opcode.WAIT_ANGLE: 2,
    oi.Opcode.WAIT_EVENT: 1,
}
_ACTUATOR_OPCODES = {
    oi.Opcode.DRIVE,
    oi.Opcode.DRIVE_DIRECT,
    oi.Opcode.DRIVE_PWM,
    oi.Opcode.MOTORS,
    oi.Opcode.PWM_MOTORS,
    oi.Opcode.LEDS,
    oi.Opcode.PLAY,
    oi.Opcode.DIGIT_LEDS_RAW,
    oi.Opcode.DIGIT_LEDS_ASCII,
    oi.Opcode.DIGITAL_OUTPUTS,
}
_ORIGIN = Pose2D(0.0, 0.0, 0.0)
_MAX_BACKLOG_FRAMES = 4  # frames emitted at once after a late stream_bytes() call


@dataclass(slots=True)
class VirtualCreateCounters:
    """What the emulator saw: commands, unknown opcodes, commands the mode rules ignored."""

    commands: int = 0
    unknown_opcodes: int = 0
    ignored_commands: int = 0  # actuator commands in Passive/Off, anything but Start in Off
    invalid_arguments: int = 0  # e.g. a Stream request naming a packet the model lacks
    frames_sent: int = 0
    corrupted_frames: int = 0
    garbage_bytes: int = 0
    opcodes: dict[int, int] = field(default_factory=dict)  # opcode -> times received


class VirtualCreate:
    """Pure OI emulator: no I/O, no clock (time comes in as arguments)."""

    def __init__(
        self,
        model: oi.Model = "create1",
        *,
        pose: Pose2D = _ORIGIN,
        voltage_mv: int = 16000,
        charge_mah: int = 2500,
        capacity_mah: int = 2700,
        corrupt_every: int = 0,
        garbage_every: int = 0,
    ) -> None:
        if model not in WHEEL_BASE_M:
            raise ValueError(f"model must be one of {sorted(WHEEL_BASE_M)}, got {model!r}")
        self.model: oi.Model = model
        self.wheel_base = WHEEL_BASE_M[model]  # [m]
        self.mode = oi.OIMode.OFF
        self.pose = pose
        self.right_mm_s = 0  # [mm/s] current wheel set points (persist: no OI watchdog)
        self.left_mm_s = 0
        self.voltage_mv = voltage_mv
        self.charge_mah = charge_mah
        self.capacity_mah = capacity_mah
        self.bump_left = False
        self.bump_right = False
        self.wheel_drop_left = False
        self.wheel_drop_right = False
        self.silent = False  # fault: send nothing at all (robot off / cable cut)
        self.garbage_only = False  # fault: send noise instead of frames (wrong baud)
        self.corrupt_every = corrupt_every  # fault: corrupt every n-th frame's checksum
        self.garbage_every = garbage_every  # fault: put garbage before every n-th frame
        self.lose_mode_commands = 0  # fault: ignore the next n Safe/Full (robot not ready)
        self.counters = VirtualCreateCounters()
        self.stream_ids: tuple[int, ...] = ()
        self.streaming = False
        self.received: deque[bytes] = deque(maxlen=512)  # recent complete commands, for tests
        self._pending = bytearray()  # host bytes of an incomplete command
        self._out = bytearray()  # Sensors / Query List replies and injected bytes
        self._next_frame_t: float | None = None  # [s] when the next stream frame is due
        self._stream_t0 = 0.0
        self._stream_n = 0
        self._frame_index = 0
        self._noise_state = 0x2545F491  # xorshift state: deterministic "garbage"
        # Odometry accumulators: distance/angle since the last frame (Create 1, packets 19/20)
        # and cumulative wheel travel for the encoders (Create 2, packets 43/44).
        self._dist_mm = 0.0
        self._angle_deg = 0.0
        self._left_mm = 0.0
        self._right_mm = 0.0

    # --- host -> robot ------------------------------------------------------------------

    def feed(self, data: bytes) -> None:
        """Parse host command bytes (any split across calls); unknown opcodes are skipped."""
        self._pending += data
        while self._pending:
            op = self._pending[0]
            length = self._command_length(self._pending)
            if length is None:
                break  # wait for the rest of the command
            if length == 0:
                self.counters.unknown_opcodes += 1
                del self._pending[:1]
                continue
            cmd = bytes(self._pending[:length])
            del self._pending[:length]
            self.counters.commands += 1
            self.counters.opcodes[op] = self.counters.opcodes.get(op, 0) + 1
            self.received.append(cmd)
            self._execute(cmd)

    def _known_opcodes(self) -> dict[int, int]:
        table = dict(_FIXED_ARGS)
        if self.model == "create1":
            table.update(_CREATE1_ONLY)
            del table[oi.Opcode.STOP]  # 173 is new in the Create 2 (Appendix A)
        return table

    def _command_length(self, buf: bytearray) -> int | None:
        """Total command length in bytes, None if incomplete, 0 if the opcode is unknown."""
        op = buf[0]
        fixed = self._known_opcodes().get(op)
        if fixed is not None:
            return 1 + fixed if len(buf) >= 1 + fixed else None
        if op in (oi.Opcode.STREAM, oi.Opcode.QUERY_LIST) or (
            op == oi.Opcode.SCRIPT and self.model == "create1"
        ):
            if len(buf) < 2:
                return None
            return 2 + buf[1] if len(buf) >= 2 + buf[1] else None
        if op == oi.Opcode.SONG:  # [140][song][n][note, duration]*n
            if len(buf) < 3:
                return None
            return 3 + 2 * buf[2] if len(buf) >= 3 + 2 * buf[2] else None
        return 0

    def _execute(self, cmd: bytes) -> None:
        op = cmd[0]
        if self.mode == oi.OIMode.OFF and op not in (oi.Opcode.START, oi.Opcode.BAUD):
            self.counters.ignored_commands += 1  # Off: the OI only listens for Start
            return
        if op == oi.Opcode.START:
            self._enter(oi.OIMode.PASSIVE)
        elif op in (oi.Opcode.SAFE, oi.Opcode.CONTROL, oi.Opcode.FULL) and self.lose_mode_commands:
            self.lose_mode_commands -= 1
            self.counters.ignored_commands += 1
        elif op in (oi.Opcode.SAFE, oi.Opcode.CONTROL):
            self._enter(oi.OIMode.SAFE)
        elif op == oi.Opcode.FULL:
            self._enter(oi.OIMode.FULL)
        elif op in (oi.Opcode.STOP, oi.Opcode.RESET):
            self._enter(oi.OIMode.OFF)
        elif op in _ACTUATOR_OPCODES:
            if self.mode not in (oi.OIMode.SAFE, oi.OIMode.FULL):
                self.counters.ignored_commands += 1
            elif op == oi.Opcode.DRIVE_DIRECT:
                right = int.from_bytes(cmd[1:3], "big", signed=True)
                left = int.from_bytes(cmd[3:5], "big", signed=True)
                self._set_wheels(right, left)
            elif op == oi.Opcode.DRIVE:
                self._drive(cmd)
        elif op == oi.Opcode.STREAM:
            self._request_stream(tuple(cmd[2:]))
        elif op == oi.Opcode.PAUSE_RESUME_STREAM:
            self.streaming = bool(cmd[1]) and bool(self.stream_ids)
            self._next_frame_t = None
        elif op == oi.Opcode.SENSORS:
            self._reply((cmd[1],))
        elif op == oi.Opcode.QUERY_LIST:
            self._reply(tuple(cmd[2:]))
        # Other known commands (LEDs when passive, songs, baud...) have no modelled effect.

    def _enter(self, mode: oi.OIMode) -> None:
        if mode in (oi.OIMode.SAFE,) and self.wheel_dropped:
            mode = oi.OIMode.PASSIVE  # the Safe-mode wheel-drop rule applies at once
        if mode in (oi.OIMode.PASSIVE, oi.OIMode.OFF):
            self._set_wheels(0, 0)  # leaving Safe/Full stops the motors
        if mode == oi.OIMode.OFF:
            self.streaming = False
            self.stream_ids = ()
        self.mode = mode

    def _set_wheels(self, right_mm_s: int, left_mm_s: int) -> None:
        lim = oi.VELOCITY_MAX_MM_S  # the firmware clamps each wheel on its own
        self.right_mm_s = max(-lim, min(lim, right_mm_s))
        self.left_mm_s = max(-lim, min(lim, left_mm_s))

    def _drive(self, cmd: bytes) -> None:
        """Drive (137): velocity and radius -> wheel speeds (centre of the wheel base)."""
        v = int.from_bytes(cmd[1:3], "big", signed=True)
        r_raw = int.from_bytes(cmd[3:5], "big", signed=False)
        if r_raw in (oi.RADIUS_STRAIGHT, oi.RADIUS_STRAIGHT_ALT):
            self._set_wheels(v, v)
            return
        r = int.from_bytes(cmd[3:5], "big", signed=True)
        if r == oi.RADIUS_TURN_CCW:
            self._set_wheels(v, -v)
        elif r == oi.RADIUS_TURN_CW:
            self._set_wheels(-v, v)
        elif r == 0:
            self._set_wheels(v, v)  # undefined in the spec; treat like straight
        else:
            half_b = 500.0 * self.wheel_base  # [mm]
            self._set_wheels(round(v * (r + half_b) / r), round(v * (r - half_b) / r))

    def _request_stream(self, ids: tuple[int, ...]) -> None:
        if not ids or not all(oi.packet_available(i, self.model) for i in ids):
            self.counters.invalid_arguments += 1
            return
        self.stream_ids = ids
        self.streaming = True
        self._next_frame_t = None

    def _reply(self, ids: tuple[int, ...]) -> None:
        """Sensors / Query List: bare data bytes in the order asked (no header, no checksum)."""
        if not all(oi.packet_available(i, self.model) for i in ids):
            self.counters.invalid_arguments += 1
            return
        for pid, value in self._packet_values(ids):
            self._out += oi.encode_packet(pid, value)

    # --- world --------------------------------------------------------------------------

    @property
    def wheel_dropped(self) -> bool:
        return self.wheel_drop_left or self.wheel_drop_right

    def step(self, dt: float) -> Pose2D:
        """Integrate the pose over dt [s] at the current wheel speeds (exact unicycle flow)."""
        if not dt > 0.0:
            return self.pose
        if self.wheel_dropped:
            return self.pose  # lifted: the wheels spin in the air
        v_r, v_l = self.right_mm_s / 1000.0, self.left_mm_s / 1000.0
        v, omega = body_twist(v_r, v_l, self.wheel_base)
        x, y, th = integrate_unicycle(self.pose.x, self.pose.y, self.pose.theta, v, omega, dt)
        self.pose = Pose2D(x, y, th)
        self._dist_mm += 1000.0 * v * dt
        self._angle_deg += math.degrees(omega * dt)
        self._right_mm += self.right_mm_s * dt
        self._left_mm += self.left_mm_s * dt
        return self.pose

    def set_bump(self, left: bool, right: bool) -> None:
        """Fault injection: press or release the bumpers (no mode change, like the robot)."""
        self.bump_left, self.bump_right = left, right

    def set_wheel_drop(self, left: bool, right: bool) -> None:
        """Fault injection: drop wheels. In Safe this drops the OI to Passive (motors stop)."""
        self.wheel_drop_left, self.wheel_drop_right = left, right
        if self.wheel_dropped and self.mode == oi.OIMode.SAFE:
            self._enter(oi.OIMode.PASSIVE)

    def inject_bytes(self, data: bytes) -> None:
        """Fault injection: put raw bytes on the wire before the next frame."""
        self._out += data
        self.counters.garbage_bytes += len(data)

    # --- robot -> host ------------------------------------------------------------------

    def _packet_values(self, ids: tuple[int, ...]) -> list[tuple[int, int]]:
        out: list[tuple[int, int]] = []
        for pid in ids:
            members = oi.GROUP_PACKETS.get(pid, (pid,))
            out.extend((m, self._value(m)) for m in members)
        return out

    def _value(self, pid: int) -> int:
        """The current value of one single packet; unmodelled sensors read 0."""
        if pid == 7:
            return (
                int(self.bump_right)
                | int(self.bump_left) << 1
                | int(self.wheel_drop_right) << 2
                | int(self.wheel_drop_left) << 3
            )
        if pid == 19:
            d = round(self._dist_mm)
            self._dist_mm -= d  # keep the remainder: no drift from rounding
            return max(-32768, min(32767, d))
        if pid == 20:
            a = round(self._angle_deg)
            self._angle_deg -= a
            return max(-32768, min(32767, a))
        if pid == 21:
            return int(oi.ChargingState.NOT_CHARGING)
        if pid == 22:
            return self.voltage_mv
        if pid == 23:
            moving = self.right_mm_s != 0 or self.left_mm_s != 0
            return -600 if moving else -200  # [mA] rough drain: discharging is negative
        if pid == 24:
            return 25
        if pid == 25:
            return self.charge_mah
        if pid == 26:
            return self.capacity_mah
        if pid == 35:
            return int(self.mode)
        if pid == 38:
            return len(self.stream_ids)
        if pid == 41:
            return self.right_mm_s
        if pid == 42:
            return self.left_mm_s
        if pid == 43:
            return math.floor(self._left_mm / oi.ENCODER_MM_PER_COUNT) & 0xFFFF
        if pid == 44:
            return math.floor(self._right_mm / oi.ENCODER_MM_PER_COUNT) & 0xFFFF
        return 0

    def _noise(self, n: int) -> bytes:
        out = bytearray()
        for _ in range(n):
            s = self._noise_state
            s ^= (s << 13) & 0xFFFFFFFF
            s ^= s >> 17
            s ^= (s << 5) & 0xFFFFFFFF
            self._noise_state = s
            out.append(s & 0xFF)
        return bytes(out)

    def frame(self) -> bytes:
        """One stream frame of the requested packets, with faults applied (advances odometry)."""
        self._frame_index += 1
        data = oi.encode_stream_frame(self._packet_values(self.stream_ids))
        prefix = b""
        if self.garbage_every and self._frame_index % self.garbage_every == 0:
            prefix = self._noise(7)
            self.counters.garbage_bytes += len(prefix)
        if self.corrupt_every and self._frame_index % self.corrupt_every == 0:
            data = data[:-1] + bytes([(data[-1] + 1) & 0xFF])  # wrong checksum
            self.counters.corrupted_frames += 1
        self.counters.frames_sent += 1
        return prefix + data

    def stream_bytes(self, now: float) -> bytes:
        """Everything the robot sends by time `now` [s]: replies, injected bytes, and one
        stream frame per 15 ms period elapsed (at most a few after a late call)."""
        out = bytes(self._out)
        self._out.clear()
        if self.silent:
            return b""
        if self.garbage_only:
            if self._next_frame_t is None or now >= self._next_frame_t:
                self._next_frame_t = now + oi.STREAM_PERIOD_S
                noise = self._noise(29)
                self.counters.garbage_bytes += len(noise)
                return out + noise
            return out
        if not (self.streaming and self.stream_ids and self.mode != oi.OIMode.OFF):
            return out
        if self._next_frame_t is None:
            self._next_frame_t, self._stream_t0, self._stream_n = now, now, 0
        frames = []
        while now >= self._next_frame_t and len(frames) < _MAX_BACKLOG_FRAMES:
            frames.append(self.frame())
            self._stream_n += 1
            # t0 + n·T, not repeated += T: no drift of the 15 ms grid from float rounding
            self._next_frame_t = self._stream_t0 + self._stream_n * oi.STREAM_PERIOD_S
        if now >= self._next_frame_t:  # far behind: drop the backlog, like a UART would
            self._next_frame_t, self._stream_t0, self._stream_n = now, now, 0
        return out + b"".join(frames)


class VirtualCreateShell:
    """Runs a VirtualCreate on a pseudo-terminal in a background thread at `rate_hz`.

    The test or CLI opens `slave_path` (or `link`) with pyserial. The shell keeps its own slave
    fd open so the pty never hangs up when the host closes and reopens the port. `reopen()`
    emulates unplugging the cable: a new pty, and the link re-pointed to it atomically.
    Every access to the core from other threads goes through `with_core` (one lock).
    """

    def __init__(
        self,
        core: VirtualCreate,
        *,
        link: str | Path | None = None,
        rate_hz: float = 200.0,
        on_pose: Callable[[Pose2D], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not rate_hz >= 100.0:
            raise ValueError(f"rate_hz must be >= 100 (15 ms stream period), got {rate_hz}")
        self.core = core
        self.link = Path(link) if link is not None else None
        self.period = 1.0 / rate_hz  # [s]
        self.on_pose = on_pose
        self._clock = clock
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master = -1
        self._slave = -1
        self.slave_path = ""
        self.dropped_bytes = 0  # output lost because nobody read the pty
        self._open_pty()

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing: a pty must look like a raw UART
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.slave_path = os.ttyname(slave)
        if self.link is not None:
            tmp = self.link.with_name(self.link.name + ".tmp")
            try:
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()
                tmp.symlink_to(self.slave_path)
                tmp.replace(self.link)
            except OSError:
                # e.g. the link's folder is missing or a directory is in the way: leave no
                # dangling *.tmp link and no open pty behind
                with contextlib.suppress(OSError):
                    tmp.unlink()
                self._close_pty()
                raise
        log.info("virtual %s on %s", self.core.model, self.slave_path)

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1

    def reopen(self) -> str:
        """Close the pty (the host sees EIO, like a pulled cable) and open a new one."""
        with self._lock:
            self._close_pty()
            self._open_pty()
            return self.slave_path

    def unplug(self) -> None:
        """Close the pty and leave it closed (a dangling link: "port gone")."""
        with self._lock:
            self._close_pty()
            if self.link is not None:
                with contextlib.suppress(FileNotFoundError):
                    self.link.unlink()

    def plug(self) -> str:
        """Open a new pty after `unplug()`."""
        with self._lock:
            if self._master < 0:
                self._open_pty()
            return self.slave_path

    def with_core(self, fn: Callable[[VirtualCreate], T]) -> T:
        """Run fn(core) under the shell's lock (fault injection, reading the pose)."""
        with self._lock:
            return fn(self.core)

    def tick(self, now: float, dt: float) -> None:
        """One loop iteration: read host bytes, integrate dt [s], write due output."""
        with self._lock:
            if self._master < 0:
                return
            try:
                while True:
                    data = os.read(self._master, 4096)
                    if not data:
                        break
                    self.core.feed(data)
            except BlockingIOError:
                pass
            except OSError as err:
                if err.errno != errno.EIO:  # EIO: no host has the port open
                    raise
            pose = self.core.step(dt)
            out = self.core.stream_bytes(now)
            if out:
                try:
                    written = os.write(self._master, out)
                except (BlockingIOError, OSError):
                    written = 0  # nobody reads: drop, as a UART would
                self.dropped_bytes += len(out) - written
        if self.on_pose is not None:
            try:
                self.on_pose(pose)
            except Exception:  # a publisher bug must not stop the emulated robot
                log.exception("on_pose callback failed")

    def run(self, stop: threading.Event | None = None) -> None:
        """Loop at the shell's rate until `stop` (or the shell's own event) is set."""
        stop = stop or self._stop
        last = self._clock()
        next_t = last
        while not stop.is_set():
            now = self._clock()
            self.tick(now, now - last)
            last = now
            next_t += self.period
            delay = next_t - self._clock()
            if delay < -self.period:
                next_t = self._clock()  # fell behind (loaded machine): do not spin to catch up
            stop.wait(max(0.0, delay))

    def start(self) -> VirtualCreateShell:
        """Run the loop in a daemon thread; returns self."""
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, name="virtual-create", daemon=True)
        self._thread.start()
        return self

    def drain_input(self) -> None:
        """Feed whatever the host wrote and the loop has not read yet (no physics step).

        close() calls it before the pty goes, so the last bytes a bridge sent just before it
        exited (zero wheels, Passive, Stop) reach the core even if the loop had stopped.
        """
        with self._lock:
            if self._master < 0:
                return
            try:
                while data := os.read(self._master, 4096):
                    self.core.feed(data)
            except (BlockingIOError, OSError):
                pass  # nothing more (EAGAIN), or no host has the port open (EIO)

    def close(self) -> None:
        """Stop the loop, read the host's last bytes, close the pty, remove the link.
        Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.drain_input()
        with self._lock:
            self._close_pty()
            if self.link is not None and self.link.is_symlink():
                with contextlib.suppress(FileNotFoundError):
                    self.link.unlink()

    def __enter__(self) -> VirtualCreateShell:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class TruePosePublisher:
    """An `on_pose` hook that publishes the emulated truth as `wire.TruePose` records.

    put: e.g. `session.declare_publisher(keys.truth(robot_id)).put` (the composition root owns
    the Zenoh session). step counts shell ticks; t_sim = step · period [s]; v, ω come from the
    core's current wheel speeds. every: publish only every n-th tick (a 200 Hz shell publishes
    at 100 Hz with every=2), the step numbers still count every tick. Encoding errors (a
    non-finite pose) are logged, never raised.
    """

    def __init__(
        self,
        put: Callable[[bytes], object],
        robot_id: int,
        core: VirtualCreate,
        period: float,
        *,
        every: int = 1,
    ) -> None:
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        self._put = put
        self.robot_id = robot_id
        self._core = core
        self._period = period  # [s]
        self._every = every
        self.step = 0
        self.published = 0

    def __call__(self, pose: Pose2D) -> None:
        if self.step % self._every:
            self.step += 1
            return
        v, omega = body_twist(
            self._core.right_mm_s / 1000.0, self._core.left_mm_s / 1000.0, self._core.wheel_base
        )
        rec = wire.TruePose(
            self.robot_id,
            self.step,
            self.step * self._period,
            pose.x,
            pose.y,
            pose.theta,
            v,
            omega,
        )
        self.step += 1
        try:
            self._put(wire.encode(rec))
            self.published += 1
        except ValueError as err:
            log.error("virtual create %d: true pose not published: %s", self.robot_id, err)
