"""The seams between the pure core and the hardware edges.

`bridge/` backends implement `DriveBackend`; `mocap/` sources implement `PoseSource`.
Services accept any implementation, so the loopback simulator, the virtual Create and a
real Create on a serial cable are interchangeable behind one interface.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

from fiedler.agent.core.state import Pose2D


@dataclass(frozen=True, slots=True)
class BackendStatus:
    """What a drive backend reports about its robot (published on the status key)."""

    ok: bool  # False: the robot cannot be driven (disconnected, bumped, wheel drop...)
    mode: str = "unknown"  # OI mode: off | passive | safe | full | loopback
    reason: str = ""  # human-readable cause when ok is False
    battery_v: float | None = None
    counters: dict[str, int] = field(default_factory=dict)


class DriveBackend(Protocol):
    """A robot's actuators. Every method returns promptly (no long blocking)."""

    def drive(self, v: float, omega: float) -> None:
        """Apply (v [m/s], omega [rad/s]); the backend applies its own wheel limits."""

    def stop(self) -> None:
        """Command zero wheel speeds now."""

    def poll(self) -> BackendStatus:
        """Housekeeping between commands (read sensors, reconnect); returns current status."""

    def close(self) -> None:
        """Stop and release the robot (Create: Passive/Stop). Idempotent."""


@dataclass(frozen=True, slots=True)
class BodySample:
    """One rigid body in one mocap frame. pose is None when the body is occluded."""

    name: str
    pose: Pose2D | None


@dataclass(frozen=True, slots=True)
class MocapFrame:
    """One motion-capture frame: frame number, capture time [s] and its bodies."""

    frame: int
    t_capture: float  # [s] in the source's clock, already corrected by latency when known
    bodies: tuple[BodySample, ...]
    latency_s: float | None = None


class PoseSource(Protocol):
    """A motion-capture source (VICON UDP, CSV replay, simulated)."""

    def read(self, timeout: float) -> MocapFrame | None:
        """Return the next frame, or None when none arrived within timeout [s]."""

    def close(self) -> None:
        """Release sockets/files. Idempotent."""
