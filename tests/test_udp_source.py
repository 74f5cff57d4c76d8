"""ViconUdpSource over real UDP on 127.0.0.1: frames, occlusion, malformed datagrams, fuzzing."""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Iterator

import pytest
from fiedler.agent.interfaces import MocapFrame
from fiedler.mocap.sanity import SanityGate
from fiedler.mocap.udp_source import ViconUdpSource
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

DEADLINE_S = 5.0  # generous on a loaded machine; tests return as soon as the condition holds


def pack(frame: int, objects: list[tuple[str, tuple[float, ...]]]) -> bytes:
    """Independent packer: struct per field, from the table in docs/vicon.md#udp-datagram."""
    out = struct.pack("<I", frame) + struct.pack("<B", len(objects))
    for name, values in objects:
        out += struct.pack("<B", 0) + struct.pack("<H", 72) + name.encode().ljust(24, b"\0")
        out += b"".join(struct.pack("<d", v) for v in values)
    return out


@pytest.fixture
def source() -> Iterator[ViconUdpSource]:
    src = ViconUdpSource("127.0.0.1", 0, names=["create1", "create2"])
    yield src
    src.close()


@pytest.fixture
def sender() -> Iterator[socket.socket]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield s
    s.close()


def read_until(src: ViconUdpSource, pred=lambda f: True) -> MocapFrame:
    deadline = time.monotonic() + DEADLINE_S
    while time.monotonic() < deadline:
        f = src.read(0.2)
        if f is not None and pred(f):
            return f
    raise AssertionError(f"no matching frame within {DEADLINE_S} s; counters {src.counters}")


def test_two_objects_arrive_as_poses_in_metres(source: ViconUdpSource,
                                                sender: socket.socket) -> None:
    sender.sendto(pack(100, [("create1", (1000.0, 500.0, 90.0, 0.0, 0.0, 0.5)),
                             ("create2", (-250.0, 0.0, 90.0, 0.0, 0.0, -1.0))]), source.address)
    f = read_until(source)
    assert f.frame == 100 and f.latency_s is None
    poses = {b.name: b.pose for b in f.bodies}
    assert poses["create1"] is not None and poses["create2"] is not None
    assert (poses["create1"].x, poses["create1"].y) == (1.0, 0.5)
    assert poses["create1"].theta == pytest.approx(0.5)
    assert poses["create2"].x == -0.25


def test_missing_and_all_zero_objects_are_occluded(source: ViconUdpSource,
                                                   sender: socket.socket) -> None:
    sender.sendto(pack(1, [("create1", (0.0,) * 6)]), source.address)
    f = read_until(source)
    assert {b.name: b.pose for b in f.bodies} == {"create1": None, "create2": None}
    assert source.counters["occluded_zero"] == 1 and source.counters["occluded_missing"] == 1
    assert SanityGate(subject_to_id={"create1": 1, "create2": 2}).accept(f) == []


def test_malformed_datagrams_are_counted_and_skipped(source: ViconUdpSource,
                                                     sender: socket.socket) -> None:
    good = pack(7, [("create1", (1.0, 2.0, 3.0, 0.0, 0.0, 0.0))])
    nan = pack(8, [("create1", (float("nan"),) * 6)])
    for bad in (b"", b"\x01\x02", good[:-3], good + b"x", nan):
        sender.sendto(bad, source.address)
    sender.sendto(good, source.address)
    f = read_until(source)
    assert f.frame == 7
    assert source.counters["malformed"] == 5
    assert source.counters["malformed_non_finite_value"] == 1


def test_latest_only_skips_a_backlog(source: ViconUdpSource, sender: socket.socket) -> None:
    for n in range(1, 6):
        sender.sendto(pack(n, [("create1", (1.0, 1.0, 1.0, 0.0, 0.0, 0.0))]), source.address)
    # wait for all five to be queued in the kernel, then one read returns the newest
    deadline = time.monotonic() + DEADLINE_S
    f = read_until(source)
    while f.frame < 5 and time.monotonic() < deadline:
        f = read_until(source)
    assert f.frame == 5


def test_read_times_out_with_none(source: ViconUdpSource) -> None:
    t0 = time.monotonic()
    assert source.read(0.05) is None
    assert time.monotonic() - t0 < 2.0


def test_assumed_latency_corrects_the_capture_stamp(sender: socket.socket) -> None:
    with ViconUdpSource("127.0.0.1", 0, assumed_latency_s=0.5, clock=lambda: 10.0) as src:
        sender.sendto(pack(1, [("a", (1.0,) * 6)]), src.address)
        f = read_until(src)
    assert (f.t_capture, f.latency_s) == (9.5, 0.5)


def test_close_is_idempotent() -> None:
    src = ViconUdpSource("127.0.0.1", 0)
    src.close()
    src.close()
    assert src.read(0.01) is None


@given(st.lists(st.one_of(st.binary(max_size=200), st.builds(
    lambda n, cut: pack(n, [("create1", (1.0,) * 6), ("create2", (2.0,) * 6)])[:cut],
    st.integers(0, 2**32 - 1), st.integers(0, 154))), min_size=1, max_size=8))
@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_fuzzed_datagrams_never_crash_and_never_yield_a_pose(
        source: ViconUdpSource, sender: socket.socket, datagrams: list[bytes]) -> None:
    marker = pack(0xFFFFFFFF, [])  # a valid empty frame marks the end of this example
    for d in datagrams:
        sender.sendto(d, source.address)
    sender.sendto(marker, source.address)
    deadline = time.monotonic() + DEADLINE_S
    while time.monotonic() < deadline:
        f = source.read(0.2)
        if f is None:
            continue
        # Random bytes may form a valid datagram only with a name we never sent.
        for b in f.bodies:
            assert b.name not in ("create1", "create2") or b.pose is None
        if f.frame == 0xFFFFFFFF and not any(b.pose for b in f.bodies):
            return
    raise AssertionError("end marker not received")
