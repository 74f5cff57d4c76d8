"""Experiment report: index.html, PNG plots, an animation and metrics.json, from the MCAP log alone.

`write_report(log_or_path, out_dir)` reads the log (agent.log.reader.read_log) unless given a
LogData, writes

    index.html                everything below on one page, with the summary table and checks
    trajectories.png          paths, start/final/goal markers, r at the final poses, final graph
    lambda2.png               true λ2 against every robot's estimate, ᾱ and release times
    estimator_error.png       |λ̂2 − λ2| per robot, log scale
    min_distance.png          minimum pairwise distance against r (and R)
    formation_error.png       ‖x_k − x_kd‖ per robot with a goal (linear and log scale)
    commands.png              v and ω per robot against ±v_max, ±ω_max (IV.20)
    beta2_neighbors.png       β2 (IV.3b) and the neighbour count per robot
    graph_snapshots.png       the ψ-weighted graph at start, release, min λ2 and end
    health.png                frames recorded per robot and channel; agents' latency figures
    no_goal_robot_<id>.png    for each robot without a goal: displacement from its start and λ2
    animation.gif             the run, ≤ ANIMATION_MAX_FRAMES frames
    metrics.json              the numbers below (see `compute_metrics`)

and returns the metrics dict. Times are seconds of experiment time (t = 0 at frame 0), lengths
metres. What the numbers check is algorithm.md §7 (C1 λ2 > 0, C2 d_min > r, C3 formation errors,
C5 the dragged robot, C7 estimator tracking). `print_summary` prints the summary table that
`fiedler simulate` and `fiedler report` share.
"""

from __future__ import annotations

import html
import json
import logging
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from fiedler.agent.log.reader import LogData, RobotLog, read_log
from fiedler.agent.net.plain_json import json_clean
from fiedler.agent.report import verdict

if TYPE_CHECKING:  # matplotlib is imported when a figure is drawn: the summary needs none
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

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
LOG_LAMBDA_ERROR_FLOOR = 1e-6
"""[-] lower limit of the log-scale |λ̂2 − λ2| plot (an exact match is drawn there)."""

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

    robots = {str(rid): _robot_summary(log, rid, releases[str(rid)]) for rid in log.robots}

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
    return json_clean(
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
            "robots": robots,
            "health": _health(log),
            "provenance": {k: log.metadata.get(k) for k in PROVENANCE_KEYS},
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


_HEALTH_CHANNELS = ("pose", "true_pose", "estimator", "command")


def _health(log: LogData) -> dict[str, Any]:
    """Runtime health from the log alone.

    frames: per robot and channel, how many of the expected logged frames hold a record
    (expected: every frame between the first and the last logged one, at rate_hz / log_every
    for `simulate`, rate_hz for runs); missing = expected − recorded. latency: from the
    agents' status records, the largest age of the peer messages they used [frames] and the
    largest tick compute time [ms]. completeness: whatever the recorder reported (metrics of
    the recorder's own accounting, if the log has it), else None.
    """
    cfg = log.config
    step = cfg.dt * (cfg.sim.log_every if log.source == "simulate" else 1)
    firsts, lasts = [], []
    for r in log.robots.values():
        for name in _HEALTH_CHANNELS:
            s = getattr(r, name)
            if len(s):
                firsts.append(float(s.t[0]))
                lasts.append(float(s.t[-1]))
    if len(log.fleet):
        firsts.append(float(log.fleet.t[0]))
        lasts.append(float(log.fleet.t[-1]))
    expected = int(round((max(lasts) - min(firsts)) / step)) + 1 if firsts else 0
    per_robot: dict[str, Any] = {}
    for rid, r in log.robots.items():
        row = {}
        for name in _HEALTH_CHANNELS:
            s = getattr(r, name)
            if name == "true_pose" and not len(s):
                continue  # absent on hardware by design, not missing
            # Messages, not distinct frame stamps: the recorder stamps some records with its
            # own clock (true poses in real time), which need not fall on frame boundaries.
            n = len(s)
            row[name] = {"recorded": n, "missing": max(expected - n, 0)}
        per_robot[str(rid)] = row
    fleet_n = len(log.fleet)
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
        "frame_period_s": step,
        "expected_frames": expected,
        "per_robot": per_robot,
        "fleet": {"recorded": fleet_n, "missing": max(expected - fleet_n, 0)},
        "min_frame_fraction": min(
            [min(v["recorded"] / expected, 1.0) for row in per_robot.values() for v in row.values()]
            + [min(fleet_n / expected, 1.0)],
            default=None,
        )
        if expected
        else None,
        "status_records": len(log.statuses),
        "msg_age_frames_max": max(ages) if ages else None,
        "tick_ms_max": max(ticks) if ticks else None,
    }


# --------------------------------------------------------------------------------------------
# the summary table (one function for `simulate` and `report`)

SUMMARY_COLUMNS = ("robot", "released at [s]", "final λ̂2", "goal error [m]", "path [m]")


