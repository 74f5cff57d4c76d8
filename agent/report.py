"""Experiment report: PNG plots and metrics.json, computed from the MCAP log alone.

`write_report(log_or_path, out_dir)` reads the log (agent.recording.read_log) unless given a
LogData, writes

    trajectories.png          paths in the arena, start/goal markers, r/R/ρ1/ρ2 circles at the end
    lambda2.png               true λ2 against every robot's estimate, ᾱ and release times
    min_distance.png          minimum pairwise distance against r (and R)
    formation_error.png       ‖x_k − x_kd‖ per robot with a goal (linear and log scale)
    no_goal_robot_<id>.png    for each robot without a goal: displacement from its start and λ2
    metrics.json              the numbers below (see `compute_metrics`)

and returns the metrics dict. Times are seconds of experiment time (t = 0 at frame 0), lengths
metres. What the numbers check is algorithm.md §7 (C1 λ2 > 0, C2 d_min > r, C3 formation errors,
C5 the dragged robot, C7 estimator tracking).
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
from fiedler.agent import verdict
from fiedler.agent.recording import LogData, RobotLog, json_safe, read_log
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

logger = logging.getLogger(__name__)

GOAL_TOLERANCE_M = 0.05
"""[m] "at the goal" for the time-to-goal metric (algorithm.md §6 quotes < 5 cm)."""
MOVED_M = 0.01
"""[m] a robot without a goal "has moved" once this far from its start (C5: < 1 cm)."""
MOVING_V = 1e-3
"""[m/s] commanded |v| above which a robot counts as moving (estimator error window)."""
MOVING_OMEGA = 1e-2
"""[rad/s] commanded |ω| above which a robot counts as moving (turning in place)."""
OVERESTIMATE_FLAG_S = 2.0
"""[s] C7: flag a robot whose λ̂ > ᾱ ≥ λ2 lasts longer than this in total."""

LOG_ERROR_FLOOR_M = 1e-5
"""[m] lower limit of the log-scale formation-error panel."""

_DPI = 110


# --------------------------------------------------------------------------------------------
# metrics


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


def _goal_error(robot: RobotLog, goal: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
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
    lambda2, d_min, formation, release_s, estimator, no_goal_robots, checks. See
    docs/log_format.md ("Report metrics") for every field.
    """
    cfg = log.config
    ctl = cfg.control
    alpha_bar = ctl.alpha_bar
    fleet = log.fleet
    goals = {r.id: r.goal for r in cfg.robots if r.goal is not None}

    # -- true λ2 -------------------------------------------------------------------------
    lam: dict[str, Any] = {
        "min": None,
        "t_min": None,
        "initial": None,
        "final": None,
        "t_first_below_alpha_bar": None,
    }
    if len(fleet) and np.isfinite(fleet.lambda2).any():
        i = int(np.nanargmin(fleet.lambda2))
        finite = np.flatnonzero(np.isfinite(fleet.lambda2))
        lam = {
            "min": float(fleet.lambda2[i]),
            "t_min": float(fleet.t[i]),
            "initial": float(fleet.lambda2[finite[0]]),
            "final": float(fleet.lambda2[finite[-1]]),
            "t_first_below_alpha_bar": _first_time(fleet.t, fleet.lambda2 < alpha_bar),
        }
    t_cross = lam["t_first_below_alpha_bar"]

    # -- minimum pairwise distance -------------------------------------------------------
    dmin: dict[str, Any] = {"min_m": None, "pair": None, "t": None, "r_m": ctl.r, "R_m": ctl.R}
    if len(fleet) and np.isfinite(fleet.d_min).any():
        i = int(np.nanargmin(fleet.d_min))
        pair = fleet.d_min_pair[i]
        dmin.update(
            min_m=float(fleet.d_min[i]),
            pair=[int(pair[0]), int(pair[1])] if pair[0] >= 0 else None,
            t=float(fleet.t[i]),
        )

    # -- formation -----------------------------------------------------------------------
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
        t, err = _goal_error(robot, goal)
        per_robot[str(rid)] = {
            "final_error_m": _nan_to_none(float(err[-1])),
            "max_error_m": _nan_to_none(float(np.nanmax(err))) if np.isfinite(err).any() else None,
            "time_within_5cm_s": _settling_time(t, err, GOAL_TOLERANCE_M),
        }
    finals = [v["final_error_m"] for v in per_robot.values() if v["final_error_m"] is not None]
    settle = [v["time_within_5cm_s"] for v in per_robot.values()]
    formation = {
        "per_robot": per_robot,
        "mean_final_error_m": float(np.mean(finals)) if finals else None,
        "max_final_error_m": float(np.max(finals)) if finals else None,
        "time_all_within_5cm_s": max(settle) if settle and None not in settle else None,
        "pose_source": _pose_source(log),
    }

    # -- release and estimator -----------------------------------------------------------
    releases = {str(rid): release_time(r) for rid, r in log.robots.items()}
    window = _motion_window(log)
    est_robots: dict[str, Any] = {}
    for rid, robot in log.robots.items():
        est = robot.estimator
        if not len(est) or not len(fleet):
            continue
        lam_true = np.interp(est.t, fleet.t, fleet.lambda2)
        abs_err = np.abs(est.lambda2_hat - lam_true)
        with np.errstate(divide="ignore", invalid="ignore"):
            rel_err = np.where(lam_true > 1e-9, abs_err / lam_true, np.nan)
        t_rel = releases[str(rid)]
        p95 = None
        if window is not None:
            moving = (
                est.released & (est.t >= window[0]) & (est.t <= window[1]) & np.isfinite(rel_err)
            )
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
        t_over = float(np.sum(_durations(est.t, cfg.dt)[over]))
        est_robots[str(rid)] = {
            "p95_rel_error_moving": p95,
            "abs_error_at_release": at_rel["abs"],
            "rel_error_at_release": at_rel["rel"],
            "max_abs_error": _nan_to_none(float(np.nanmax(abs_err)))
            if np.isfinite(abs_err).any()
            else None,
            "time_overestimate_s": t_over,
            "overestimate_flag": t_over > OVERESTIMATE_FLAG_S,
        }
    p95s = [
        v["p95_rel_error_moving"]
        for v in est_robots.values()
        if v["p95_rel_error_moving"] is not None
    ]
    overs = [v["time_overestimate_s"] for v in est_robots.values()]
    estimator = {
        "per_robot": est_robots,
        "motion_window_s": list(window) if window else None,
        "p95_rel_error_moving_max": max(p95s) if p95s else None,
        "p95_rel_error_moving_median": float(np.median(p95s)) if p95s else None,
        "max_time_overestimate_s": max(overs) if overs else None,
        "any_overestimate_flag": any(v["overestimate_flag"] for v in est_robots.values()),
    }

    # -- robots without a goal (the dragged robot of text-experiment 2) ------------------
    no_goal: dict[str, Any] = {}
    for robot_cfg in cfg.robots:
        if robot_cfg.goal is not None or robot_cfg.id not in log.robots:
            continue
        robot = log.robots[robot_cfg.id]
        no_goal[str(robot_cfg.id)] = _no_goal_metrics(robot, t_cross, alpha_bar)

    complete = verdict.completeness(log)
    checks = {
        "lambda2_positive": verdict.lambda2_ok(lam["min"]),
        "no_collision": None if dmin["min_m"] is None else dmin["min_m"] > ctl.r,
        "released": verdict.released_check(log, releases),
        "log_complete": complete["complete"],
        "estimator_overestimate_within_2s": None
        if not est_robots
        else not estimator["any_overestimate_flag"],
        "truncated": log.truncated,
    }
    failed = verdict.failed_checks(checks)
    return json_safe(
        {
            "experiment": cfg.name,
            "source": log.source,
            "fiedler_version": log.fiedler_version,
            "log": str(log.path),
            "truncated": log.truncated,
            "t_end_s": log.t_end,
            "message_count": log.message_count,
            "params": {
                "r_m": ctl.r,
                "R_m": ctl.R,
                "rho1_m": ctl.rho1,
                "rho2_m": ctl.rho2,
                "alpha_bar": alpha_bar,
                "rate_hz": cfg.rate_hz,
                "duration_s": cfg.duration_s,
            },
            "lambda2": lam,
            "d_min": dmin,
            "formation": formation,
            "release_s": releases,
            "estimator": estimator,
            "no_goal_robots": no_goal,
            "completeness": complete,
            "checks": checks,
            "verdict": {
                "clean": not failed,
                "failed": failed,
                "never_released": verdict.never_released(log, releases),
                "release_expected": verdict.release_expected(log),
                "lambda2_min_threshold": verdict.LAMBDA2_MIN,
            },
        }
    )


