"""CreateBackend against a VirtualCreate over a REAL pseudo-terminal (pyserial on the slave).

Every wait is a condition with a 5 s deadline; the backend is polled while waiting.
"""

from __future__ import annotations

import errno
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from fiedler.agent.core.unicycle import limit_wheel_speeds, wheel_speeds
from fiedler.agent.interfaces import BackendStatus, DriveBackend
from fiedler.bridge import open_interface as oi
from fiedler.bridge.create_backend import CreateBackend, CreatePortError, describe_open_error
from fiedler.bridge.virtual_create import VirtualCreate, VirtualCreateShell

REPO = Path(__file__).resolve().parents[1]
DEADLINE_S = 5.0
FAST = {"no_data_timeout_s": 0.3, "backoff_s": (0.02, 0.1), "mode_settle_s": 0.0}


def wait_for(
    backend: CreateBackend,
    cond: Callable[[BackendStatus], bool],
    what: str,
    *,
    drive: tuple[float, float] | None = None,
) -> BackendStatus:
    """Poll (and optionally keep driving) until cond(status) holds; fail after DEADLINE_S."""
    end = time.monotonic() + DEADLINE_S
    st = backend.poll()
    while not cond(st):
        if time.monotonic() > end:
            pytest.fail(f"timed out waiting for {what}; last status {st}")
        if drive is not None:
            backend.drive(*drive)
        time.sleep(0.005)
        st = backend.poll()
    return st


def wait_core(shell: VirtualCreateShell, cond: Callable[[VirtualCreate], bool], what: str,
              backend: CreateBackend | None = None) -> None:  # fmt: skip
    end = time.monotonic() + DEADLINE_S
    while not shell.with_core(cond):
        if time.monotonic() > end:
            pytest.fail(f"timed out waiting for {what}")
        if backend is not None:
            backend.poll()
        time.sleep(0.005)


