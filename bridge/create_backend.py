"""CreateBackend: agent.ports.DriveBackend for an iRobot Create 1 or 2 on a serial port.

Open Interface facts (docs/create.md §9, Create 2 OI spec "Modes", "Drive Direct", "Stream"):
8N1 at 57600 baud (Create 1) or 115200 (Create 2); Start (128) -> Passive, then Safe (131) or,
only when asked, Full (132, no cliff/wheel-drop safety); the sensor Stream (148) sends a frame
every 15 ms; Drive Direct (145) is right wheel first. The OI has NO command watchdog: the last
wheel speeds persist, so the caller (bridge service) must call stop() when commands go stale,
and must call poll() often (≥ 10 Hz): drive() refuses to move the robot when the last valid
sensor frame is older than `stale_after_s`, so a dead stream cannot hide a bump.

Safety: a bump or wheel drop latches a fault: zero wheels are sent at once, drive() sends
zero until clear_fault() (which needs the sensors clear), and poll() reports ok=False with the
reason. close() sends zero wheels, Passive (128) and, on the Create 2, Stop (173); on the
Create 1 (no opcode 173) it pauses the stream and stays in Passive, where it can charge.
close() is idempotent and also runs at interpreter exit (atexit) and from `with`; a service must
turn SIGTERM into SystemExit (signal handler) so those run.

Keep-alive: in Passive the robot sleeps after 5 min of inactivity and then ignores the serial
port until woken (power button, or a low pulse on BRC, mini-DIN pin 5, which this backend does
not drive); in Safe/Full it never sleeps and does not charge, so always close() when done.

Not thread-safe: one thread owns the backend and calls every method.
"""

from __future__ import annotations

import atexit
import contextlib
import errno
import logging
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import serial
from fiedler.agent.config import WHEEL_BASE_M
from fiedler.agent.core.unicycle import limit_wheel_speeds
from fiedler.agent.interfaces import BackendStatus
from fiedler.bridge import open_interface as oi

log = logging.getLogger(__name__)

_READ_MAX = 4096  # [bytes] per poll(); 2.6 s of stream at 115200, never a long block


class CreateBackendError(Exception):
    """A Create backend problem the operator must fix; the message says how."""


class CreatePortError(CreateBackendError):
    """The serial port cannot be opened (missing, permission, busy). `errno` as from the OS."""

    def __init__(self, message: str, errno_: int | None) -> None:
        super().__init__(message)
        self.errno = errno_


def describe_open_error(port: str, err: OSError) -> str:
    """An actionable message for a failed serial open (pyserial's SerialException is OSError)."""
    code = err.errno
    if code == errno.ENOENT:
        return (
            f"{port}: no such serial port. Is the USB-serial cable plugged in? "
            "List candidates with `ls /dev/ttyUSB* /dev/serial/by-id/`."
        )
    if code in (errno.EACCES, errno.EPERM):
        return (
            f"{port}: permission denied. Add your user to the dialout group "
            "(`sudo usermod -aG dialout $USER`, then log out and in; check with `groups`)."
        )
    if code in (errno.EBUSY, errno.EAGAIN, errno.EWOULDBLOCK):
        return (
            f"{port}: port busy: another process holds it (find it with `fuser -v {port}`; "
            "stop the other bridge, minicom/screen, or ModemManager)."
        )
    return f"{port}: cannot open serial port: {err}"


def close_sequence(model: oi.Model) -> bytes:
    """Zero wheels (Drive Direct 0, 0), Passive (128), then Stop (173) on a Create 2 or, on a
    Create 1 (no opcode 173), Pause Stream: what close() and emergency_stop_port() send."""
    tail = oi.stop() if model == "create2" else oi.pause_resume_stream(False)
    return oi.drive_direct(0, 0) + oi.passive() + tail


def emergency_stop_port(port: str, model: oi.Model, *,
                        serial_factory: Callable[..., Any] = serial.Serial) -> str | None:
    """The watchdog below a bridge: open `port` and send close_sequence(model).

    For a supervisor whose bridge process died (SIGKILL, crash): the Create keeps executing
    its last Drive Direct, as the OI has no command timeout. The dead bridge's exclusive lock
    went with its file descriptor, so the port opens here. Returns None when the bytes were
    written, else a one-line reason (the port is gone, someone else holds it).
    """
    try:
        ser = serial_factory(port=port, baudrate=oi.BAUD_RATE[model],
                             bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
                             stopbits=serial.STOPBITS_ONE, timeout=0, write_timeout=0.2,
                             exclusive=True)
    except OSError as err:
        return describe_open_error(port, err)
    try:
        ser.write(close_sequence(model))
        ser.flush()
    except OSError as err:
        return f"{port}: could not send the stop sequence: {err}"
    finally:
        with contextlib.suppress(OSError):
            ser.close()
    return None