def _pose_source(log: LogData) -> str:
    return "true_pose" if any(len(r.true_pose) for r in log.robots.values()) else "pose"


def _displacement(robot: RobotLog) -> tuple[np.ndarray, np.ndarray]:
    p = robot.best_pose
    if not len(p):
        return p.t, np.zeros(0)
    return p.t, np.hypot(p.x - p.x[0], p.y - p.y[0])


def _no_goal_metrics(robot: RobotLog, t_cross: float | None, alpha_bar: float) -> dict[str, Any]:
    t, disp = _displacement(robot)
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


# --------------------------------------------------------------------------------------------
# plots


def _colors(log: LogData) -> dict[int, Any]:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return {rid: cmap(i % 10) for i, rid in enumerate(sorted(log.robots))}


def _no_data(ax: Axes, what: str) -> None:
    ax.text(0.5, 0.5, f"no {what} in the log", transform=ax.transAxes, ha="center", va="center")


def _mark_truncated(fig: Figure, log: LogData) -> None:
    if log.truncated:
        fig.text(0.99, 0.01, "log truncated", ha="right", va="bottom", color="red", fontsize=9)


def _save(fig: Figure, path: Path, log: LogData) -> str:
    _mark_truncated(fig, log)
    fig.savefig(path, dpi=_DPI)
    return path.name


