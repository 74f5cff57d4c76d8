"""The numbers of one run, from its MCAP log alone (metrics.json; the summary table reads them).

`compute_metrics(log)` is the whole of it, in named steps: the true λ2 (C1), the closest pair
(C2), the formation errors (C3), the estimator's tracking (C7), the robots without a goal (C5),
per-robot summaries, log health, and the checks and verdict (agent.report.verdict). Times are
seconds of experiment time (t = 0 at frame 0), lengths metres; the C-numbers are docs/maths.md §7.
Every field is described in docs/log_format.md ("Report metrics").
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from fiedler.agent.log.reader import LogData, RobotLog
from fiedler.agent.net.plain_json import json_clean
from fiedler.agent.report import verdict
from fiedler.agent.report.completeness import completeness

GOAL_TOLERANCE_M = 0.05
"""[m] "at the goal" for the time-to-goal metric (docs/maths.md §6 quotes < 5 cm)."""
MOVED_M = 0.01
"""[m] a robot without a goal "has moved" once this far from its start (C5: < 1 cm)."""
MOVING_V = 1e-3
"""[m/s] commanded |v| above which a robot counts as moving (estimator error window)."""
MOVING_OMEGA = 1e-2
"""[rad/s] commanded |ω| above which a robot counts as moving (turning in place)."""
OVERESTIMATE_FLAG_S = 2.0
"""[s] C7: flag a robot whose λ̂ > ᾱ ≥ λ2 lasts longer than this in total."""


def _nan_to_none(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def _first_time(t: np.ndarray, mask: np.ndarray) -> float | None:
    idx = np.flatnonzero(mask)
    return float(t[idx[0]]) if idx.size else None


def _settling_time(t: np.ndarray, err: np.ndarray, tol: float) -> float | None:
    """First time after which err ≤ tol for every later sample; None if the last one is > tol."""
    if not len(t) or not err[-1] <= tol:
        return None
    outside = np.flatnonzero(~(err <= tol))  # NaN counts as outside
    return float(t[0]) if not outside.size else float(t[outside[-1] + 1])


def _durations(t: np.ndarray, fallback: float) -> np.ndarray:
    """Time each sample stands for [s]: the gap to the next one (the last repeats the previous)."""
    if len(t) == 0:
        return np.zeros(0)
    if len(t) == 1:
        return np.array([fallback])
    d = np.diff(t)
    return np.append(d, d[-1])


def release_time(robot: RobotLog) -> float | None:
    """[s] first time the robot's estimator (else its diagnostics) reports released."""
    if len(robot.estimator):
        return _first_time(robot.estimator.t, robot.estimator.released)
    rel = robot.diagnostics.get("released")
    if rel is not None and rel.dtype == bool:
        return _first_time(robot.diagnostics_t, rel)
    return None