class CreateBackend:
    """DriveBackend for a real (or virtual) iRobot Create over pyserial.

    port: e.g. /dev/ttyUSB0 or a /dev/serial/by-id/ path (stable across replugging).
    model: 'create1' (57600 baud, wheel base 0.258 m) or 'create2' (115200, 0.235 m).
    full: use Full mode (no cliff/wheel-drop safety in the firmware) instead of Safe.
    wheel_speed_max [m/s]: limit_wheel_speeds scales (v, ω) so no wheel exceeds it.
    connect: open now (raises CreatePortError with a fix) or leave it to poll() (retries).
    serial_factory / clock / sleep: injection points for tests.
    """

    def __init__(
        self,
        port: str,
        model: oi.Model = "create1",
        *,
        full: bool = False,
        wheel_speed_max: float = 0.5,
        baudrate: int | None = None,
        packet_ids: Sequence[int] | None = None,
        no_data_timeout_s: float = 1.0,
        stale_after_s: float = 0.25,
        restart_period_s: float = 0.5,
        backoff_s: tuple[float, float] = (0.1, 2.0),
        mode_settle_s: float = 0.05,
        connect: bool = True,
        serial_factory: Callable[..., Any] = serial.Serial,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if model not in WHEEL_BASE_M:
            raise ValueError(f"model must be one of {sorted(WHEEL_BASE_M)}, got {model!r}")
        if not (math.isfinite(wheel_speed_max) and 0.0 < wheel_speed_max <= 0.5):
            raise ValueError(f"wheel_speed_max must be in (0, 0.5] m/s, got {wheel_speed_max}")
        self.port = port
        self.model: oi.Model = model
        self.full = full
        self.wheel_base = WHEEL_BASE_M[model]  # [m]
        self.wheel_speed_max = wheel_speed_max  # [m/s]
        self.baudrate = baudrate or oi.BAUD_RATE[model]
        self.packet_ids = tuple(packet_ids or oi.STREAM_PACKETS[model])
        for pid in self.packet_ids:
            if not oi.packet_available(pid, model):
                raise ValueError(f"packet {pid} is not available on the {model}")
        self.no_data_timeout_s = no_data_timeout_s
        self.stale_after_s = stale_after_s
        self.restart_period_s = restart_period_s
        self.backoff_min_s, self.backoff_max_s = backoff_s
        self.mode_settle_s = mode_settle_s
        self._serial_factory = serial_factory
        self._clock = clock
        self._sleep = sleep

        self._ser: Any = None
        self._parser = oi.StreamParser(self.packet_ids)
        self.sensors: oi.SensorState | None = None  # the latest valid frame, decoded
        self.last_command_mm_s: tuple[int, int] = (0, 0)  # (right, left) last sent
        self._fault = ""  # latched safety fault (bump, wheel drop)
        self._link_reason = "not connected yet"
        self._closed = False
        self._backoff = self.backoff_min_s
        self._next_attempt = clock()
        self._connected_at = 0.0
        self._last_frame_t: float | None = None
        self._last_restart_t = 0.0
        self._mode_confirmed = False
        self._bytes_since_connect = 0
        self._counters = {
            "frames": 0,
            "reconnects": 0,
            "commands_sent": 0,
            "drive_refused": 0,
            "bad_commands": 0,
            "link_errors": 0,
            "bytes_received": 0,
        }
        atexit.register(self.close)
        if connect:
            try:
                self._connect()
            except CreatePortError:
                atexit.unregister(self.close)
                self._closed = True
                raise

    # --- connection ---------------------------------------------------------------------

    def _connect(self) -> None:
        """Open 8N1 at the model's baud, then Start, Safe/Full and Stream (raises on open)."""
        try:
            ser = self._serial_factory(
                port=self.port,
                baudrate=self.baudrate,
                bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE,
                timeout=0,  # reads return at once: poll() never blocks
                write_timeout=0.2,
                exclusive=True,  # two bridges must never drive one robot
            )
        except OSError as err:  # SerialException is an OSError subclass
            raise CreatePortError(describe_open_error(self.port, err), err.errno) from None
        self._ser = ser
        with contextlib.suppress(OSError):
            ser.reset_input_buffer()  # bytes from before this session are stale
        now = self._clock()
        self._connected_at = now
        self._bytes_since_connect = 0
        self._last_frame_t = None
        self._mode_confirmed = False  # a frame has shown Safe/Full since this connect
        self._parser.reset()
        self._link_reason = ""
        self._backoff = self.backoff_min_s
        log.info("opened %s at %d baud for %s", self.port, self.baudrate, self.model)
        self._send_startup()

    def _send_startup(self) -> None:
        """Start -> Passive, settle, Safe (or Full), then request the sensor stream."""
        self._last_restart_t = self._clock()
        if not self._write(oi.start()):
            return
        self._sleep(self.mode_settle_s)  # the OI needs a moment after a mode change
        mode_cmd = oi.full() if self.full else oi.safe()
        self._write(mode_cmd + oi.stream(self.packet_ids))

    def _link_lost(self, err: OSError) -> None:
        self._counters["link_errors"] += 1
        if self._ser is not None:
            with contextlib.suppress(OSError):
                self._ser.close()
        self._ser = None
        self._link_reason = f"serial link to {self.port} lost ({err}); reconnecting"
        self._next_attempt = self._clock() + self._backoff
        log.warning("%s", self._link_reason)

    def _try_reconnect(self, now: float) -> None:
        if now < self._next_attempt:
            return
        try:
            self._connect()
        except CreatePortError as err:
            self._link_reason = f"{err} (retrying every {self._backoff:.1f} s)"
            self._next_attempt = now + self._backoff
            self._backoff = min(2.0 * self._backoff, self.backoff_max_s)
            return
        self._counters["reconnects"] += 1

    def _write(self, data: bytes) -> bool:
        if self._ser is None:
            return False
        try:
            self._ser.write(data)
        except OSError as err:
            self._link_lost(err)
            return False
        self._counters["commands_sent"] += 1
        return True

    # --- DriveBackend -------------------------------------------------------------------

    def drive(self, v: float, omega: float) -> None:
        """Drive at (v [m/s], ω [rad/s]), wheel-limited; zero wheels when not driveable."""
        if self._closed:
            return
        if not (isinstance(v, int | float) and isinstance(omega, int | float)) or not (
            math.isfinite(v) and math.isfinite(omega)
        ):
            self._counters["bad_commands"] += 1
            log.warning("non-finite drive command (%r, %r): stopping", v, omega)
            self.stop()
            return
        if self._refusal() is not None:
            self._counters["drive_refused"] += 1
            self.stop()
            return
        v_l, omega_l = limit_wheel_speeds(v, omega, self.wheel_base, self.wheel_speed_max)
        self._send_wheels(oi.drive_direct_from_twist(v_l, omega_l, self.wheel_base))

    def stop(self) -> None:
        """Send Drive Direct 0, 0 now (if the port is open)."""
        if not self._closed:
            self._send_wheels(oi.drive_direct(0, 0))

    def _send_wheels(self, cmd: bytes) -> None:
        if self._write(cmd):
            self.last_command_mm_s = (
                int.from_bytes(cmd[1:3], "big", signed=True),
                int.from_bytes(cmd[3:5], "big", signed=True),
            )

    def poll(self) -> BackendStatus:
        """Read and parse available bytes, enforce safety, reconnect; never raises."""
        if self._closed:
            return BackendStatus(ok=False, mode="unknown", reason="backend closed")
        now = self._clock()
        if self._ser is None:
            self._try_reconnect(now)
        if self._ser is not None:
            self._read(now)
        if self._ser is not None:
            self._diagnose(now)
        return self._status(now)

    def _read(self, now: float) -> None:
        try:
            waiting = self._ser.in_waiting
            data = self._ser.read(min(max(1, waiting), _READ_MAX))
        except OSError as err:  # includes SerialException: device gone
            self._link_lost(err)
            return
        if not data:
            return
        self._bytes_since_connect += len(data)
        self._counters["bytes_received"] += len(data)
        for frame in self._parser.feed(data):
            self._counters["frames"] += 1
            self._last_frame_t = now
            self.sensors = oi.sensor_state(frame.values, self.model)
            self._check_safety(self.sensors)

    def _check_safety(self, s: oi.SensorState) -> None:
        if not (s.bumped or s.wheel_dropped):
            return
        if not self._fault:
            parts = []
            if s.bump_left or s.bump_right:
                side = (
                    "both" if s.bump_left and s.bump_right else "left" if s.bump_left else "right"
                )
                parts.append(f"bump ({side})")
            if s.wheel_dropped:
                parts.append("wheel drop")
            self._fault = " and ".join(parts) + ": robot stopped; call clear_fault() when clear"
            log.warning("%s", self._fault)
        # Every frame while the condition holds: zero wheels again (cheap, and it wins over any
        # command that raced in before the fault latched).
        self.stop()

    def _diagnose(self, now: float) -> None:
        """Re-send the start sequence until frames flow; explain why they do not."""
        since = now - self._connected_at
        if self._last_frame_t is None:
            if now - self._last_restart_t >= self.restart_period_s:
                self._send_startup()  # libcreate re-sends Start+Stream the same way
            if since < self.no_data_timeout_s:
                self._link_reason = "waiting for the first sensor frame"
            elif self._bytes_since_connect:
                self._link_reason = (
                    f"{self._bytes_since_connect} bytes arrived on {self.port} in {since:.1f} s "
                    f"but no valid sensor frame: check baud: Create 1 is 57600, Create 2 is "
                    f"115200 (using {self.baudrate} for {self.model})"
                )
            else:
                self._link_reason = (
                    f"no data from the robot on {self.port} for {since:.1f} s — is it on, is the "
                    "cable in? (in Passive it sleeps after 5 min: press Power)"
                )
            return
        mode = self.sensors.oi_mode if self.sensors is not None else None
        if mode in (oi.OIMode.SAFE, oi.OIMode.FULL):
            self._mode_confirmed = True
        elif (
            not self._mode_confirmed
            and not self._fault
            and now - self._last_restart_t >= self.restart_period_s
        ):
            # Frames flow but the mode command was lost (robot not ready right after Start):
            # ask again, at the restart cadence, until a frame confirms Safe/Full once.
            self._last_restart_t = now
            self._write(oi.full() if self.full else oi.safe())
        age = now - self._last_frame_t
        if age > self.no_data_timeout_s:
            self._link_reason = (
                f"sensor stream stopped {age:.1f} s ago on {self.port} — is it on, is the "
                "cable in?"
            )
            if now - self._last_restart_t >= self.restart_period_s:
                self._send_startup()
        else:
            self._link_reason = ""

    def _refusal(self) -> str | None:
        """Why drive() must not move the robot now, or None."""
        if self._ser is None:
            return self._link_reason or "not connected"
        if self._fault:
            return self._fault
        now = self._clock()
        if self._last_frame_t is None or now - self._last_frame_t > self.stale_after_s:
            return self._link_reason or "no fresh sensor frame"
        mode = self.sensors.oi_mode if self.sensors else None
        if mode in (oi.OIMode.OFF, oi.OIMode.PASSIVE):
            return f"robot is in {oi.mode_label(mode)} mode"
        return None

    def _status(self, now: float) -> BackendStatus:
        s = self.sensors
        mode = "unknown"
        if self._ser is not None and s is not None and s.oi_mode is not None:
            mode = oi.mode_label(s.oi_mode)
        reason = self._fault or self._link_reason
        if not reason and mode in ("off", "passive"):
            reason = (
                f"robot dropped to {mode} (cliff, wheel drop or charger in Safe mode); "
                "call clear_fault() to re-enter Safe"
            )
        counters = dict(self._counters)
        counters["corrupt_frames"] = self._parser.counters.corrupt_frames
        counters["skipped_bytes"] = self._parser.counters.skipped_bytes
        if s is not None:
            for name in ("charge_mah", "capacity_mah", "left_encoder", "right_encoder"):
                value = getattr(s, name)
                if value is not None:
                    counters[name] = value
        return BackendStatus(
            ok=not reason and self._ser is not None,
            mode=mode,
            reason=reason,
            battery_v=s.battery_v if s is not None else None,
            counters=counters,
        )

    def clear_fault(self) -> bool:
        """Clear a latched bump/wheel-drop fault and re-enter Safe/Full, if sensors are clear."""
        s = self.sensors
        if self._closed or s is None or s.bumped or s.wheel_dropped:
            return False
        self._fault = ""
        self._write(oi.full() if self.full else oi.safe())
        return True

    def close(self) -> None:
        """Zero wheels, Passive (128), then Stop (173) on a Create 2; release the port."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        ser, self._ser = self._ser, None
        if ser is None:
            return
        tail = oi.stop() if self.model == "create2" else oi.pause_resume_stream(False)
        try:
            ser.write(close_sequence(self.model))
            ser.flush()
        except OSError as err:
            log.warning("could not send the close sequence to %s: %s", self.port, err)
        finally:
            with contextlib.suppress(OSError):
                ser.close()
        if self._counters["frames"] == 0:
            # Never heard from it: what state it is in is unknown (maybe off, maybe no cable).
            log.info("closed %s (the robot never answered; sent zero wheels and Passive in "
                     "case it listens)", self.port)
            return
        log.info(
            "closed %s (%s left in %s)",
            self.port,
            self.model,
            "off" if tail[0] == 173 else "passive",
        )

    def __enter__(self) -> CreateBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