@pytest.fixture(params=["create1", "create2"])
def model(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def shell(tmp_path: Path, model: str) -> Iterator[VirtualCreateShell]:
    with VirtualCreateShell(VirtualCreate(model), link=tmp_path / "create") as sh:  # type: ignore[arg-type]
        sh.start()
        yield sh


@pytest.fixture
def backend(shell: VirtualCreateShell, model: str) -> Iterator[CreateBackend]:
    b = CreateBackend(str(shell.link), model, **FAST)  # type: ignore[arg-type]
    try:
        yield b
    finally:
        b.close()


def _ok(st: BackendStatus) -> bool:
    return st.ok


def test_backend_satisfies_the_drive_backend_protocol(backend: CreateBackend) -> None:
    port: DriveBackend = backend
    assert callable(port.poll)


def test_connects_in_safe_and_reports_battery_mode_counters(
    backend: CreateBackend, shell: VirtualCreateShell
) -> None:
    st = wait_for(backend, _ok, "a healthy status")
    assert st.mode == "safe" and st.reason == ""
    assert st.battery_v == pytest.approx(16.0)
    assert st.counters["frames"] >= 1 and st.counters["corrupt_frames"] == 0
    assert st.counters["charge_mah"] == 2500 and st.counters["capacity_mah"] == 2700
    sent = shell.with_core(lambda c: list(c.received))
    assert sent[:2] == [oi.start(), oi.safe()]
    assert sent[2] == oi.stream(oi.STREAM_PACKETS[backend.model])


@pytest.fixture
def ready(backend: CreateBackend) -> CreateBackend:
    wait_for(backend, _ok, "a healthy status")
    return backend


def _drive_until(backend: CreateBackend, shell: VirtualCreateShell, v: float, omega: float,
                 cond: Callable[[VirtualCreate], bool], what: str) -> None:  # fmt: skip
    end = time.monotonic() + DEADLINE_S
    while not shell.with_core(cond):
        if time.monotonic() > end:
            pytest.fail(f"timed out waiting for {what}")
        backend.drive(v, omega)
        backend.poll()
        time.sleep(0.005)


def test_forward_and_turning_motion(ready: CreateBackend, shell: VirtualCreateShell) -> None:
    _drive_until(ready, shell, 0.2, 0.0, lambda c: c.pose.x > 0.03, "forward motion")
    p = shell.with_core(lambda c: c.pose)
    assert abs(p.y) < 1e-9 and p.theta == 0.0
    _drive_until(ready, shell, 0.0, 1.0, lambda c: c.pose.theta > 0.1, "a CCW turn")


def test_reverse_motion(ready: CreateBackend, shell: VirtualCreateShell) -> None:
    _drive_until(ready, shell, -0.15, 0.0, lambda c: c.pose.x < -0.02, "reverse motion")


def test_drive_applies_limit_wheel_speeds_keeping_curvature(
    ready: CreateBackend, shell: VirtualCreateShell
) -> None:
    b = ready.wheel_base
    ready.drive(0.4, 3.0)  # right wheel would be 0.4 + 1.5·b > 0.5 m/s
    v, om = limit_wheel_speeds(0.4, 3.0, b, 0.5)
    right, left = wheel_speeds(v, om, b)
    assert ready.last_command_mm_s == (oi.mm_s_from_m_s(right), oi.mm_s_from_m_s(left))
    assert max(map(abs, ready.last_command_mm_s)) == 500
    wait_core(shell, lambda c: c.right_mm_s == 500, "the limited command")
    ready.drive(2.0, 0.0)
    assert ready.last_command_mm_s == (500, 500)


def test_stop_puts_zero_wheels_on_the_wire(ready: CreateBackend, shell: VirtualCreateShell) -> None:
    ready.drive(0.2, 0.0)
    wait_core(shell, lambda c: c.right_mm_s == 200, "wheels turning")
    ready.stop()
    wait_core(shell, lambda c: c.right_mm_s == 0 and c.left_mm_s == 0, "zero wheels")
    assert shell.with_core(lambda c: c.received[-1]) == bytes([145, 0, 0, 0, 0])


def test_non_finite_command_stops_instead_of_moving(
    ready: CreateBackend, shell: VirtualCreateShell
) -> None:
    ready.drive(0.2, 0.0)
    ready.drive(math.nan, 0.0)
    assert ready.last_command_mm_s == (0, 0)
    wait_core(shell, lambda c: c.received[-1] == oi.drive_direct(0, 0), "zero wheels")
    assert ready.poll().counters["bad_commands"] == 1


def test_close_sends_zero_passive_then_stop_and_is_idempotent(
    ready: CreateBackend, shell: VirtualCreateShell, model: str
) -> None:
    ready.drive(0.2, 0.0)
    ready.close()
    ready.close()
    tail = [oi.stop()] if model == "create2" else [oi.pause_resume_stream(False)]
    expected = [oi.drive_direct(0, 0), oi.passive(), *tail]
    wait_core(shell, lambda c: list(c.received)[-3:] == expected, "the close sequence")
    mode = shell.with_core(lambda c: c.mode)
    assert mode == (oi.OIMode.OFF if model == "create2" else oi.OIMode.PASSIVE)
    st = ready.poll()
    assert not st.ok and st.reason == "backend closed"
    ready.drive(0.3, 0.0)  # after close: no effect, no exception
    assert shell.with_core(lambda c: c.right_mm_s) == 0


_SUBPROCESS = """
import signal, sys, time
from fiedler.bridge.create_backend import CreateBackend
signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # SIGTERM -> SystemExit -> close()
with CreateBackend(sys.argv[1], sys.argv[2], no_data_timeout_s=0.3) as b:
    announced = False
    while True:
        st = b.poll()
        b.drive(0.1, 0.0)
        if st.ok and not announced:
            print("ready", flush=True)
            announced = True
        time.sleep(0.005)
"""


def test_sigterm_of_a_process_running_the_backend_leaves_the_robot_passive(
    shell: VirtualCreateShell, model: str
) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-c", _SUBPROCESS, str(shell.link), model],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "ready"
        wait_core(shell, lambda c: c.right_mm_s == 100, "the subprocess driving")
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=DEADLINE_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    expected_mode = oi.OIMode.OFF if model == "create2" else oi.OIMode.PASSIVE
    wait_core(shell, lambda c: c.mode == expected_mode and c.right_mm_s == 0, "Passive/Off")
    assert oi.passive() in shell.with_core(lambda c: list(c.received)[-3:])


def test_reconnects_after_the_pty_is_closed_and_reopened(
    ready: CreateBackend, shell: VirtualCreateShell
) -> None:
    shell.reopen()  # the cable was pulled and plugged back: new /dev/pts/N, same link
    st = wait_for(ready, lambda s: s.ok and s.counters["reconnects"] >= 1, "a reconnect")
    assert st.counters["link_errors"] >= 1 and st.mode == "safe"
    _drive_until(ready, shell, 0.2, 0.0, lambda c: c.pose.x > 0.02, "motion after reconnect")


def test_port_gone_reports_why_and_recovers_without_raising(
    ready: CreateBackend, shell: VirtualCreateShell
) -> None:
    shell.unplug()
    st = wait_for(ready, lambda s: "no such serial port" in s.reason, "a port-gone reason")
    assert not st.ok and st.mode == "unknown"
    ready.drive(0.2, 0.0)  # must not raise while disconnected
    shell.plug()
    wait_for(ready, lambda s: s.ok and s.counters["reconnects"] >= 1, "a reconnect")


def test_corrupt_frames_are_counted_and_skipped_without_losing_sync(
    ready: CreateBackend, shell: VirtualCreateShell
) -> None:
    def faults(c: VirtualCreate) -> None:
        c.corrupt_every, c.garbage_every = 3, 4

    shell.with_core(faults)
    base = ready.poll().counters
    # two good frames in three keep the stream fresh: the status stays ok
    st = wait_for(ready, lambda s: s.ok and s.counters["corrupt_frames"] >= 5, "corrupt frames")
    sent = shell.with_core(lambda c: c.counters.frames_sent - c.counters.corrupted_frames)
    assert st.counters["skipped_bytes"] > base["skipped_bytes"]
    # no good frame is lost to a corrupt neighbour: two good ones per corrupt one arrive
    corrupt = st.counters["corrupt_frames"] - base["corrupt_frames"]
    assert st.counters["frames"] - base["frames"] >= 2 * corrupt - 4
    assert st.counters["frames"] <= sent


def test_bump_stops_the_robot_and_latches_until_cleared(
    ready: CreateBackend, shell: VirtualCreateShell
) -> None:
    _drive_until(ready, shell, 0.2, 0.0, lambda c: c.right_mm_s == 200, "driving")
    shell.with_core(lambda c: c.set_bump(left=True, right=False))
    st = wait_for(ready, lambda s: not s.ok, "the bump fault")
    assert "bump (left)" in st.reason
    wait_core(shell, lambda c: c.right_mm_s == 0 and c.left_mm_s == 0, "zero wheels")
    ready.drive(0.2, 0.0)  # refused while latched: zero again
    assert ready.last_command_mm_s == (0, 0)
    assert not ready.clear_fault()  # still pressed
    shell.with_core(lambda c: c.set_bump(False, False))
    wait_for(ready, lambda s: ready.sensors is not None and not ready.sensors.bumped, "release")
    assert not ready.poll().ok  # still latched until cleared
    assert ready.clear_fault()
    wait_for(ready, _ok, "a healthy status after clear_fault")
    _drive_until(ready, shell, 0.2, 0.0, lambda c: c.right_mm_s == 200, "driving again")


def test_wheel_drop_stops_and_reports(ready: CreateBackend, shell: VirtualCreateShell) -> None:
    _drive_until(ready, shell, 0.2, 0.0, lambda c: c.right_mm_s == 200, "driving")
    shell.with_core(lambda c: c.set_wheel_drop(left=False, right=True))
    st = wait_for(ready, lambda s: "wheel drop" in s.reason, "the wheel-drop fault")
    assert not st.ok
    wait_for(ready, lambda s: s.mode == "passive", "Safe -> Passive on wheel drop")
    assert shell.with_core(lambda c: c.right_mm_s) == 0


def test_stale_stream_refuses_to_drive_and_says_why(
    ready: CreateBackend, shell: VirtualCreateShell
) -> None:
    shell.with_core(lambda c: setattr(c, "silent", True))
    st = wait_for(ready, lambda s: "stream stopped" in s.reason, "a stale-stream reason")
    assert not st.ok and "is it on, is the cable in?" in st.reason
    ready.drive(0.2, 0.0)
    assert ready.last_command_mm_s == (0, 0)


@pytest.mark.parametrize("model", ["create2"])
def test_bytes_without_frames_say_check_baud(shell: VirtualCreateShell) -> None:
    shell.with_core(lambda c: setattr(c, "garbage_only", True))
    with CreateBackend(str(shell.link), "create2", **FAST) as b:  # type: ignore[arg-type]
        st = wait_for(b, lambda s: "check baud" in s.reason, "a wrong-baud diagnosis")
    assert "Create 1 is 57600, Create 2 is 115200" in st.reason and not st.ok


@pytest.mark.parametrize("model", ["create1"])
def test_no_bytes_at_all_say_is_the_robot_on(shell: VirtualCreateShell) -> None:
    shell.with_core(lambda c: setattr(c, "silent", True))
    with CreateBackend(str(shell.link), "create1", **FAST) as b:  # type: ignore[arg-type]
        st = wait_for(b, lambda s: "no data" in s.reason, "a no-data diagnosis")
        assert "is it on, is the cable in?" in st.reason and not st.ok
        # the start sequence is re-sent while nothing arrives (robot may have been asleep)
        wait_core(shell, lambda c: c.counters.opcodes.get(128, 0) >= 2, "a re-sent Start", b)


@pytest.mark.parametrize("model", ["create2"])
def test_lost_safe_command_is_resent_until_a_frame_confirms_safe(
    shell: VirtualCreateShell,
) -> None:
    shell.with_core(lambda c: setattr(c, "lose_mode_commands", 2))
    with CreateBackend(str(shell.link), "create2", **FAST) as b:  # type: ignore[arg-type]
        wait_for(b, lambda s: s.mode == "passive", "frames in Passive")
        st = wait_for(b, _ok, "Safe after re-sent mode commands")
    assert st.mode == "safe"
    assert shell.with_core(lambda c: c.counters.opcodes[oi.Opcode.SAFE]) >= 3


def test_missing_port_raises_an_actionable_error(tmp_path: Path) -> None:
    with pytest.raises(CreatePortError) as info:
        CreateBackend(str(tmp_path / "nope"), "create1")
    assert "no such serial port" in str(info.value) and info.value.errno == errno.ENOENT


@pytest.mark.parametrize("model", ["create2"])
def test_second_backend_on_the_same_port_reports_busy(ready: CreateBackend) -> None:
    with pytest.raises(CreatePortError) as info:
        CreateBackend(ready.port, "create2")
    assert "busy" in str(info.value)


def test_open_error_messages_name_the_fix() -> None:
    assert "dialout" in describe_open_error("/dev/ttyUSB0", OSError(errno.EACCES, "denied"))
    assert "busy" in describe_open_error("/dev/ttyUSB0", OSError(errno.EBUSY, "busy"))
    assert "ttyUSB" in describe_open_error("/dev/ttyUSB9", OSError(errno.ENOENT, "gone"))


def test_deferred_connect_retries_until_the_port_appears(tmp_path: Path) -> None:
    link = tmp_path / "late"
    b = CreateBackend(str(link), "create2", connect=False, **FAST)  # type: ignore[arg-type]
    try:
        st = wait_for(b, lambda s: "no such serial port" in s.reason, "a missing-port reason")
        assert not st.ok
        with VirtualCreateShell(VirtualCreate("create2"), link=link) as sh:
            sh.start()
            wait_for(b, _ok, "the late robot")
    finally:
        b.close()


def test_constructor_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError):
        CreateBackend("/dev/null", "roomba", connect=False)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        CreateBackend("/dev/null", "create1", wheel_speed_max=0.7, connect=False)
    with pytest.raises(ValueError):
        CreateBackend("/dev/null", "create1", packet_ids=[43], connect=False)
    assert os.path.exists("/dev/null")
