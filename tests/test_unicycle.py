"""Unicycle mapping IV.17–IV.20 (corrected sign, wrapped e_θ), wheel limits, exact integration.

The (τ, θ) → (v, ω) map is checked on its numpy reference (tests/reference_law.py), which the
compiled tick equals (tests/test_kernels.py); the kinematics are agent.core.unicycle's."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fiedler.agent.core.unicycle import (
    body_twist,
    integrate_unicycle,
    limit_wheel_speeds,
    wheel_speeds,
    wrap_angle,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.reference_law import unicycle_command

LIMITS = {"k_p": 1.0, "K_theta": 5.0, "v_max": 0.3, "omega_max": 3.0}  # decisions.md
DT = 0.01


@settings(derandomize=True, max_examples=300)
@given(st.floats(min_value=-1e4, max_value=1e4, allow_nan=False))
def test_wrap_angle_lands_in_half_open_interval_and_keeps_the_direction(a):
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi
    assert math.cos(w) == pytest.approx(math.cos(a), abs=1e-9)
    assert math.sin(w) == pytest.approx(math.sin(a), abs=1e-9)


def test_wrap_angle_at_the_seam():
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(-math.pi) == math.pi  # (−π, π]: −π maps to +π
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    assert wrap_angle(0.0) == 0.0
    assert wrap_angle(2 * math.pi - 0.1) == pytest.approx(-0.1)


def drive_to_goal(start, goal, *, v_sign=1.0, t_end=15.0):
    """One robot, τ = −(x − x_d) (k_f = 1), IV.18–IV.20 and exact IV.17 flow."""
    x, y, th = start
    turned = 0.0
    path = [(x, y)]
    t_hit = None
    for n in range(int(round(t_end / DT))):
        tx, ty = goal[0] - x, goal[1] - y
        v, w, _ = unicycle_command(tx, ty, th, v_sign=v_sign, **LIMITS)
        x, y, th = integrate_unicycle(x, y, th, v, w, DT)
        turned += abs(w) * DT
        path.append((x, y))
        if t_hit is None and math.hypot(goal[0] - x, goal[1] - y) < 0.05:
            t_hit = (n + 1) * DT
    return np.array(path), turned, t_hit


def test_corrected_iv20_sign_drives_a_robot_to_its_goal():
    path, _, t_hit = drive_to_goal((0.0, 0.0, 0.4), (1.0, 0.0))
    final = np.hypot(*(path[-1] - (1.0, 0.0)))
    assert final < 0.01
    assert t_hit is not None and t_hit < 6.0
    # the distance to the goal never grows by more than a hair (it drives forward along τ)
    dist = np.hypot(*(path - (1.0, 0.0)).T)
    assert np.all(np.diff(dist) < 1e-3)


def test_printed_iv20_sign_drives_the_robot_away_from_its_goal():
    # paper's v = −k_p cos(e_θ)‖τ‖: the robot faces its goal and reverses away from it
    path, _, t_hit = drive_to_goal((0.0, 0.0, 0.4), (1.0, 0.0), v_sign=-1.0)
    assert t_hit is None
    assert np.hypot(*(path[-1] - (1.0, 0.0))) > 3.0  # docs/maths.md §5: ends ≈ 5.5 m away


def test_goal_behind_the_seam_converges_with_little_turning():
    # θ0 = 3.1 and θ_d ≈ −3.09: only 0.10 rad apart, but 6.19 rad apart unwrapped
    goal = (math.cos(-3.09), math.sin(-3.09))
    _, turned, t_hit = drive_to_goal((0.0, 0.0, 3.1), goal)
    assert turned < 0.3
    assert t_hit is not None and t_hit < 5.0
    # odometry-style heading with extra turns gives the same commands (e_θ is wrapped)
    for extra in (2 * math.pi, 4 * math.pi, -6 * math.pi):
        a = unicycle_command(goal[0], goal[1], 3.1, **LIMITS)
        b = unicycle_command(goal[0], goal[1], 3.1 + extra, **LIMITS)
        assert b == pytest.approx(a, abs=1e-9)


@settings(derandomize=True, max_examples=200)
@given(st.floats(-5, 5), st.floats(-5, 5), st.floats(-math.pi, math.pi))
def test_command_is_saturated_and_moves_along_tau(tx, ty, th):
    v, w, e = unicycle_command(tx, ty, th, **LIMITS)
    assert abs(v) <= 0.3 + 1e-15 and abs(w) <= 3.0 + 1e-15
    if math.hypot(tx, ty) > 1e-6:
        # velocity component along τ is ≥ 0: V̇ = −k_p cos²(e)‖τ‖² ≤ 0 with the corrected sign
        assert v * (math.cos(th) * tx + math.sin(th) * ty) >= -1e-12
        assert -math.pi < e <= math.pi
        assert w == pytest.approx(max(-3.0, min(3.0, -5.0 * e)))


def test_zero_or_nan_tau_holds_still():
    assert unicycle_command(0.0, 0.0, 1.0, **LIMITS) == (0.0, 0.0, 0.0)
    assert unicycle_command(float("nan"), 1.0, 1.0, **LIMITS) == (0.0, 0.0, 0.0)


@settings(derandomize=True, max_examples=200)
@given(st.floats(-1.0, 1.0), st.floats(-6.0, 6.0))
def test_limit_wheel_speeds_keeps_curvature_and_respects_the_wheel_limit(v, w):
    base, vmax = 0.258, 0.5
    v2, w2 = limit_wheel_speeds(v, w, base, vmax)
    right, left = wheel_speeds(v2, w2, base)
    assert max(abs(right), abs(left)) <= vmax + 1e-12
    # the same direction and curvature: (v2, w2) = s (v, w) with 0 < s ≤ 1
    assert v2 * w - w2 * v == pytest.approx(0.0, abs=1e-12)
    assert v2 * v >= 0.0 and w2 * w >= 0.0
    assert abs(v2) <= abs(v) + 1e-15 and abs(w2) <= abs(w) + 1e-15
    r0, l0 = wheel_speeds(v, w, base)
    if max(abs(r0), abs(l0)) <= vmax:
        assert (v2, w2) == (v, w)  # untouched when already feasible
    else:
        assert max(abs(right), abs(left)) == pytest.approx(vmax)  # scaled to the limit


def test_wheel_speed_round_trip():
    r, l = wheel_speeds(0.2, 1.0, 0.258)
    assert (r, l) == pytest.approx((0.2 + 0.129, 0.2 - 0.129))
    assert body_twist(r, l, 0.258) == pytest.approx((0.2, 1.0))


def test_integrate_unicycle_is_exact_for_straight_motion():
    x, y, th = integrate_unicycle(1.0, 2.0, math.pi / 3, 0.3, 0.0, 2.0)
    assert (x, y) == pytest.approx((1.0 + 0.6 * 0.5, 2.0 + 0.6 * math.sqrt(3) / 2), abs=1e-15)
    assert th == pytest.approx(math.pi / 3)


def test_integrate_unicycle_is_exact_for_arc_motion():
    # v = 0.3, ω = 1 for π seconds: a half circle of radius 0.3, ending 0.6 m to the left
    x, y, th = integrate_unicycle(0.0, 0.0, 0.0, 0.3, 1.0, math.pi)
    assert (x, y) == pytest.approx((0.0, 0.6), abs=1e-12)
    assert th == pytest.approx(math.pi)
    # one big step equals many small steps (exact flow, no discretization error)
    state = (0.5, -0.2, 2.0)
    for _ in range(1000):
        state = integrate_unicycle(*state, 0.25, -0.8, 0.003)
    big = integrate_unicycle(0.5, -0.2, 2.0, 0.25, -0.8, 3.0)
    assert state[:2] == pytest.approx(big[:2], abs=1e-12)
    assert wrap_angle(state[2] - big[2]) == pytest.approx(0.0, abs=1e-12)


def test_integrate_unicycle_returns_wrapped_heading():
    _, _, th = integrate_unicycle(0.0, 0.0, 3.0, 0.0, 1.0, 1.0)
    assert th == pytest.approx(4.0 - 2 * math.pi)