def summary_rows(metrics: dict[str, Any]) -> list[tuple[str, ...]]:
    """The summary table's rows, from the metrics (compute_metrics) alone."""

    def fmt(v: Any, spec: str, none: str = "-") -> str:
        return none if v is None else format(v, spec)

    rows = []
    for rid, r in sorted(metrics.get("robots", {}).items(), key=lambda kv: int(kv[0])):
        rows.append(
            (
                rid,
                fmt(r.get("released_at_s"), ".2f", "never"),
                fmt(r.get("final_lambda2_hat"), ".3f"),
                fmt(r.get("goal_error_m"), ".3f"),
                fmt(r.get("path_length_m"), ".2f"),
            )
        )
    return rows


def summary_lines(metrics: dict[str, Any]) -> list[str]:
    """The fleet lines under the table: connectivity, closest pair, log completeness."""
    lam, d = metrics.get("lambda2", {}), metrics.get("d_min", {})
    checks = metrics.get("checks", {})
    lines = []
    if lam.get("min") is not None:
        conn = "connected throughout" if checks.get("lambda2_positive") else "DISCONNECTED"
        lines.append(f"true λ2: min {lam['min']:.3f}, final {lam['final']:.3f} ({conn})")
    if d.get("min_m") is not None:
        coll = "no collision" if checks.get("no_collision") else "COLLISION"
        pair = f" (robots {d['pair'][0]}–{d['pair'][1]})" if d.get("pair") else ""
        lines.append(f"closest pair {d['min_m']:.3f} m{pair} vs r = {d['r_m']:g} m ({coll})")
    h = metrics.get("health") or {}
    if h.get("expected_frames"):
        worst = h.get("min_frame_fraction")
        lines.append(
            f"log: {h['expected_frames']} frames expected; worst channel holds "
            f"{100 * worst:.1f} %" + (" (truncated)" if metrics.get("truncated") else "")
        )
    return lines


def print_summary(console: Any, metrics: dict[str, Any], title: str) -> None:
    """Print the summary table and fleet lines on a rich Console (units kept: no markup)."""
    from rich.markup import escape
    from rich.table import Table

    table = Table(title=escape(title))
    for col in SUMMARY_COLUMNS:
        table.add_column(escape(col), justify="right")
    for row in summary_rows(metrics):
        table.add_row(*(escape(c) for c in row))
    console.print(table)
    for line in summary_lines(metrics):
        console.print(line, markup=False, highlight=False)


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


def _figure(**kwargs: Any) -> Figure:
    from matplotlib.figure import Figure

    return Figure(**kwargs)


def _no_data(ax: Axes, what: str) -> None:
    ax.text(0.5, 0.5, f"no {what} in the log", transform=ax.transAxes, ha="center", va="center")


def _mark_truncated(fig: Figure, log: LogData) -> None:
    if log.truncated:
        fig.text(0.99, 0.01, "log truncated", ha="right", va="bottom", color="red", fontsize=9)


def _save(fig: Figure, path: Path, log: LogData) -> str:
    _mark_truncated(fig, log)
    fig.savefig(path, dpi=_DPI)
    return path.name


def _fig_lambda2(log: LogData, metrics: dict[str, Any]) -> Figure:
    alpha_bar = log.config.control.alpha_bar
    colors = _colors(log)
    fig = _figure(figsize=(9.0, 5.0), layout="constrained")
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
    return fig


def _fig_min_distance(log: LogData, metrics: dict[str, Any]) -> Figure:
    ctl = log.config.control
    fig = _figure(figsize=(9.0, 4.5), layout="constrained")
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
    return fig


def _fig_formation_error(log: LogData) -> Figure:
    cfg = log.config
    colors = _colors(log)
    fig = _figure(figsize=(9.0, 6.5), layout="constrained")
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
    return fig


def _plot_no_goal_robot(log: LogData, rid: int, path: Path, metrics: dict[str, Any]) -> str:
    alpha_bar = log.config.control.alpha_bar
    robot = log.robots[rid]
    m = metrics["no_goal_robots"][str(rid)]
    fig = _figure(figsize=(9.0, 4.8), layout="constrained")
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


def _position_at(robot: RobotLog, t: float) -> tuple[float, float] | None:
    """[m] the robot's (best) position at the sample nearest to t, None without poses."""
    p = robot.best_pose
    if not len(p):
        return None
    k = int(np.clip(np.searchsorted(p.t, t), 0, len(p) - 1))
    if k > 0 and abs(p.t[k - 1] - t) < abs(p.t[k] - t):
        k -= 1
    return float(p.x[k]), float(p.y[k])


def _edges(log: LogData, xy: dict[int, tuple[float, float]]) -> list[tuple[int, int, float]]:
    """(i, j, ψ(d_ij)) for every pair with ψ > 0 at these positions (II.1)."""
    from fiedler.agent.core.graph import weight_matrix

    ids = sorted(xy)
    if len(ids) < 2:
        return []
    c = log.config.control
    w = weight_matrix(np.array([xy[i] for i in ids]), c.rho1, c.rho2)
    return [
        (ids[a], ids[b], float(w[a, b]))
        for a in range(len(ids))
        for b in range(a + 1, len(ids))
        if w[a, b] > 0.0
    ]