def _plot_trajectories(log: LogData, path: Path) -> str:
    cfg = log.config
    ctl = cfg.control
    colors = _colors(log)
    fig = Figure(figsize=(8.0, 7.5), layout="constrained")
    ax = fig.add_subplot()
    circle_styles = (
        ("r", ctl.r, "-"),
        ("R", ctl.R, "--"),
        ("ρ1", ctl.rho1, ":"),
        ("ρ2", ctl.rho2, "-."),
    )
    angles = np.linspace(0.0, 2.0 * math.pi, 181)
    any_data = False
    for rid, robot in log.robots.items():
        c = colors[rid]
        p = robot.best_pose
        goal = cfg.robot(rid).goal if rid in cfg.robot_ids else None
        if len(p):
            any_data = True
            ax.plot(p.x, p.y, color=c, lw=1.6, label=f"robot {rid}")
            ax.plot(p.x[0], p.y[0], "o", color=c, ms=7)
            ax.plot(p.x[-1], p.y[-1], "s", color=c, ms=6)
            ax.annotate(
                str(rid), (p.x[0], p.y[0]), textcoords="offset points", xytext=(6, 6), color=c
            )
            for _, radius, ls in circle_styles:
                ax.plot(
                    p.x[-1] + radius * np.cos(angles),
                    p.y[-1] + radius * np.sin(angles),
                    ls=ls,
                    color=c,
                    lw=0.7,
                    alpha=0.45,
                )
        if goal is not None:
            ax.plot(goal[0], goal[1], "*", color=c, ms=13, mec="black", mew=0.6)
    if not any_data:
        _no_data(ax, "poses")
    handles, _ = ax.get_legend_handles_labels()
    handles += [
        Line2D([], [], marker="o", ls="", color="gray", label="start"),
        Line2D([], [], marker="s", ls="", color="gray", label="final"),
        Line2D([], [], marker="*", ls="", color="gray", mec="black", ms=11, label="goal"),
    ]
    handles += [
        Line2D([], [], ls=ls, color="gray", label=f"{name} = {radius:g} m at final")
        for name, radius, ls in circle_styles
    ]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"Trajectories — {cfg.name} ({_pose_source(log).replace('_', ' ')})")
    return _save(fig, path, log)


