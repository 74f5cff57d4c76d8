"""ViconEmulator: real datagrams, determinism, noise, dropout, occlusion, swaps, UDP shell."""

from __future__ import annotations

import math
import threading
import time

import pytest
from fiedler.agent.config import parse_config
from fiedler.agent.core.state import Pose2D
from fiedler.agent.interfaces import BodySample, MocapFrame
from fiedler.agent.net.wire import TruePose, encode
from fiedler.mocap.sanity import SanityGate
from fiedler.mocap.udp_source import ViconUdpSource
from fiedler.mocap.vicon_datagram import item_pose2d, parse_datagram
from fiedler.mocap.vicon_emulator import (
    Occlusion,
    Swap,
    TruePoseCache,
    ViconEmulator,
    emulate_udp,
    send_frames,
)

SUBJECTS = ["create1", "create2", "create3"]
TRUTH = {"create1": Pose2D(0.0, 0.0, 0.0), "create2": Pose2D(1.0, 0.0, 1.0),
         "create3": Pose2D(0.0, 1.5, -2.0)}
IDS = {"create1": 1, "create2": 2, "create3": 3}


def run(emu: ViconEmulator, n: int) -> list:  # list[EmulatedFrame]
    return [emu.step(TRUTH) for _ in range(n)]


def to_mocap(datagram: bytes, t: float) -> MocapFrame:
    f = parse_datagram(datagram)
    return MocapFrame(f.frame_number, t, tuple(BodySample(i.name, None if i.is_all_zero()
                                                          else item_pose2d(i)) for i in f.items))


def test_noise_free_frames_carry_the_true_poses() -> None:
    (fr,) = run(ViconEmulator(SUBJECTS), 1)
    assert fr.frame_number == 1 and fr.t_capture == 0.0 and len(fr.datagrams) == 1
    items = parse_datagram(fr.datagrams[0]).items
    for it in items:
        p, q = item_pose2d(it), TRUTH[it.name]
        assert (p.x, p.y, p.theta) == pytest.approx((q.x, q.y, q.theta))


def test_same_seed_same_bytes_other_seed_other_bytes() -> None:
    kw = {"noise_m": 0.002, "noise_rad": 0.01, "dropout_p": 0.1}
    a = run(ViconEmulator(SUBJECTS, seed=3, **kw), 50)
    b = run(ViconEmulator(SUBJECTS, seed=3, **kw), 50)
    c = run(ViconEmulator(SUBJECTS, seed=4, **kw), 50)
    assert a == b and a != c


def test_noise_has_the_requested_spread() -> None:
    frames = run(ViconEmulator(["create1"], noise_m=0.005, seed=1), 2000)
    xs = [item_pose2d(parse_datagram(f.datagrams[0]).items[0]).x for f in frames]
    mean = sum(xs) / len(xs)
    std = math.sqrt(sum((x - mean) ** 2 for x in xs) / len(xs))
    assert std == pytest.approx(0.005, rel=0.1)


def test_dropout_leaves_frame_gaps_the_gate_counts() -> None:
    frames = run(ViconEmulator(SUBJECTS, dropout_p=0.3, seed=2), 200)
    gate = SanityGate(subject_to_id=IDS)
    for f in frames:
        for d in f.datagrams:
            gate.accept(to_mocap(d, f.t_capture))
    received = [f.frame_number for f in frames if f.datagrams]
    assert 110 < len(received) < 170
    assert gate.counters["frames_skipped"] == received[-1] - received[0] + 1 - len(received)


@pytest.mark.parametrize("style", ["omit", "zeros"])
def test_occluded_subject_yields_no_pose(style: str) -> None:
    emu = ViconEmulator(SUBJECTS, occlusions=[Occlusion("create2", 0.05, 0.1)],
                        occlusion_style=style)  # type: ignore[arg-type]
    gate = SanityGate(subject_to_id=IDS)
    published: dict[int, list[int]] = {}
    for f in run(emu, 15):
        for g in gate.accept(to_mocap(f.datagrams[0], f.t_capture)):
            published.setdefault(g.frame, []).append(g.robot_id)
    assert [n for n in range(1, 16) if 2 not in published.get(n, [])] == [6, 7, 8, 9, 10]


def test_swap_event_is_rejected_by_the_gate() -> None:
    emu = ViconEmulator(SUBJECTS, swaps=[Swap("create1", "create2", 0.05, 1.0)])
    gate = SanityGate(subject_to_id=IDS)
    for f in run(emu, 20):
        out = gate.accept(to_mocap(f.datagrams[0], f.t_capture))
        ids = [g.robot_id for g in out]
        assert ids == ([1, 2, 3] if f.t_capture < 0.05 else [3])
    assert gate.quarantined_ids() == [1, 2]


def test_latency_sets_the_due_time() -> None:
    (a, b) = run(ViconEmulator(SUBJECTS, rate_hz=50, latency_s=0.03), 2)
    assert (a.t_due, b.t_due) == pytest.approx((0.03, 0.05))


def test_frames_can_be_split_over_datagrams() -> None:
    (fr,) = run(ViconEmulator(SUBJECTS, max_items_per_datagram=2), 1)
    assert [len(parse_datagram(d).items) for d in fr.datagrams] == [2, 1]
    assert {parse_datagram(d).frame_number for d in fr.datagrams} == {1}


def test_bad_parameters_are_refused() -> None:
    with pytest.raises(ValueError):
        ViconEmulator(SUBJECTS, dropout_p=1.0)
    with pytest.raises(ValueError):
        ViconEmulator(SUBJECTS, noise_m=-1.0)


def test_udp_shell_feeds_a_real_vicon_udp_source() -> None:
    emu = ViconEmulator(SUBJECTS, rate_hz=200)
    stop = threading.Event()
    with ViconUdpSource("127.0.0.1", 0, names=SUBJECTS) as src:
        t = threading.Thread(target=emulate_udp, args=(emu, lambda: TRUTH, src.address),
                             kwargs={"stop": stop, "duration_s": 10.0}, daemon=True)
        t.start()
        try:
            deadline = time.monotonic() + 5.0
            got: MocapFrame | None = None
            while time.monotonic() < deadline and got is None:
                got = src.read(0.2)
        finally:
            stop.set()
            t.join(5.0)
    assert not t.is_alive()
    assert got is not None
    poses = {b.name: b.pose for b in got.bodies}
    assert poses["create2"] == Pose2D(1.0, 0.0, pytest.approx(1.0))


def test_send_frames_logs_send_errors_instead_of_raising() -> None:
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        assert send_frames(s, ("127.0.0.1", 9), [b"x" * 70000]) == 0  # > max UDP payload


def test_true_pose_cache_keeps_latest_decoded_truth() -> None:
    cfg = parse_config({"name": "emu", "robots": [{"id": 1, "start": {"x": 0, "y": 0}},
                                                  {"id": 2, "start": {"x": 1, "y": 0},
                                                   "mocap_name": "blue"}]})
    cache = TruePoseCache(cfg)
    rec = TruePose(2, 5, 0.05, 1.0, 2.0, 0.5, 0.0, 0.0)
    cache.on_sample(cache.keys.truth(2), encode(rec))
    cache.on_sample(cache.keys.truth(2), b"garbage")
    assert cache.poses() == {"blue": Pose2D(1.0, 2.0, 0.5)}
    assert cache.rejects.total == 1
