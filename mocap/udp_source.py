"""ViconUdpSource: a PoseSource reading Vicon Tracker's UDP Object Stream from a real socket.

Format: mocap/vicon_datagram.py (docs/vicon.md#udp-datagram). Tracker sends one datagram per
frame to a configured IP and port (default 51001). This shell only receives, parses and counts;
the planar pose conversion is vicon_datagram.item_pose2d and plausibility is mocap/sanity.py.

Occlusion in the UDP stream is **unverified** (docs/vicon.md#udp-datagram: left out, zeros, or
last value). This source treats two things as occluded, i.e. BodySample(name, pose=None):

1. an expected subject (`names`) missing from the datagram;
2. an object whose translation AND rotation are all exactly 0.0. The DataStream SDK, which shares
   Tracker's engine, reports occluded segments as translation [0,0,0]
   (docs/vicon.md#datastream-sdk); a real measurement of a tracked body is never bit-for-bit
   zero in all six doubles (calibration noise alone sets the low bits), so exact zeros are a
   sentinel, not a pose. Publishing them would teleport a robot to the world origin.

The third possibility (Tracker repeats the last value) cannot be told from a still robot; the
count of bit-identical consecutive repeats is kept in `counters["identical_repeats"]` so a
hardware session can find out. Tracker's UDP stream carries no timestamp or latency: t_capture is
the receive time on `clock` minus `assumed_latency_s` when one is configured.
"""

from __future__ import annotations

import logging
import math
import socket
import time
from collections.abc import Callable, Iterable

from fiedler.agent.interfaces import BodySample, MocapFrame
from fiedler.mocap.errors import DegenerateHeading, MocapParseError
from fiedler.mocap.vicon_datagram import ViconFrame, ViconItem, item_pose2d, parse_datagram

log = logging.getLogger(__name__)

DEFAULT_PORT = 51001
MAX_DRAIN = 1000  # datagrams drained per read at most (10 s of backlog at 100 Hz)
RECV_BYTES = 65535  # largest UDP payload: an oversize datagram is then seen and rejected whole


class ViconUdpSource:
    """PoseSource over Tracker's UDP Object Stream. Malformed datagrams are counted, never raised.

    host/port: local address to bind (port 0 picks a free port, see `address`).
    names: the subject names expected (RobotConfig.subject); missing ones come out occluded.
    assumed_latency_s: a fixed capture-to-receive latency [s] to subtract, if measured.
    latest_only: after each datagram, drain the socket and keep only the newest frame, so a
    slow consumer never works through a backlog of old poses (the skips show as frame gaps).
    """

    def __init__(
        self,
        host: str = "0.0.0.0",
        port: int = DEFAULT_PORT,
        names: Iterable[str] | None = None,
        *,
        assumed_latency_s: float | None = None,
        latest_only: bool = True,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if assumed_latency_s is not None and not (
            math.isfinite(assumed_latency_s) and assumed_latency_s >= 0.0
        ):
            raise ValueError(f"assumed_latency_s must be finite and >= 0, got {assumed_latency_s}")
        self._names = tuple(names) if names is not None else ()
        self._latency = assumed_latency_s
        self._latest_only = latest_only
        self._clock = clock
        self._last_raw: dict[str, ViconItem] = {}
        self.counters: dict[str, int] = {
            "datagrams": 0, "frames": 0, "malformed": 0, "superseded": 0,
            "occluded_missing": 0, "occluded_zero": 0, "degenerate_heading": 0,
            "identical_repeats": 0,
        }
        self._sock: socket.socket | None = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # SO_REUSEADDR: a restarted service can rebind at once, and a capture tool may share.
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._sock.bind((host, port))
        except OSError:
            self._sock.close()
            self._sock = None
            raise

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        if self._sock is None:
            raise RuntimeError("source is closed")
        host, port = self._sock.getsockname()[:2]
        return host, port

    def _count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n

    def _parse(self, data: bytes) -> ViconFrame | None:
        self._count("datagrams")
        try:
            return parse_datagram(data)
        except MocapParseError as err:
            self._count("malformed")
            self._count(f"malformed_{err.reason}")
            log.debug("dropped malformed datagram: %s", err)
            return None

    def _recv(self, timeout: float) -> bytes | None:
        assert self._sock is not None
        # settimeout(0.0) is a non-blocking poll; a positive value bounds the wait.
        self._sock.settimeout(timeout if timeout > 0 else 0.0)
        try:
            data, _addr = self._sock.recvfrom(RECV_BYTES)
        except (TimeoutError, BlockingIOError, InterruptedError):
            return None
        return data

    def read(self, timeout: float) -> MocapFrame | None:
        """The next valid frame, or None when none arrived within timeout [s]."""
        if self._sock is None:
            return None
        deadline = self._clock() + max(timeout, 0.0)
        frame: ViconFrame | None = None
        t_recv = 0.0
        while frame is None:
            remaining = deadline - self._clock()
            data = self._recv(remaining)
            if data is None:
                if remaining <= 0:
                    return None
                continue
            t_recv = self._clock()
            frame = self._parse(data)
        if self._latest_only:
            # bounded, so a flood of datagrams cannot keep read() from returning
            for _ in range(MAX_DRAIN):
                if (data := self._recv(0.0)) is None:
                    break
                newer = self._parse(data)
                if newer is not None:
                    self._count("superseded")
                    frame, t_recv = newer, self._clock()
        return self._to_mocap_frame(frame, t_recv)

    def _to_mocap_frame(self, frame: ViconFrame, t_recv: float) -> MocapFrame:
        self._count("frames")
        bodies: list[BodySample] = []
        present: set[str] = set()
        for item in frame.items:
            present.add(item.name)
            previous = self._last_raw.get(item.name)
            if previous is not None and previous == item and not item.is_all_zero():
                self._count("identical_repeats")
            self._last_raw[item.name] = item
            if item.is_all_zero():
                self._count("occluded_zero")
                bodies.append(BodySample(item.name, None))
                continue
            try:
                pose = item_pose2d(item)
            except DegenerateHeading:
                self._count("degenerate_heading")
                bodies.append(BodySample(item.name, None))
                continue
            bodies.append(BodySample(item.name, pose))
        for name in self._names:
            if name not in present:
                self._count("occluded_missing")
                bodies.append(BodySample(name, None))
        t_capture = t_recv - (self._latency or 0.0)
        return MocapFrame(frame.frame_number, t_capture, tuple(bodies), self._latency)

    def close(self) -> None:
        """Close the socket. Idempotent."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> ViconUdpSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