def _plot_lambda2(log: LogData, path: Path, metrics: dict[str, Any]) -> str:
    alpha_bar = log.config.control.alpha_bar
    colors = _colors(log)
    fig = Figure(figsize=(9.0, 5.0), layout="constrained")
    ax = fig.add_subplot()
    tops = [alpha_bar]
    for rid, robot in log.robots.items():
        est = robot.estimator
        if len(est):
            ax.plot(
                est.t,
                est.lambda2_hat,
                color=colors[rid],
                lw=1.0,
                alpha=0.85,
                label=f"λ̂2 robot {rid}",
            )
            if np.isfinite(est.lambda2_hat).any():
                tops.append(float(np.nanpercentile(est.lambda2_hat, 98)))
    if len(log.fleet):
        ax.plot(log.fleet.t, log.fleet.lambda2, color="black", lw=2.2, label="true λ2")
        if np.isfinite(log.fleet.lambda2).any():
            tops.append(float(np.nanmax(log.fleet.lambda2)))
    else:
        _no_data(ax, "fleet connectivity")
    ax.axhline(alpha_bar, color="red", ls="--", lw=1.2, label=f"ᾱ = {alpha_bar:g}")
    first = True
    for rid, t_rel in metrics["release_s"].items():
        if t_rel is not None:
            ax.axvline(
                t_rel, color=colors[int(rid)], ls=":", lw=1.0, label="release" if first else None
            )
            first = False
    # Estimator transients can be far off; keep the true λ2 and ᾱ readable.
    ax.set_ylim(min(0.0, ax.get_ylim()[0]), 1.15 * max(tops))
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("λ2 [-]")
    ax.set_title("Algebraic connectivity: true λ2 and each robot's estimate λ̂2")
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    return _save(fig, path, log)


def _plot_min_distance(log: LogData, path: Path, metrics: dict[str, Any]) -> str:
    ctl = log.config.control
    fig = Figure(figsize=(9.0, 4.5), layout="constrained")
    ax = fig.add_subplot()
    if len(log.fleet):
        ax.plot(log.fleet.t, log.fleet.d_min, color="black", lw=1.6, label="min pairwise distance")
        d = metrics["d_min"]
        if d["min_m"] is not None:
            pair = f" (robots {d['pair'][0]}–{d['pair'][1]})" if d["pair"] else ""
            ax.plot(d["t"], d["min_m"], "v", color="black")
            ax.annotate(
                f"min {d['min_m']:.3f} m{pair}",
                (d["t"], d["min_m"]),
                textcoords="offset points",
                xytext=(8, -14),
                fontsize=9,
            )
    else:
        _no_data(ax, "fleet connectivity")
    ax.axhline(ctl.r, color="red", lw=1.4, label=f"r = {ctl.r:g} m (collision)")
    ax.axhline(ctl.R, color="orange", ls="--", lw=1.0, label=f"R = {ctl.R:g} m (avoidance starts)")
    ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("distance [m]")
    ax.set_title("Minimum distance between any two robots")
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path, log)


def _plot_formation_error(log: LogData, path: Path) -> str:
    cfg = log.config
    colors = _colors(log)
    fig = Figure(figsize=(9.0, 6.5), layout="constrained")
    ax_lin, ax_log = fig.subplots(2, 1, sharex=True)
    plotted = False
    for robot_cfg in cfg.robots:
        robot = log.robots.get(robot_cfg.id)
        if robot_cfg.goal is None or robot is None or not len(robot.best_pose):
            continue
        t, err = _goal_error(robot, robot_cfg.goal)
        c = colors[robot_cfg.id]
        ax_lin.plot(t, err, color=c, lw=1.3, label=f"robot {robot_cfg.id}")
        # An exact zero has no place on a log axis: show it at the floor instead of dropping it.
        ax_log.plot(t, np.maximum(err, LOG_ERROR_FLOOR_M), color=c, lw=1.3)
        plotted = True
    for ax in (ax_lin, ax_log):
        ax.axhline(GOAL_TOLERANCE_M, color="gray", ls="--", lw=1.0, label="5 cm")
        ax.grid(True, alpha=0.3, which="both")
        ax.set_ylabel("‖x − x_d‖ [m]")
    if plotted:
        ax_log.set_yscale("log")
        ax_lin.legend(loc="upper right", fontsize=8, ncol=2)
    else:
        _no_data(ax_lin, "robots with goals or poses")
    ax_lin.set_ylim(bottom=0.0)
    ax_lin.set_title("Formation error per robot (distance to its goal)")
    ax_log.set_title(f"same, log scale (floor {LOG_ERROR_FLOOR_M:g} m)", fontsize=9)
    ax_log.set_xlabel("time [s]")
    return _save(fig, path, log)