def goal_error(robot: RobotLog, goal: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    p = robot.best_pose
    return p.t, np.hypot(p.x - goal[0], p.y - goal[1])


def _motion_window(log: LogData) -> tuple[float, float] | None:
    """[s] first and last time any robot is commanded to move (|v| or |ω| above threshold)."""
    starts, ends = [], []
    for r in log.robots.values():
        c = r.command
        moving = (np.abs(c.v) > MOVING_V) | (np.abs(c.omega) > MOVING_OMEGA)
        idx = np.flatnonzero(moving)
        if idx.size:
            starts.append(c.t[idx[0]])
            ends.append(c.t[idx[-1]])
    return (float(min(starts)), float(max(ends))) if starts else None


def compute_metrics(log: LogData) -> dict[str, Any]:
    """The metrics of one run, from its log only (JSON-safe: None where undefined).

    Keys: experiment, source, fiedler_version, log, truncated, t_end_s, message_count, params,
    lambda2, d_min, formation, release_s, estimator, no_goal_robots, robots, health,
    provenance, completeness, checks, verdict (write_report adds plots and animation). See
    docs/log_format.md ("Report metrics") for every field.
    """
    cfg = log.config
    lam = _lambda2_metrics(log)
    dmin = _d_min_metrics(log)
    releases = {str(rid): release_time(r) for rid, r in log.robots.items()}
    estimator = _estimator_metrics(log, releases)
    complete = completeness(log)
    checks = _checks(log, lam, dmin, estimator, releases, complete)
    return json_clean(
        {
            "experiment": cfg.name,
            "source": log.source,
            "fiedler_version": log.fiedler_version,
            "log": str(log.path),
            "truncated": log.truncated,
            "t_end_s": log.t_end,
            "message_count": log.message_count,
            "params": _params(log),
            "lambda2": lam,
            "d_min": dmin,
            "formation": _formation_metrics(log),
            "release_s": releases,
            "estimator": estimator,
            "no_goal_robots": _no_goal_robots(log, lam["t_first_below_alpha_bar"]),
            "robots": {
                str(rid): _robot_summary(log, rid, releases[str(rid)]) for rid in log.robots
            },
            "health": _health(log),
            "provenance": {k: log.metadata.get(k) for k in PROVENANCE_KEYS},
            "completeness": complete,
            "checks": checks,
            "verdict": _verdict(log, checks, releases, complete),
        }
    )


def _params(log: LogData) -> dict[str, Any]:
    """The configuration numbers the metrics are judged against."""
    cfg = log.config
    ctl = cfg.control
    return {
        "r_m": ctl.r,
        "R_m": ctl.R,
        "rho1_m": ctl.rho1,
        "rho2_m": ctl.rho2,
        "alpha_bar": ctl.alpha_bar,
        "rate_hz": cfg.rate_hz,
        "duration_s": cfg.duration_s,
    }


def _lambda2_metrics(log: LogData) -> dict[str, Any]:
    """C1: the true λ2 (II.4) of the whole fleet: minimum, first, last, first time below ᾱ."""
    fleet = log.fleet
    if not len(fleet) or not np.isfinite(fleet.lambda2).any():
        return {
            "min": None,
            "t_min": None,
            "initial": None,
            "final": None,
            "t_first_below_alpha_bar": None,
        }
    i = int(np.nanargmin(fleet.lambda2))
    finite = np.flatnonzero(np.isfinite(fleet.lambda2))
    return {
        "min": float(fleet.lambda2[i]),
        "t_min": float(fleet.t[i]),
        "initial": float(fleet.lambda2[finite[0]]),
        "final": float(fleet.lambda2[finite[-1]]),
        "t_first_below_alpha_bar": _first_time(
            fleet.t, fleet.lambda2 < log.config.control.alpha_bar
        ),
    }


def _d_min_metrics(log: LogData) -> dict[str, Any]:
    """C2: the smallest pairwise distance, its pair and time, against r and R."""
    fleet, ctl = log.fleet, log.config.control
    dmin: dict[str, Any] = {"min_m": None, "pair": None, "t": None, "r_m": ctl.r, "R_m": ctl.R}
    if len(fleet) and np.isfinite(fleet.d_min).any():
        i = int(np.nanargmin(fleet.d_min))
        pair = fleet.d_min_pair[i]
        dmin.update(
            min_m=float(fleet.d_min[i]),
            pair=[int(pair[0]), int(pair[1])] if pair[0] >= 0 else None,
            t=float(fleet.t[i]),
        )
    return dmin


def _formation_metrics(log: LogData) -> dict[str, Any]:
    """C3: every robot's distance to its goal (final, worst, time to stay within 5 cm)."""
    goals = {r.id: r.goal for r in log.config.robots if r.goal is not None}
    per_robot: dict[str, Any] = {}
    for rid, goal in goals.items():
        robot = log.robots.get(rid)
        if robot is None or not len(robot.best_pose):
            per_robot[str(rid)] = {
                "final_error_m": None,
                "max_error_m": None,
                "time_within_5cm_s": None,
            }
            continue
        t, err = goal_error(robot, goal)
        per_robot[str(rid)] = {
            "final_error_m": _nan_to_none(float(err[-1])),
            "max_error_m": _nan_to_none(float(np.nanmax(err))) if np.isfinite(err).any() else None,
            "time_within_5cm_s": _settling_time(t, err, GOAL_TOLERANCE_M),
        }
    finals = [v["final_error_m"] for v in per_robot.values() if v["final_error_m"] is not None]
    settle = [v["time_within_5cm_s"] for v in per_robot.values()]
    return {
        "per_robot": per_robot,
        "mean_final_error_m": float(np.mean(finals)) if finals else None,
        "max_final_error_m": float(np.max(finals)) if finals else None,
        "time_all_within_5cm_s": max(settle) if settle and None not in settle else None,
        "pose_source": pose_source(log),
    }


def _estimator_metrics(log: LogData, releases: dict[str, float | None]) -> dict[str, Any]:
    """C7: how closely each robot's λ̂2 tracks λ2, and for how long it overestimates past ᾱ."""
    window = _motion_window(log)
    est_robots = {
        str(rid): _robot_estimator(log, robot, releases[str(rid)], window)
        for rid, robot in log.robots.items()
        if len(robot.estimator) and len(log.fleet)
    }
    p95s = [
        v["p95_rel_error_moving"]
        for v in est_robots.values()
        if v["p95_rel_error_moving"] is not None
    ]
    overs = [v["time_overestimate_s"] for v in est_robots.values()]
    return {
        "per_robot": est_robots,
        "motion_window_s": list(window) if window else None,
        "p95_rel_error_moving_max": max(p95s) if p95s else None,
        "p95_rel_error_moving_median": float(np.median(p95s)) if p95s else None,
        "max_time_overestimate_s": max(overs) if overs else None,
        "any_overestimate_flag": any(v["overestimate_flag"] for v in est_robots.values()),
    }


def _robot_estimator(
    log: LogData, robot: RobotLog, t_rel: float | None, window: tuple[float, float] | None
) -> dict[str, Any]:
    """One robot's estimator error against the true λ2 (interpolated onto its samples)."""
    est, fleet = robot.estimator, log.fleet
    alpha_bar = log.config.control.alpha_bar
    lam_true = np.interp(est.t, fleet.t, fleet.lambda2)
    abs_err = np.abs(est.lambda2_hat - lam_true)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel_err = np.where(lam_true > 1e-9, abs_err / lam_true, np.nan)
    p95 = None
    if window is not None:
        moving = est.released & (est.t >= window[0]) & (est.t <= window[1]) & np.isfinite(rel_err)
        if moving.any():
            p95 = float(np.percentile(rel_err[moving], 95))
    at_rel: dict[str, Any] = {"abs": None, "rel": None}
    if t_rel is not None:
        # First estimator sample at or after the release (the same sample when it came from
        # the estimator; diagnostics-only releases may sit between samples).
        k = min(int(np.searchsorted(est.t, t_rel)), len(est) - 1)
        at_rel = {
            "abs": _nan_to_none(float(abs_err[k])),
            "rel": _nan_to_none(float(rel_err[k])),
        }
    over = (est.lambda2_hat > alpha_bar) & (lam_true <= alpha_bar)
    t_over = float(np.sum(_durations(est.t, log.config.dt)[over]))
    return {
        "p95_rel_error_moving": p95,
        "abs_error_at_release": at_rel["abs"],
        "rel_error_at_release": at_rel["rel"],
        "max_abs_error": _nan_to_none(float(np.nanmax(abs_err)))
        if np.isfinite(abs_err).any()
        else None,
        "time_overestimate_s": t_over,
        "overestimate_flag": t_over > OVERESTIMATE_FLAG_S,
    }


def _no_goal_robots(log: LogData, t_cross: float | None) -> dict[str, Any]:
    """C5: every logged robot without a goal (the dragged robot of text-experiment 2)."""
    alpha_bar = log.config.control.alpha_bar
    return {
        str(robot_cfg.id): _no_goal_metrics(log.robots[robot_cfg.id], t_cross, alpha_bar)
        for robot_cfg in log.config.robots
        if robot_cfg.goal is None and robot_cfg.id in log.robots
    }


def _checks(
    log: LogData,
    lam: dict[str, Any],
    dmin: dict[str, Any],
    estimator: dict[str, Any],
    releases: dict[str, float | None],
    complete: dict[str, Any],
) -> dict[str, Any]:
    """The pass/fail checks (docs/maths.md §7); None where the log cannot tell."""
    return {
        "lambda2_positive": verdict.lambda2_ok(lam["min"]),
        "no_collision": None if dmin["min_m"] is None else dmin["min_m"] > log.config.control.r,
        "released": verdict.released_check(log, releases),
        "log_complete": complete["complete"],
        "estimator_overestimate_within_2s": None
        if not estimator["per_robot"]
        else not estimator["any_overestimate_flag"],
        "truncated": log.truncated,
    }


def _verdict(
    log: LogData, checks: dict[str, Any], releases: dict[str, float | None],
    complete: dict[str, Any],
) -> dict[str, Any]:
    """What the run exits with (agent.report.verdict): clean, and which checks failed."""
    failed = verdict.failed_checks(checks)
    return {
        "clean": not failed,
        "failed": failed,
        "never_released": verdict.never_released(log, releases),
        "reasons": verdict.failure_reasons(log, checks, complete),
        "release_expected": verdict.release_expected(log),
        "lambda2_min_threshold": verdict.LAMBDA2_MIN,
    }


PROVENANCE_KEYS = (
    "start_time_utc",
    "t0_time_utc",
    "end_time_utc",
    "host",
    "fiedler_version",
    "git_revision",
    "git_dirty",
    "python_version",
)
"""Metadata keys of the log (agent.log.layout.provenance) the report repeats; None if absent."""


def _robot_summary(log: LogData, rid: int, t_release: float | None) -> dict[str, Any]:
    """Per robot: the row of the summary table and its command use against the limits."""
    lim = log.config.limits
    robot = log.robots[rid]
    p = robot.best_pose
    goal = log.config.robot(rid).goal if rid in log.config.robot_ids else None
    est, cmd = robot.estimator, robot.command
    finite_v = np.abs(cmd.v[np.isfinite(cmd.v)])
    finite_w = np.abs(cmd.omega[np.isfinite(cmd.omega)])
    dur = _durations(cmd.t, log.config.dt)
    return {
        "released_at_s": t_release,
        "final_lambda2_hat": _nan_to_none(float(est.lambda2_hat[-1])) if len(est) else None,
        "goal_error_m": _nan_to_none(float(np.hypot(p.x[-1] - goal[0], p.y[-1] - goal[1])))
        if goal is not None and len(p)
        else None,
        "path_length_m": float(np.nansum(np.hypot(np.diff(p.x), np.diff(p.y)))) if len(p) else None,
        "v_abs_max_mps": float(finite_v.max()) if finite_v.size else None,
        "omega_abs_max_radps": float(finite_w.max()) if finite_w.size else None,
        # Time spent at the saturation limit (IV.20): ≥ 99.9 % of v_max / ω_max.
        "time_at_v_limit_s": float(np.sum(dur[np.abs(cmd.v) >= 0.999 * lim.v_max])),
        "time_at_omega_limit_s": float(np.sum(dur[np.abs(cmd.omega) >= 0.999 * lim.omega_max])),
        "v_max_mps": lim.v_max,
        "omega_max_radps": lim.omega_max,
    }


def _health(log: LogData) -> dict[str, Any]:
    """The agents' latency from their status records: the largest age of the peer messages
    they used [frames] and the largest tick compute time [ms] (None without status records).
    How many records the log holds is `completeness` (agent.report.completeness), the one count
    the summary, the page, health.png and the check share."""
    ages: list[float] = []
    ticks: list[float] = []
    for st in log.statuses:
        if not st.process.startswith("agent"):
            continue
        age = st.fields.get("msg_age_frames")
        if isinstance(age, (int, float)) and not isinstance(age, bool):
            ages.append(float(age))
        counters = st.fields.get("counters")
        tick = counters.get("tick_ms_max") if isinstance(counters, dict) else None
        if isinstance(tick, (int, float)) and not isinstance(tick, bool):
            ticks.append(float(tick))
    return {
        "status_records": len(log.statuses),
        "msg_age_frames_max": max(ages) if ages else None,
        "tick_ms_max": max(ticks) if ticks else None,
    }


def pose_source(log: LogData) -> str:
    return "true_pose" if any(len(r.true_pose) for r in log.robots.values()) else "pose"


def displacement(robot: RobotLog) -> tuple[np.ndarray, np.ndarray]:
    p = robot.best_pose
    if not len(p):
        return p.t, np.zeros(0)
    return p.t, np.hypot(p.x - p.x[0], p.y - p.y[0])


def _no_goal_metrics(robot: RobotLog, t_cross: float | None, alpha_bar: float) -> dict[str, Any]:
    t, disp = displacement(robot)
    p = robot.best_pose
    out: dict[str, Any] = {
        "t_lambda2_below_alpha_bar": t_cross,
        "t_estimate_below_alpha_bar": _first_time(
            robot.estimator.t, robot.estimator.lambda2_hat < alpha_bar
        )
        if len(robot.estimator)
        else None,
        "displacement_before_m": None,
        "t_first_moves_s": None,
        "reaction_lag_s": None,
        "final_displacement_m": None,
        "path_length_m": None,
        "start_position": None,
        "final_position": None,
    }
    if not len(t):
        return out
    before = t < t_cross if t_cross is not None else np.ones_like(t, dtype=bool)
    t_moves = _first_time(t, disp > MOVED_M)
    out.update(
        displacement_before_m=float(np.nanmax(disp[before])) if before.any() else 0.0,
        t_first_moves_s=t_moves,
        reaction_lag_s=t_moves - t_cross if t_moves is not None and t_cross is not None else None,
        final_displacement_m=float(disp[-1]),
        path_length_m=float(np.nansum(np.hypot(np.diff(p.x), np.diff(p.y)))),
        start_position=[float(p.x[0]), float(p.y[0])],
        final_position=[float(p.x[-1]), float(p.y[-1])],
    )
    return out
