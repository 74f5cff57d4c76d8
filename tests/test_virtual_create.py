"""bridge.virtual_create: OI mode rules, physics, stream bytes, faults, pty shell and CLI."""

from __future__ import annotations

import math
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fiedler.agent.core.state import Pose2D
from fiedler.agent.net import wire
from fiedler.bridge import open_interface as oi
from fiedler.bridge.virtual_create import TruePosePublisher, VirtualCreate, VirtualCreateShell

REPO = Path(__file__).resolve().parents[1]


def _driving(model: oi.Model = "create1") -> VirtualCreate:
    vc = VirtualCreate(model)
    vc.feed(oi.start() + oi.safe() + oi.stream(oi.STREAM_PACKETS[model]))
    return vc


def _frames(vc: VirtualCreate, t0: float, t1: float, ids=None) -> list[oi.SensorFrame]:
    parser = oi.StreamParser(ids or oi.STREAM_PACKETS[vc.model])
    out = []
    t = t0
    while t <= t1 + 1e-12:
        out += parser.feed(vc.stream_bytes(t))
        t += 0.005
    return out


def test_starts_off_and_ignores_everything_but_start() -> None:
    vc = VirtualCreate("create2")
    vc.feed(oi.safe() + oi.drive_direct(100, 100))
    assert vc.mode == oi.OIMode.OFF and vc.right_mm_s == 0
    assert vc.counters.ignored_commands == 2
    vc.feed(oi.start())
    assert vc.mode == oi.OIMode.PASSIVE


def test_actuator_commands_ignored_in_passive() -> None:
    vc = VirtualCreate()
    vc.feed(oi.start() + oi.drive_direct(200, 200))
    assert vc.right_mm_s == 0 and vc.counters.ignored_commands == 1


def test_drive_direct_in_safe_sets_wheels_and_moves_forward() -> None:
    vc = _driving()
    vc.feed(oi.drive_direct(200, 200))
    for _ in range(100):
        vc.step(0.01)
    assert vc.pose.x == pytest.approx(0.2) and vc.pose.y == pytest.approx(0.0)


def test_drive_direct_right_faster_turns_left_ccw() -> None:
    vc = _driving()
    vc.feed(oi.drive_direct(150, 50))
    for _ in range(50):
        vc.step(0.01)
    assert vc.pose.theta > 0.0 and vc.pose.y > 0.0


def test_drive_radius_matches_unicycle_curvature() -> None:
    vc = _driving("create2")
    vc.feed(oi.drive(200, 500))  # forward, turning left on a 0.5 m radius
    v = (vc.right_mm_s + vc.left_mm_s) / 2000.0
    omega = (vc.right_mm_s - vc.left_mm_s) / 1000.0 / vc.wheel_base
    assert v == pytest.approx(0.2, abs=1e-3) and v / omega == pytest.approx(0.5, rel=1e-2)
    vc.feed(oi.drive(100, oi.RADIUS_TURN_CCW))
    assert (vc.right_mm_s, vc.left_mm_s) == (100, -100)
    vc.feed(oi.drive(100, oi.RADIUS_STRAIGHT))
    assert (vc.right_mm_s, vc.left_mm_s) == (100, 100)


def test_wheel_drop_in_safe_drops_to_passive_and_stops() -> None:
    vc = _driving()
    vc.feed(oi.drive_direct(200, 200))
    vc.set_wheel_drop(left=True, right=False)
    assert vc.mode == oi.OIMode.PASSIVE and vc.right_mm_s == 0
    vc.feed(oi.safe())  # still dropped: Safe cannot be entered
    assert vc.mode == oi.OIMode.PASSIVE


def test_wheel_drop_in_full_keeps_full_mode() -> None:
    vc = VirtualCreate()
    vc.feed(oi.start() + oi.full() + oi.drive_direct(100, 100))
    vc.set_wheel_drop(True, True)
    assert vc.mode == oi.OIMode.FULL and vc.right_mm_s == 100


