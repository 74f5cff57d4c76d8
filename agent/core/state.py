"""Plain value types shared by every part of fiedler, in SI units.

Pose2D is [m, m, rad; world frame], theta measured counter-clockwise from +x.
Twist2D is (v [m/s], omega [rad/s]) in the robot's body frame (IV.17).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Pose2D:
    """A planar pose [m, m, rad; world frame]."""

    x: float
    y: float
    theta: float

    def is_finite(self) -> bool:
        return math.isfinite(self.x) and math.isfinite(self.y) and math.isfinite(self.theta)


@dataclass(frozen=True, slots=True)
class Twist2D:
    """A unicycle command: forward speed v [m/s] and turn rate omega [rad/s] (IV.17)."""

    v: float
    omega: float

    def is_finite(self) -> bool:
        return math.isfinite(self.v) and math.isfinite(self.omega)


STOP = Twist2D(0.0, 0.0)