def _plot_no_goal_robot(log: LogData, rid: int, path: Path, metrics: dict[str, Any]) -> str:
    alpha_bar = log.config.control.alpha_bar
    robot = log.robots[rid]
    m = metrics["no_goal_robots"][str(rid)]
    fig = Figure(figsize=(9.0, 4.8), layout="constrained")
    ax = fig.add_subplot()
    t, disp = _displacement(robot)
    ax.plot(t, disp, color="tab:blue", lw=1.8, label=f"robot {rid} displacement")
    ax.set_xlabel("time [s]")
    ax.set_ylabel(f"robot {rid} distance from its start [m]", color="tab:blue")
    ax.tick_params(axis="y", labelcolor="tab:blue")
    ax.grid(True, alpha=0.3)
    ax2 = ax.twinx()
    if len(log.fleet):
        ax2.plot(log.fleet.t, log.fleet.lambda2, color="black", lw=1.4, label="true λ2")
    if len(robot.estimator):
        ax2.plot(
            robot.estimator.t,
            robot.estimator.lambda2_hat,
            color="gray",
            ls="--",
            lw=1.0,
            label=f"λ̂2 robot {rid}",
        )
    ax2.axhline(alpha_bar, color="red", ls="--", lw=1.0, label=f"ᾱ = {alpha_bar:g}")
    ax2.set_ylabel("λ2 [-]")
    if len(log.fleet) and np.isfinite(log.fleet.lambda2).any():
        ax2.set_ylim(0.0, 1.15 * max(alpha_bar, float(np.nanmax(log.fleet.lambda2))))
    t_cross = m["t_lambda2_below_alpha_bar"]
    if t_cross is not None:
        ax.axvline(t_cross, color="red", ls=":", lw=1.4, label=f"λ2 < ᾱ at {t_cross:.2f} s")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="center left", fontsize=8)
    before = m["displacement_before_m"]
    note = "" if before is None else f" — moved {1000 * before:.1f} mm before λ2 < ᾱ"
    ax.set_title(f"Robot {rid} (no goal): displacement and connectivity{note}")
    return _save(fig, path, log)


# --------------------------------------------------------------------------------------------
# entry point


def write_report(log: LogData | str | Path, out_dir: str | Path) -> dict[str, Any]:
    """Write the PNGs and metrics.json for one log into out_dir (created); return the metrics.

    `log` is a LogData or the path of an MCAP file. The returned dict is what metrics.json holds
    (JSON types, None for undefined values), with `plots` listing the PNG file names.
    """
    data = log if isinstance(log, LogData) else read_log(log)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    metrics = compute_metrics(data)
    plots = [
        _plot_trajectories(data, out / "trajectories.png"),
        _plot_lambda2(data, out / "lambda2.png", metrics),
        _plot_min_distance(data, out / "min_distance.png", metrics),
        _plot_formation_error(data, out / "formation_error.png"),
    ]
    plots += [
        _plot_no_goal_robot(data, int(rid), out / f"no_goal_robot_{rid}.png", metrics)
        for rid in metrics["no_goal_robots"]
    ]
    metrics["plots"] = plots
    (out / "metrics.json").write_text(
        json.dumps(metrics, indent=2, allow_nan=False) + "\n", encoding="utf-8"
    )
    logger.info("report for %s written to %s", data.path, out)
    return metrics