def test_stop_173_is_create2_only() -> None:
    vc2 = _driving("create2")
    vc2.feed(oi.stop())
    assert vc2.mode == oi.OIMode.OFF and not vc2.streaming
    vc1 = _driving("create1")
    vc1.feed(oi.stop())
    assert vc1.mode == oi.OIMode.SAFE and vc1.counters.unknown_opcodes == 1


def test_unknown_opcodes_are_counted_and_the_next_command_still_parses() -> None:
    vc = _driving()
    vc.feed(bytes([0, 200, 255]) + oi.drive_direct(-100, 100))
    assert vc.counters.unknown_opcodes == 3
    assert (vc.right_mm_s, vc.left_mm_s) == (-100, 100)


def test_commands_split_across_feeds() -> None:
    vc = _driving()
    cmd = oi.drive_direct(321, -123)
    for b in cmd:
        vc.feed(bytes([b]))
    assert (vc.right_mm_s, vc.left_mm_s) == (321, -123)


def test_firmware_clamps_raw_wheel_speeds() -> None:
    vc = _driving()
    vc.feed(bytes([145, 0x03, 0xE8, 0xFC, 0x18]))  # ±1000 mm/s, beyond the spec
    assert (vc.right_mm_s, vc.left_mm_s) == (500, -500)


def test_stream_frames_every_15_ms_with_valid_checksums() -> None:
    vc = _driving("create2")
    frames = _frames(vc, 0.0, 0.150)
    assert len(frames) == 11  # t = 0, 15, ..., 150 ms
    assert all(f.values[35] == oi.OIMode.SAFE for f in frames)
    assert frames[0].values[22] == vc.voltage_mv


def test_stream_rejects_packets_the_model_lacks() -> None:
    vc = VirtualCreate("create1")
    vc.feed(oi.start() + oi.stream([7, 43]))
    assert not vc.streaming and vc.counters.invalid_arguments == 1


def test_create1_distance_and_angle_sum_to_the_motion() -> None:
    vc = _driving("create1")
    vc.feed(oi.drive_direct(200, 100))
    parser = oi.StreamParser(oi.STREAM_PACKETS["create1"])
    dist = ang = 0
    t = 0.0
    for _ in range(200):
        vc.step(0.005)
        t += 0.005
        for f in parser.feed(vc.stream_bytes(t)):
            dist += f.values[19]
            ang += f.values[20]
    assert dist == pytest.approx(150.0, abs=2)  # 1 s at 150 mm/s, residual-carrying rounding
    assert ang == pytest.approx(math.degrees(vc.pose.theta), abs=1)


def test_create2_encoders_count_wheel_travel() -> None:
    vc = _driving("create2")
    vc.feed(oi.drive_direct(-100, 200))
    for _ in range(100):
        vc.step(0.01)
    f = _frames(vc, 0.0, 0.0)[-1]
    assert f.values[43] == math.floor(200.0 / oi.ENCODER_MM_PER_COUNT)  # LEFT, forward
    assert oi.encoder_delta(0, f.values[44]) == math.floor(-100.0 / oi.ENCODER_MM_PER_COUNT)


def test_bump_is_reported_in_packet_7() -> None:
    vc = _driving()
    vc.set_bump(left=True, right=False)
    s = oi.sensor_state(_frames(vc, 0.0, 0.0)[0].values, "create1")
    assert s.bump_left and not s.bump_right and vc.mode == oi.OIMode.SAFE


def test_corrupt_and_garbage_injection_are_detected_by_the_parser() -> None:
    vc = _driving("create2")
    vc.corrupt_every, vc.garbage_every = 5, 3
    parser = oi.StreamParser(oi.STREAM_PACKETS["create2"])
    good = 0
    for k in range(60):
        good += len(parser.feed(vc.stream_bytes(k * 0.015)))
    assert vc.counters.frames_sent == 60
    assert parser.counters.corrupt_frames == 12 and good == 48
    assert parser.counters.skipped_bytes >= vc.counters.garbage_bytes


