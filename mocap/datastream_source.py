"""DataStreamSource: an optional PoseSource over the Vicon DataStream SDK (`motioncapture` wheel).

Source: docs/vicon.md#datastream-sdk. IMRCLab's `motioncapture` (PyPI, binary wheel with the
Vicon SDK) is used only if importable; it is deliberately not a dependency of fiedler. Its API:
`motioncapture.connect("vicon", {"hostname": host})`, `.waitForNextFrame()`, `.rigidBodies`
→ {name: RigidBody(name, position [m], rotation Quaternion with .w .x .y .z)}. Occluded bodies
are left out of rigidBodies (libmotioncapture vicon.cpp), so they come out occluded here.

Pitfall (checked, same section): `connect` retries forever when no server answers. Both the
connect and the blocking waitForNextFrame therefore run in daemon threads: connect is bounded
by `connect_timeout_s` (a stuck connect thread is abandoned, it cannot be cancelled), and read
only waits on a queue. The wheel exposes no latency: t_capture is the receive time.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Iterable
from types import ModuleType
from typing import Any

from fiedler.agent.core.state import Pose2D
from fiedler.agent.interfaces import BodySample, MocapFrame
from fiedler.mocap.errors import MocapConnectError

log = logging.getLogger(__name__)


def _import_motioncapture() -> ModuleType:
    try:
        import motioncapture  # type: ignore[import-not-found]
    except ImportError:
        raise MocapConnectError(
            "the 'datastream' source needs the optional 'motioncapture' wheel "
            "(pip install motioncapture); it is not installed") from None
    return motioncapture  # type: ignore[no-any-return]


def yaw_from_quaternion(w: float, x: float, y: float, z: float) -> float:
    """Heading [rad] of the body x-axis: atan2 of R[1,0] = 2(xy + wz), R[0,0] = 1 − 2(y² + z²)."""
    return math.atan2(2.0 * (x * y + w * z), 1.0 - 2.0 * (y * y + z * z))


class DataStreamSource:
    """PoseSource over the DataStream SDK. Raises MocapConnectError if it cannot connect."""

    def __init__(self, hostname: str, names: Iterable[str] | None = None, *,
                 connect_timeout_s: float = 5.0, module: ModuleType | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        mc = module if module is not None else _import_motioncapture()
        self._names = tuple(names) if names is not None else ()
        self._clock = clock
        self._frames: queue.Queue[MocapFrame] = queue.Queue(maxsize=1)
        self._stop = threading.Event()
        self.counters: dict[str, int] = {"frames": 0, "superseded": 0, "errors": 0}
        result: dict[str, Any] = {}

        def connect() -> None:
            try:
                result["mc"] = mc.connect("vicon", {"hostname": hostname})
            except Exception as err:  # any failure of the C++ extension is reported, not lost
                result["error"] = err

        t = threading.Thread(target=connect, name="vicon-datastream-connect", daemon=True)
        t.start()
        t.join(connect_timeout_s)
        if "mc" not in result:
            why = f": {result['error']}" if "error" in result else ""
            raise MocapConnectError(
                f"no Vicon DataStream server answered at {hostname}:801 within "
                f"{connect_timeout_s:g} s{why} (is Tracker/Nexus running and reachable?)")
        self._mc = result["mc"]
        self._reader = threading.Thread(target=self._run, name="vicon-datastream-read",
                                        daemon=True)
        self._reader.start()

    def _run(self) -> None:
        n = 0
        while not self._stop.is_set():
            try:
                self._mc.waitForNextFrame()
                bodies_raw = dict(self._mc.rigidBodies)
            except Exception as err:  # a dropped connection: count, log, keep the thread alive
                self.counters["errors"] += 1
                log.warning("vicon datastream: %s", err)
                self._stop.wait(0.1)
                continue
            n += 1
            frame = self._to_frame(n, self._clock(), bodies_raw)
            try:
                self._frames.put_nowait(frame)
            except queue.Full:
                # keep only the newest frame: a slow reader must not work through old poses
                try:
                    self._frames.get_nowait()
                    self.counters["superseded"] += 1
                except queue.Empty:
                    pass
                self._frames.put_nowait(frame)

    def _to_frame(self, n: int, t: float, raw: dict[str, Any]) -> MocapFrame:
        bodies: list[BodySample] = []
        for name, rb in raw.items():
            p, q = rb.position, rb.rotation
            pose = Pose2D(float(p[0]), float(p[1]),
                          yaw_from_quaternion(float(q.w), float(q.x), float(q.y), float(q.z)))
            bodies.append(BodySample(str(name), pose if pose.is_finite() else None))
        bodies.extend(BodySample(nm, None) for nm in self._names if nm not in raw)
        return MocapFrame(n, t, tuple(bodies), None)

    def read(self, timeout: float) -> MocapFrame | None:
        try:
            frame = self._frames.get(timeout=max(timeout, 0.0))
        except queue.Empty:
            return None
        self.counters["frames"] += 1
        return frame

    def close(self) -> None:
        """Stop the reader thread (it ends after its current waitForNextFrame). Idempotent."""
        self._stop.set()