def _arena_limits(log: LogData) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """x and y limits [m] around every pose and goal, padded by 2 r (or 10 % of the span)."""
    pts = [r.best_pose.xy for r in log.robots.values() if len(r.best_pose)]
    pts += [np.array([r.goal]) for r in log.config.robots if r.goal is not None]
    allpts = np.concatenate(pts) if pts else np.zeros((0, 2))
    allpts = allpts[np.isfinite(allpts).all(axis=1)]
    if not len(allpts):
        return None
    lo, hi = allpts.min(axis=0), allpts.max(axis=0)
    pad = max(2.0 * log.config.control.r, 0.1 * float(np.max(hi - lo)))
    return (float(lo[0] - pad), float(hi[0] + pad)), (float(lo[1] - pad), float(hi[1] + pad))


def _set_arena(ax: Axes, log: LogData) -> None:
    lims = _arena_limits(log)
    if lims is not None:
        ax.set_xlim(*lims[0])
        ax.set_ylim(*lims[1])
    ax.set_aspect("equal", adjustable="box")
    ax.grid(True, alpha=0.3)


def _edge_width(psi: float) -> float:
    return 0.4 + 3.0 * min(psi, 1.0)


def _fig_trajectories(log: LogData) -> Figure:
    """Paths, start/final/goal markers, the r circle at the final poses and the final graph
    (edges ψ > 0, width ∝ ψ); ρ1/ρ2 are stated in the legend instead of drawn six times."""
    cfg = log.config
    ctl = cfg.control
    colors = _colors(log)
    fig = _figure(figsize=(9.5, 6.0), layout="constrained")
    ax = fig.add_subplot()
    angles = np.linspace(0.0, 2.0 * math.pi, 91)
    finals = {rid: xy for rid, r in log.robots.items() if (xy := _position_at(r, math.inf))}
    for i, j, psi in _edges(log, finals):
        (x0, y0), (x1, y1) = finals[i], finals[j]
        ax.plot(
            [x0, x1],
            [y0, y1],
            color="0.6",
            lw=_edge_width(psi),
            alpha=0.5,
            zorder=1,
            gid="final-edge",
        )
    any_data = False
    for rid, robot in log.robots.items():
        c = colors[rid]
        p = robot.best_pose
        goal = cfg.robot(rid).goal if rid in cfg.robot_ids else None
        if goal is not None:
            ax.plot(goal[0], goal[1], "*", color=c, ms=14, mec="black", mew=0.6, zorder=4)
        if not len(p):
            continue
        any_data = True
        ax.plot(p.x, p.y, color=c, lw=1.6, label=f"robot {rid}", zorder=3)
        ax.plot(p.x[0], p.y[0], "o", color=c, ms=7, zorder=4)
        ax.plot(p.x[-1], p.y[-1], "s", color=c, ms=6, zorder=4)
        ax.plot(
            p.x[-1] + ctl.r * np.cos(angles),
            p.y[-1] + ctl.r * np.sin(angles),
            color=c,
            lw=0.7,
            alpha=0.5,
            zorder=2,
        )
        # Put the id label on the far side of the start from where the robot went, so it does
        # not sit on the path or on the markers.
        away = np.array([p.x[0] - p.x[-1], p.y[0] - p.y[-1]])
        if np.hypot(*away) < 1e-6:
            away = np.array([1.0, 1.0])
        away = 14.0 * away / np.hypot(*away)
        ax.annotate(
            str(rid),
            (p.x[0], p.y[0]),
            textcoords="offset points",
            xytext=(float(away[0]), float(away[1])),
            color=c,
            fontsize=10,
            fontweight="bold",
            ha="center",
            va="center",
            zorder=5,
            bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8},
        )
    if not any_data:
        _no_data(ax, "poses")
    from matplotlib.lines import Line2D

    handles, _ = ax.get_legend_handles_labels()
    handles += [
        Line2D([], [], marker="o", ls="", color="gray", label="start"),
        Line2D([], [], marker="s", ls="", color="gray", label="final"),
        Line2D([], [], marker="*", ls="", color="gray", mec="black", ms=11, label="goal"),
        Line2D([], [], color="gray", lw=0.7, label=f"r = {ctl.r:g} m at final"),
        Line2D(
            [],
            [],
            color="0.6",
            lw=2.0,
            alpha=0.5,
            label=f"final graph (ψ > 0: d < ρ2 = {ctl.rho2:g} m;\n width ∝ ψ, ψ = 1 below "
            f"ρ1 = {ctl.rho1:g} m)",
        ),
    ]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    _set_arena(ax, log)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"Trajectories — {cfg.name} ({_pose_source(log).replace('_', ' ')})")
    return fig