def test_silence_and_garbage_only_faults() -> None:
    vc = _driving()
    vc.silent = True
    assert vc.stream_bytes(0.0) == b""
    vc.silent, vc.garbage_only = False, True
    data = b"".join(vc.stream_bytes(k * 0.015) for k in range(20))
    assert len(data) > 0 and oi.StreamParser(oi.STREAM_PACKETS["create1"]).feed(data) == []


def test_sensors_and_query_list_reply_with_bare_data() -> None:
    vc = _driving("create2")
    vc.feed(oi.pause_resume_stream(False) + oi.sensors(35) + oi.query_list([22, 7]))
    assert vc.stream_bytes(-1.0) == bytes([2]) + (16000).to_bytes(2, "big") + bytes([0])


def test_true_pose_publisher_encodes_wire_records() -> None:
    vc = _driving()
    vc.feed(oi.drive_direct(100, 100))
    sent: list[bytes] = []
    pub = TruePosePublisher(sent.append, robot_id=3, core=vc, period=0.01)
    pub(Pose2D(1.0, 2.0, 0.5))
    pub(Pose2D(math.nan, 0.0, 0.0))  # logged, not raised, not sent
    assert len(sent) == 1
    keys = wire.KeySpace("t")
    rec = wire.decode_sample(keys, keys.truth(3), sent[0], frozenset({3}))
    assert isinstance(rec, wire.TruePose)
    assert (rec.robot_id, rec.x, rec.y, rec.theta, rec.v) == (3, 1.0, 2.0, 0.5, 0.1)


# --- shell on a real pty --------------------------------------------------------------------


def _frames_from_fd(fd: int, parser: oi.StreamParser, n: int) -> list[oi.SensorFrame]:
    """Read until n valid frames arrived, or fail after a 5 s deadline."""
    frames: list[oi.SensorFrame] = []
    end = time.monotonic() + 5.0
    while len(frames) < n and time.monotonic() < end:
        ready, _, _ = select.select([fd], [], [], 0.05)
        if ready:
            frames += parser.feed(os.read(fd, 4096))
    assert len(frames) >= n, f"only {len(frames)} frames within 5 s"
    return frames


def test_shell_streams_on_the_pty_slave_and_follows_the_link(tmp_path: Path) -> None:
    link = tmp_path / "create"
    poses: list[Pose2D] = []
    with VirtualCreateShell(VirtualCreate("create2"), link=link, on_pose=poses.append) as shell:
        assert os.path.realpath(link) == shell.slave_path
        fd = os.open(link, os.O_RDWR | os.O_NOCTTY)
        try:
            shell.start()
            os.write(fd, oi.start() + oi.safe() + oi.stream(oi.STREAM_PACKETS["create2"]))
            frames = _frames_from_fd(fd, oi.StreamParser(oi.STREAM_PACKETS["create2"]), 3)
            assert frames[-1].values[35] == oi.OIMode.SAFE
        finally:
            os.close(fd)
        assert poses, "on_pose was never called"
        new = shell.reopen()
        assert os.path.realpath(link) == new == shell.slave_path and os.path.exists(new)
    assert not link.exists()


def test_cli_prints_the_pty_path_and_exits_cleanly_on_sigterm(tmp_path: Path) -> None:
    link = tmp_path / "vc"
    proc = subprocess.Popen(
        [sys.executable, "-m", "fiedler.agent.cli", "virtual-create", "--model", "create1",
         "--link", str(link), "--start-x", "1.5", "--inject-corrupt-every", "4"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        line = proc.stdout.readline() if proc.stdout else ""
        assert line.startswith("virtual create1 on /dev/pts/"), line
        assert os.path.realpath(link) == line.split()[3]
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "stopped" in out and not link.exists()
