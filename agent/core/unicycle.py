"""Unicycle kinematics (IV.17) and wheel speeds of a differential drive (Section IV-E).

The map from τ to (v, ω) (IV.18–IV.20, the sign of IV.20 corrected: v = +k_p cos(e_θ)‖τ‖, e_θ
wrapped into (−π, π]; docs/maths.md §5, docs/decisions.md) is part of the compiled tick
(agent.core.kernels.tick_terms); its numpy form is tests/reference_law.unicycle_command.

Units: [m, m/s, rad, rad/s]. Wheel speeds are in m/s; millimetres live only in bridge/.
"""

from __future__ import annotations

import math


def wrap_angle(a: float) -> float:
    """Wrap an angle into (−π, π] [rad].

    >>> wrap_angle(math.pi)
    3.141592653589793
    >>> wrap_angle(-math.pi)
    3.141592653589793
    >>> round(wrap_angle(3 * math.pi / 2), 12)
    -1.570796326795
    """
    w = math.atan2(math.sin(a), math.cos(a))
    return math.pi if w == -math.pi else w


def wheel_speeds(v: float, omega: float, wheel_base: float) -> tuple[float, float]:
    """(v, ω) → (right, left) wheel speeds [m/s] of a differential drive (Create: right first)."""
    half = 0.5 * wheel_base * omega
    return v + half, v - half


def body_twist(v_right: float, v_left: float, wheel_base: float) -> tuple[float, float]:
    """(right, left) wheel speeds [m/s] → (v [m/s], ω [rad/s])."""
    return 0.5 * (v_right + v_left), (v_right - v_left) / wheel_base


def limit_wheel_speeds(
    v: float, omega: float, wheel_base: float, wheel_speed_max: float
) -> tuple[float, float]:
    """Scale (v, ω) so neither wheel exceeds wheel_speed_max [m/s], keeping the curvature.

    Clamping each wheel separately (as the Create firmware does at ±500 mm/s) would bend the
    path; scaling both keeps the commanded turning radius. The bridge applies this before the
    Create ever sees a command, so its own clamp never engages.
    """
    right, left = wheel_speeds(v, omega, wheel_base)
    peak = max(abs(right), abs(left))
    if peak <= wheel_speed_max:
        return v, omega
    s = wheel_speed_max / peak
    return v * s, omega * s


def integrate_unicycle(
    x: float, y: float, theta: float, v: float, omega: float, dt: float
) -> tuple[float, float, float]:
    """Exact IV.17 flow for constant (v, ω) over dt; θ is returned wrapped to (−π, π]."""
    if abs(omega) < 1e-9:
        c, s = math.cos(theta), math.sin(theta)
        return x + v * dt * c, y + v * dt * s, wrap_angle(theta + omega * dt)
    theta1 = theta + omega * dt
    rad = v / omega
    return (
        x + rad * (math.sin(theta1) - math.sin(theta)),
        y - rad * (math.cos(theta1) - math.cos(theta)),
        wrap_angle(theta1),
    )