def _fig_commands(log: LogData) -> Figure:
    """v [m/s] and ω [rad/s] of every robot against ±v_max and ±ω_max (IV.20)."""
    ctl = log.config.limits
    colors = _colors(log)
    fig = _figure(figsize=(9.0, 6.0), layout="constrained")
    ax_v, ax_w = fig.subplots(2, 1, sharex=True)
    plotted = False
    for rid, robot in log.robots.items():
        c = robot.command
        if not len(c):
            continue
        plotted = True
        ax_v.plot(c.t, c.v, color=colors[rid], lw=1.0, label=f"robot {rid}")
        ax_w.plot(c.t, c.omega, color=colors[rid], lw=1.0)
    for ax, lim, name, unit in (
        (ax_v, ctl.v_max, "v_max", "m/s"),
        (ax_w, ctl.omega_max, "ω_max", "rad/s"),
    ):
        ax.axhline(lim, color="red", ls="--", lw=1.0, label=f"±{name} = {lim:g} {unit}")
        ax.axhline(-lim, color="red", ls="--", lw=1.0)
        ax.set_ylim(-1.15 * lim, 1.15 * lim)
        ax.grid(True, alpha=0.3)
    if not plotted:
        _no_data(ax_v, "commands")
    ax_v.set_ylabel("v [m/s]")
    ax_w.set_ylabel("ω [rad/s]")
    ax_w.set_xlabel("time [s]")
    ax_v.legend(loc="upper right", fontsize=8, ncol=4)
    ax_w.legend(loc="upper right", fontsize=8)
    ax_v.set_title("Commands per robot against the saturation limits (IV.20)")
    return fig


def _fig_estimator_error(log: LogData, metrics: dict[str, Any]) -> Figure:
    """|λ̂2 − λ2| per robot on a log axis, with release times."""
    colors = _colors(log)
    fig = _figure(figsize=(9.0, 4.8), layout="constrained")
    ax = fig.add_subplot()
    plotted = False
    fleet = log.fleet
    for rid, robot in log.robots.items():
        est = robot.estimator
        if not len(est) or not len(fleet):
            continue
        err = np.abs(est.lambda2_hat - np.interp(est.t, fleet.t, fleet.lambda2))
        ax.plot(
            est.t,
            np.maximum(err, LOG_LAMBDA_ERROR_FLOOR),
            color=colors[rid],
            lw=1.0,
            label=f"robot {rid}",
        )
        plotted = True
        t_rel = metrics["release_s"].get(str(rid))
        if t_rel is not None:
            ax.axvline(t_rel, color=colors[rid], ls=":", lw=1.0)
    if plotted:
        ax.set_yscale("log")
        ax.legend(loc="upper right", fontsize=8, ncol=3)
    else:
        _no_data(ax, "estimates or true λ2")
    ax.grid(True, alpha=0.3, which="both")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("|λ̂2 − λ2| [-]")
    ax.set_title(
        f"Estimator error per robot (log scale, floor {LOG_LAMBDA_ERROR_FLOOR:g}; dotted: release)"
    )
    return fig


def _fig_beta2_neighbors(log: LogData) -> Figure:
    """β2 (IV.3b) and the number of neighbours within ρ2, per robot, from the diagnostics."""
    colors = _colors(log)
    fig = _figure(figsize=(9.0, 6.0), layout="constrained")
    ax_b, ax_n = fig.subplots(2, 1, sharex=True)
    plotted = False
    for rid, robot in log.robots.items():
        t = robot.diagnostics_t
        beta = robot.diagnostics.get("beta2")
        nbr = robot.diagnostics.get("n_neighbors")
        if beta is not None and beta.dtype.kind == "f":
            ax_b.plot(t, beta, color=colors[rid], lw=1.0, label=f"robot {rid}")
            plotted = True
        if nbr is not None and nbr.dtype.kind == "f":
            ax_n.step(t, nbr, where="post", color=colors[rid], lw=1.0)
            plotted = True
    if not plotted:
        _no_data(ax_b, "diagnostics")
    else:
        ax_b.legend(loc="lower right", fontsize=8, ncol=3)
    n = len(log.config.robots)
    ax_n.set_ylim(-0.3, max(n - 1, 1) + 0.3)
    ax_n.yaxis.get_major_locator().set_params(integer=True)
    ax_b.set_ylabel("β2 [-]")
    ax_n.set_ylabel(f"neighbours within ρ2 = {log.config.control.rho2:g} m")
    ax_n.set_xlabel("time [s]")
    for ax in (ax_b, ax_n):
        ax.grid(True, alpha=0.3)
    ax_b.set_title("Connectivity gain β2 (IV.3b) and neighbour count per robot")
    return fig


def key_moments(log: LogData, metrics: dict[str, Any]) -> list[tuple[str, float]]:
    """(label, t [s]) of the snapshots, in time order: start, min λ2, release (first robot),
    end."""
    t0 = min(
        (float(r.best_pose.t[0]) for r in log.robots.values() if len(r.best_pose)), default=0.0
    )
    moments = [("start", t0)]
    if metrics["lambda2"]["t_min"] is not None:
        moments.append(("min λ2", float(metrics["lambda2"]["t_min"])))
    releases = [v for v in metrics["release_s"].values() if v is not None]
    if releases:
        moments.append(("release", float(min(releases))))
    moments.append(("end", log.t_end))
    return sorted(moments, key=lambda m: m[1])


