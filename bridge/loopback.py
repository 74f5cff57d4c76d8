"""Loopback backend: a simulated iRobot Create behind the `DriveBackend` port.

The robot is a unicycle (IV.17) integrated exactly (`core.unicycle.integrate_unicycle`) in
fixed steps of 1/integration_hz (≥ 100 Hz) on the real clock, or one step of dt per mocap
frame in lockstep (`step`). Every command first goes through
`core.unicycle.limit_wheel_speeds` on the model's wheel base (±wheel_speed_max, 0.5 m/s on a
Create), then an optional dead zone (a wheel commanded below dead_zone_m_s does not turn) and
an optional actuation delay (the wheels follow the command actuation_delay_s later).

The true pose is what a simulation publishes on `<ns>/sim/truth/<id>`; agents never read it.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable

from fiedler.agent.core.state import Pose2D
from fiedler.agent.core.unicycle import (
    body_twist,
    integrate_unicycle,
    limit_wheel_speeds,
    wheel_speeds,
)
from fiedler.agent.interfaces import BackendStatus


class LoopbackCreate:
    """A simulated Create. Not thread-safe: driven by the bridge thread only."""

    def __init__(
        self,
        start: Pose2D,
        *,
        wheel_base: float,
        wheel_speed_max: float = 0.5,
        integration_hz: float = 200.0,
        actuation_delay_s: float = 0.0,
        dead_zone_m_s: float = 0.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if integration_hz < 100.0:
            raise ValueError(f"integration_hz must be >= 100 Hz, got {integration_hz}")
        self.x, self.y, self.theta = start.x, start.y, start.theta
        self.wheel_base = wheel_base
        self.wheel_speed_max = wheel_speed_max
        self.h = 1.0 / integration_hz  # [s] integration step
        self.delay = actuation_delay_s
        self.dead_zone = dead_zone_m_s
        self.clock = clock
        self.t_sim = 0.0  # [s] simulated time integrated so far
        self.steps = 0
        self.applied = (0.0, 0.0)  # (v, ω) the wheels do now
        self._pending: deque[tuple[float, tuple[float, float]]] = deque()
        self._last = clock()
        self._acc = 0.0
        self._closed = False
        self.counters = {"commands": 0, "stops": 0, "limited": 0}

    # -- DriveBackend -------------------------------------------------------------------------
    def drive(self, v: float, omega: float) -> None:
        self.counters["commands"] += 1
        self._schedule(self.shape(v, omega))

    def stop(self) -> None:
        self.counters["stops"] += 1
        self._pending.clear()
        self.applied = (0.0, 0.0)

    def poll(self) -> BackendStatus:
        """Integrate up to now in fixed steps (real-time clock)."""
        now = self.clock()
        self._acc += now - self._last
        self._last = now
        self._acc = min(self._acc, 1.0)  # a stalled process does not teleport the robot
        while self._acc >= self.h:
            self._release(self.t_sim)
            self.advance(self.h)
            self._acc -= self.h
        return BackendStatus(ok=not self._closed, mode="loopback", counters=dict(self.counters))

    def close(self) -> None:
        self.stop()
        self._closed = True

    # -- simulation -------------------------------------------------------------------------
    def shape(self, v: float, omega: float) -> tuple[float, float]:
        """Wheel limit (curvature kept), then the dead zone, as the real robot would."""
        lv, lo = limit_wheel_speeds(v, omega, self.wheel_base, self.wheel_speed_max)
        if (lv, lo) != (v, omega):
            self.counters["limited"] += 1
        if self.dead_zone > 0.0:
            right, left = wheel_speeds(lv, lo, self.wheel_base)
            right = 0.0 if abs(right) < self.dead_zone else right
            left = 0.0 if abs(left) < self.dead_zone else left
            lv, lo = body_twist(right, left, self.wheel_base)
        return lv, lo

    def _schedule(self, cmd: tuple[float, float]) -> None:
        if self.delay <= 0.0:
            self.applied = cmd
        else:
            self._pending.append((self.t_sim + self.delay, cmd))

    def _release(self, t: float) -> None:
        while self._pending and self._pending[0][0] <= t + 1e-12:
            self.applied = self._pending.popleft()[1]

    def advance(self, dt: float) -> None:
        v, om = self.applied
        self.x, self.y, self.theta = integrate_unicycle(self.x, self.y, self.theta, v, om, dt)
        self.t_sim += dt
        self.steps += 1

    def step(self, v: float, omega: float, dt: float) -> None:
        """Lockstep: apply (v, ω) (shaped, after the delay) for exactly one step of dt."""
        self.counters["commands"] += 1
        self._schedule(self.shape(v, omega))
        self._release(self.t_sim)
        self.advance(dt)

    @property
    def pose(self) -> Pose2D:
        return Pose2D(self.x, self.y, self.theta)

    def is_finite(self) -> bool:
        return all(math.isfinite(a) for a in (self.x, self.y, self.theta))