def _draw_graph(ax: Axes, log: LogData, t: float, colors: dict[int, Any]) -> int:
    xy = {rid: p for rid, r in log.robots.items() if (p := _position_at(r, t)) is not None}
    edges = _edges(log, xy)
    for i, j, psi in edges:
        (x0, y0), (x1, y1) = xy[i], xy[j]
        ax.plot([x0, x1], [y0, y1], color="tab:blue", lw=_edge_width(psi), alpha=0.6, gid="edge")
    for rid, (x, y) in xy.items():
        ax.plot(x, y, "o", color=colors[rid], ms=9, mec="black", mew=0.5, gid="robot")
        ax.annotate(
            str(rid),
            (x, y),
            textcoords="offset points",
            xytext=(0, 9),
            ha="center",
            fontsize=8,
            color=colors[rid],
            fontweight="bold",
        )
    return len(edges)


def _fig_graph_snapshots(log: LogData, metrics: dict[str, Any]) -> Figure:
    """The communication graph (edges ψ > 0, width ∝ ψ) at start, min λ2, release and end."""
    colors = _colors(log)
    moments = key_moments(log, metrics)
    fig = _figure(figsize=(3.2 * len(moments), 3.9), layout="constrained")
    axes = fig.subplots(1, len(moments), squeeze=False)[0]
    fleet = log.fleet
    for ax, (label, t) in zip(axes, moments, strict=True):
        n_edges = _draw_graph(ax, log, t, colors)
        lam = ""
        if len(fleet):
            k = int(np.clip(np.searchsorted(fleet.t, t), 0, len(fleet) - 1))
            lam = f", λ2 = {fleet.lambda2[k]:.3f}"
        ax.set_title(f"{label}: t = {t:.2f} s{lam}\n{n_edges} edges", fontsize=9)
        _set_arena(ax, log)
        ax.set_xlabel("x [m]")
    axes[0].set_ylabel("y [m]")
    fig.suptitle(
        f"Communication graph at key moments (edge width ∝ ψ(d), ρ2 = "
        f"{log.config.control.rho2:g} m)",
        fontsize=10,
    )
    return fig


def _fig_health(log: LogData, metrics: dict[str, Any]) -> Figure:
    """Log completeness per robot and channel, and the agents' latency figures over time."""
    h = metrics["health"]
    fig = _figure(figsize=(9.0, 7.0), layout="constrained")
    ax_c, ax_a, ax_t = fig.subplots(3, 1)
    expected = h["expected_frames"]
    if expected:
        names = list(_HEALTH_CHANNELS)
        rids = list(h["per_robot"])
        width = 0.8 / len(names)
        for k, name in enumerate(names):
            vals = [
                100.0 * h["per_robot"][r][name]["recorded"] / expected
                if name in h["per_robot"][r]
                else np.nan
                for r in rids
            ]
            ax_c.bar(
                np.arange(len(rids)) + (k - (len(names) - 1) / 2) * width, vals, width, label=name
            )
        ax_c.axhline(
            100.0 * h["fleet"]["recorded"] / expected,
            color="black",
            ls="--",
            lw=1.0,
            label="fleet λ2 frames",
        )
        ax_c.set_xticks(np.arange(len(rids)), [f"robot {r}" for r in rids])
        lo = min(99.0, 100.0 * (h["min_frame_fraction"] or 1.0) - 1.0)
        ax_c.set_ylim(max(lo, 0.0), 100.5)
        ax_c.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=7)
    else:
        _no_data(ax_c, "frames")
    ax_c.set_ylabel("frames recorded [%]")
    ax_c.set_title(
        f"Log completeness: frames with a record, of {expected} expected "
        f"(every {h['frame_period_s']:g} s)",
        fontsize=10,
    )
    colors = _colors(log)
    any_status = False
    for st_name, field in (("age", "msg_age_frames"), ("tick", "tick_ms_max")):
        ax = ax_a if st_name == "age" else ax_t
        plotted = False
        for rid in log.robots:
            rows = [
                (
                    s.t,
                    s.fields.get(field)
                    if field == "msg_age_frames"
                    else (s.fields.get("counters") or {}).get(field),
                )
                for s in log.statuses
                if s.process == f"agent-{rid}"
            ]
            rows = [
                (t, v) for t, v in rows if isinstance(v, (int, float)) and not isinstance(v, bool)
            ]
            if rows:
                t, v = zip(*rows, strict=True)
                ax.plot(t, v, ".-", color=colors[rid], lw=1.0, ms=3, label=f"agent {rid}")
                plotted = True
        ax.grid(True, alpha=0.3)
        any_status |= plotted
        if not plotted:
            ax.text(
                0.5,
                0.5,
                "no agent status records in the log (a simulated log has none)",
                transform=ax.transAxes,
                ha="center",
                va="center",
            )
    ax_a.set_ylabel("peer message age [frames]")
    ax_t.set_ylabel("slowest tick so far [ms]")
    ax_t.set_xlabel("time [s]")
    ax_a.set_title(
        "Latency: age of the peer messages each agent used; its slowest tick", fontsize=10
    )
    if any_status:
        ax_a.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=7)
    return fig


ANIMATION_MAX_FRAMES = 150
"""Cap on the GIF's frames (subsampled evenly over the run) so the report stays fast."""
ANIMATION_SECONDS = 12.0
"""[s] playing time of the GIF at most (a 40 s run plays faster than real time)."""


def _write_animation(log: LogData, path: Path) -> dict[str, Any]:
    """An animated GIF of the run: robots, trails, the ψ-weighted graph, goals, time and λ2.

    Frames are evenly subsampled (≤ ANIMATION_MAX_FRAMES). The static part (axes, grid,
    goals) is rendered once; each frame restores it and draws only the moving artists (Agg
    blitting), and Pillow (matplotlib's own image dependency) writes the GIF. matplotlib's
    PillowWriter re-renders the whole figure through savefig per frame, ~80 ms a frame here,
    which would make the animation the slowest part of the report. Returns the GIF's file name,
    frame count and fps.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from PIL import Image

    cfg = log.config
    colors = _colors(log)
    robots = {rid: r.best_pose for rid, r in log.robots.items() if len(r.best_pose)}
    t0 = min((float(p.t[0]) for p in robots.values()), default=0.0)
    t1 = max((float(p.t[-1]) for p in robots.values()), default=0.0)
    n = int(min(ANIMATION_MAX_FRAMES, max(2, round((t1 - t0) * cfg.rate_hz) + 1)))
    times = np.linspace(t0, t1, n)
    # Play in at most ANIMATION_SECONDS (faster than real time for long runs), never above
    # 30 fps (browsers slow down GIF frames shorter than 20 ms).
    fps = int(np.clip(round(n / min(ANIMATION_SECONDS, max(t1 - t0, 1.0))), 1, 30))
    fig = _figure(figsize=(4.8, 4.8), dpi=64)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.13, 0.1, 0.84, 0.84))
    goals = [r.goal for r in cfg.robots if r.goal is not None]
    if goals:
        g = np.array(goals)
        ax.plot(g[:, 0], g[:, 1], "*", color="0.4", ms=10)
    _set_arena(ax, log)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    edges = LineCollection([], colors="tab:blue", alpha=0.6, animated=True)
    ax.add_collection(edges)
    trails = {rid: ax.plot([], [], color=colors[rid], lw=1.2, animated=True)[0] for rid in robots}
    dots = {
        rid: ax.plot([], [], "o", color=colors[rid], ms=8, mec="black", mew=0.5, animated=True)[0]
        for rid in robots
    }
    label = ax.text(
        0.02,
        0.98,
        "",
        transform=ax.transAxes,
        va="top",
        fontsize=9,
        animated=True,
        bbox={"fc": "white", "ec": "none", "alpha": 0.8},
    )
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    idx = {rid: np.clip(np.searchsorted(p.t, times), 0, len(p) - 1) for rid, p in robots.items()}
    lam_t = log.fleet.t
    frames = []
    for f, t in enumerate(times):
        canvas.restore_region(background)
        xy = {}
        for rid, p in robots.items():
            k = int(idx[rid][f])
            trails[rid].set_data(p.x[: k + 1], p.y[: k + 1])
            dots[rid].set_data([p.x[k]], [p.y[k]])
            xy[rid] = (float(p.x[k]), float(p.y[k]))
        segs = _edges(log, xy)
        edges.set_segments([[xy[i], xy[j]] for i, j, _ in segs])
        edges.set_linewidths([_edge_width(psi) for _, _, psi in segs])
        lam = ""
        if len(lam_t):
            k = int(np.clip(np.searchsorted(lam_t, t), 0, len(lam_t) - 1))
            lam = f"   λ2 = {log.fleet.lambda2[k]:.3f}"
        label.set_text(f"{cfg.name}   t = {t:5.2f} s{lam}")
        for artist in (edges, *trails.values(), *dots.values(), label):
            ax.draw_artist(artist)
        image = Image.fromarray(np.asarray(canvas.buffer_rgba())[..., :3])
        # One palette for every frame (from the first, which has every colour but the
        # trails'): smaller than a palette per frame, and no colour flicker.
        palette = (
            frames[0] if frames else image.quantize(colors=64, method=Image.Quantize.MEDIANCUT)
        )
        frames.append(image.quantize(palette=palette, dither=Image.Dither.NONE))
    frames[0].save(
        path,
        save_all=True,
        append_images=frames[1:],
        duration=round(1000 / fps),
        loop=0,
        optimize=False,
    )
    return {"file": path.name, "frames": n, "fps": fps}


# --------------------------------------------------------------------------------------------
# entry point


FIGURES = {
    "trajectories.png": "Paths in the arena: start ●, final ■, goal ★, the collision radius r "
    "at the final poses and the final communication graph.",
    "lambda2.png": "True algebraic connectivity λ2 of the whole fleet against every robot's "
    "estimate λ̂2, the threshold ᾱ and the release times.",
    "estimator_error.png": "How far each robot's estimate is from the truth, |λ̂2 − λ2|, on a "
    "log scale.",
    "min_distance.png": "Smallest distance between any two robots against r (collision) and R "
    "(where avoidance starts).",
    "formation_error.png": "Distance of every robot to its goal.",
    "commands.png": "Commanded v and ω per robot against the saturation limits v_max, ω_max.",
    "beta2_neighbors.png": "The connectivity gain β2 and the number of neighbours within ρ2.",
    "graph_snapshots.png": "The communication graph at start, at minimum λ2, at the first "
    "release and at the end.",
    "health.png": "Runtime health: frames the log holds per robot and channel, and the agents' "
    "latency figures (runs only).",
}
"""Plot file → caption (index.html); the no-goal-robot plots come after these."""


def write_report(log: LogData | str | Path, out_dir: str | Path) -> dict[str, Any]:
    """Write the PNGs, animation.gif, index.html and metrics.json for one log into out_dir
    (created); return the metrics.

    `log` is a LogData or the path of an MCAP file. The returned dict is what metrics.json holds
    (JSON types, None for undefined values), with `plots` listing the PNG file names and
    `animation` the GIF's file, frame count and fps.
    """
    data = log if isinstance(log, LogData) else read_log(log)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    metrics = compute_metrics(data)
    plots = []
    for name, fig in build_figures(data, metrics).items():
        plots.append(_save(fig, out / name, data))
    plots += [
        _plot_no_goal_robot(data, int(rid), out / f"no_goal_robot_{rid}.png", metrics)
        for rid in metrics["no_goal_robots"]
    ]
    metrics["plots"] = plots
    metrics["animation"] = _write_animation(data, out / "animation.gif")
    (out / "metrics.json").write_text(
        json.dumps(metrics, indent=2, allow_nan=False) + "\n", encoding="utf-8"
    )
    (out / "index.html").write_text(render_html(metrics, data), encoding="utf-8")
    logger.info("report for %s written to %s", data.path, out)
    return metrics


def build_figures(log: LogData, metrics: dict[str, Any]) -> dict[str, Figure]:
    """Every figure of the report but the per-robot no-goal plots, by file name (FIGURES)."""
    return {
        "trajectories.png": _fig_trajectories(log),
        "lambda2.png": _fig_lambda2(log, metrics),
        "estimator_error.png": _fig_estimator_error(log, metrics),
        "min_distance.png": _fig_min_distance(log, metrics),
        "formation_error.png": _fig_formation_error(log),
        "commands.png": _fig_commands(log),
        "beta2_neighbors.png": _fig_beta2_neighbors(log),
        "graph_snapshots.png": _fig_graph_snapshots(log, metrics),
        "health.png": _fig_health(log, metrics),
    }


# --------------------------------------------------------------------------------------------
# index.html

_CSS = """
body { font-family: system-ui, sans-serif; max-width: 1100px; margin: 1.5em auto; padding: 0 1em;
       color: #222; }
h1 { margin-bottom: 0.2em; } h2 { border-bottom: 1px solid #ddd; padding-bottom: 0.2em; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th { background: #f3f3f3; } td.k { text-align: left; font-family: monospace; }
.ok { color: #176117; font-weight: bold; } .bad { color: #b00020; font-weight: bold; }
.na { color: #777; } figure { margin: 1em 0 2em 0; } img { max-width: 100%; }
figcaption { color: #555; font-size: 0.92em; } .lines { font-family: monospace; }
"""


def _h(v: Any) -> str:
    return html.escape("—" if v is None else str(v))


def _check_cell(v: Any, good: bool) -> str:
    if v is None:
        return '<td class="na">n/a</td>'
    return f'<td class="{"ok" if good else "bad"}">{_h(v)}</td>'


def _nested_table(value: Any) -> str:
    """A dict of scalars or of dicts as an HTML table (anything else as JSON text)."""
    if isinstance(value, dict) and value and all(isinstance(v, dict) for v in value.values()):
        cols: dict[str, None] = {}
        for v in value.values():
            cols.update(dict.fromkeys(v))
        head = "".join(f"<th>{_h(c)}</th>" for c in cols)
        rows = "".join(
            f'<tr><td class="k">{_h(k)}</td>'
            + "".join(f"<td>{_h(_short(v.get(c)))}</td>" for c in cols)
            + "</tr>"
            for k, v in value.items()
        )
        return f"<table><tr><th></th>{head}</tr>{rows}</table>"
    if isinstance(value, dict):
        rows = "".join(
            f'<tr><td class="k">{_h(k)}</td><td>{_h(_short(v))}</td></tr>' for k, v in value.items()
        )
        return f"<table>{rows}</table>"
    return f"<pre>{_h(json.dumps(value, indent=1))}</pre>"


def _short(v: Any) -> Any:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (dict, list)):
        return json.dumps(v, separators=(",", ":"))
    return v


def render_html(metrics: dict[str, Any], log: LogData | None = None) -> str:
    """index.html: identification, checks, the summary table, the animation, every plot with
    a caption, completeness and health, and the events (when `log` is given)."""
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>fiedler report — {_h(metrics.get('experiment'))}</title>",
        f"<style>{_CSS}</style></head><body>",
        f"<h1>{_h(metrics.get('experiment'))}</h1>",
        f"<p>log <code>{_h(metrics.get('log'))}</code> ({_h(metrics.get('source'))}), "
        f"{_h(metrics.get('message_count'))} messages, t_end {metrics.get('t_end_s', 0):.2f} s"
        f"{' — <span class=bad>TRUNCATED</span>' if metrics.get('truncated') else ''}. "
        "Numbers: <a href='metrics.json'>metrics.json</a>.</p>",
        "<h2>Provenance</h2>",
        _nested_table(metrics.get("provenance") or {}),
        "<h2>Checks</h2><table><tr><th>check</th><th>value</th></tr>",
    ]
    for k, v in (metrics.get("checks") or {}).items():
        # `truncated` is the one check where True is bad.
        cell = _check_cell(v, v is False if k == "truncated" else v is True)
        parts.append(f'<tr><td class="k">{_h(k)}</td>{cell}</tr>')
    parts.append("</table>")
    parts.append("<h2>Summary</h2><table><tr>")
    parts += [f"<th>{_h(c)}</th>" for c in SUMMARY_COLUMNS]
    parts.append("</tr>")
    for row in summary_rows(metrics):
        parts.append("<tr>" + "".join(f"<td>{_h(c)}</td>" for c in row) + "</tr>")
    parts.append("</table><p class='lines'>")
    parts.append("<br>".join(_h(line) for line in summary_lines(metrics)))
    parts.append("</p>")
    anim = metrics.get("animation")
    if anim:
        parts.append(
            f"<h2>The run</h2><figure><img src='{_h(anim['file'])}' alt='animation'>"
            f"<figcaption>{anim['frames']} frames at {anim['fps']} fps, evenly spaced over "
            "the run: robots, their trails and the communication graph (edge width ∝ ψ)."
            "</figcaption></figure>"
        )
    for name in metrics.get("plots", []):
        caption = FIGURES.get(name)
        if caption is None and name.startswith("no_goal_robot_"):
            caption = "A robot without a goal: how far it moved and when λ2 fell below ᾱ."
        parts.append(
            f"<h2>{_h(name.removesuffix('.png').replace('_', ' '))}</h2><figure>"
            f"<img src='{_h(name)}' alt='{_h(name)}'><figcaption>{_h(caption)}</figcaption>"
            "</figure>"
        )
    parts.append("<h2>Log completeness and runtime health</h2>")
    if metrics.get("completeness") is not None:
        parts.append("<h3>Recorder's accounting</h3>")
        parts.append(_nested_table(metrics["completeness"]))
    health = metrics.get("health") or {}
    parts.append(
        f"<p>{_h(health.get('expected_frames'))} frames expected (one every "
        f"{_h(health.get('frame_period_s'))} s); largest peer message age "
        f"{_h(health.get('msg_age_frames_max'))} frames; slowest agent tick "
        f"{_h(health.get('tick_ms_max'))} ms; {_h(health.get('status_records'))} status "
        "records.</p>"
    )
    per_robot = {
        f"robot {rid}": {f"{ch} missing": v["missing"] for ch, v in row.items()}
        for rid, row in (health.get("per_robot") or {}).items()
    }
    if per_robot:
        parts.append(_nested_table(per_robot))
    if log is not None and log.events:
        parts.append(
            "<h2>Events</h2><table><tr><th>t [s]</th><th>kind</th><th>robot</th>"
            "<th>message</th></tr>"
        )
        for e in log.events[:500]:
            parts.append(
                f"<tr><td>{e.t:.2f}</td><td class='k'>{_h(e.kind)}</td>"
                f"<td>{_h(e.robot_id)}</td><td class='k'>{_h(e.message)}</td></tr>"
            )
        parts.append("</table>")
        if len(log.events) > 500:
            parts.append(f"<p>… and {len(log.events) - 500} more.</p>")
    parts.append(
        "<h2>Open the log in Foxglove</h2><p>3D panel: <code>/tf</code> (a frame per robot), "
        "<code>/scene</code> (goals; each robot's r and R circles ride on its frame), "
        "<code>/scene/graph</code> (the communication graph, edge width ∝ ψ). Log panel: "
        "<code>/events</code>. Plot panel: <code>/robots/&lt;id&gt;/estimator.lambda2_hat</code> "
        "against <code>/fleet/connectivity.lambda2</code>. Field by field: docs/log_format.md."
        "</p>"
    )
    parts.append("</body></html>\n")
    return "\n".join(parts)
