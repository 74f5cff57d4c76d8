"""The report's PNG plots, drawn from the log and its metrics (agent.report.metrics).

`build_figures` returns every figure but the per-robot no-goal plots (`plot_no_goal_robot`),
by file name; FIGURES gives each its caption in index.html. matplotlib is imported when a
figure is drawn (agent.report.drawing), never at import.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from fiedler.agent.log.reader import LogData
from fiedler.agent.report import numbers
from fiedler.agent.report.completeness import startup_phrase
from fiedler.agent.report.drawing import (
    edge_width,
    fix_layout,
    graph_edges,
    log_y,
    new_figure,
    no_data,
    position_at,
    robot_colors,
    save_figure,
    set_arena,
    title,
)
from fiedler.agent.report.metrics import (
    GOAL_TOLERANCE_M,
    displacement,
    goal_error,
    pose_source,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

LOG_ERROR_FLOOR_M = 1e-5
"""[m] lower limit of the log-scale formation-error panel."""
LOG_LAMBDA_ERROR_FLOOR = 1e-6
"""[-] lower limit of the log-scale |λ̂2 − λ2| plot (an exact match is drawn there)."""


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
    "health.png": "Runtime health: the share of the expected records each stream holds (the "
    "figure the summary and the completeness table give), and the agents' latency figures (runs "
    "only).",
}
"""Plot file → caption (index.html); the no-goal-robot plots come after these."""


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


def _fig_lambda2(log: LogData, metrics: dict[str, Any]) -> Figure:
    alpha_bar = log.config.control.alpha_bar
    colors = robot_colors(log)
    fig = new_figure(figsize=(9.0, 5.0))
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
        no_data(ax, "fleet connectivity")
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
    title(ax, "Algebraic connectivity: true λ2 and each robot's estimate λ̂2")
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    fix_layout(fig)
    return fig


def _fig_min_distance(log: LogData, metrics: dict[str, Any]) -> Figure:
    ctl = log.config.control
    fig = new_figure(figsize=(9.0, 4.5))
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
        no_data(ax, "fleet connectivity")
    ax.axhline(ctl.r, color="red", lw=1.4, label=f"r = {ctl.r:g} m (collision)")
    ax.axhline(ctl.R, color="orange", ls="--", lw=1.0, label=f"R = {ctl.R:g} m (avoidance starts)")
    ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("distance [m]")
    title(ax, "Minimum distance between any two robots")
    ax.legend(loc="best", fontsize=8)
    fix_layout(fig)
    return fig


def _fig_formation_error(log: LogData) -> Figure:
    cfg = log.config
    colors = robot_colors(log)
    fig = new_figure(figsize=(9.0, 6.5))
    ax_lin, ax_log = fig.subplots(2, 1, sharex=True)
    plotted = False
    for robot_cfg in cfg.robots:
        robot = log.robots.get(robot_cfg.id)
        if robot_cfg.goal is None or robot is None or not len(robot.best_pose):
            continue
        t, err = goal_error(robot, robot_cfg.goal)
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
        log_y(ax_log)
        ax_lin.legend(loc="upper right", fontsize=8, ncol=2)
    else:
        no_data(ax_lin, "robots with goals or poses")
    ax_lin.set_ylim(bottom=0.0)
    title(ax_lin, "Formation error per robot (distance to its goal)")
    title(ax_log, f"same, log scale (floor {LOG_ERROR_FLOOR_M:g} m)", fontsize=9)
    ax_log.set_xlabel("time [s]")
    fix_layout(fig, rows=2, hgap=0.45)
    return fig


def plot_no_goal_robot(log: LogData, rid: int, path: Path, metrics: dict[str, Any]) -> str:
    alpha_bar = log.config.control.alpha_bar
    robot = log.robots[rid]
    m = metrics["no_goal_robots"][str(rid)]
    fig = new_figure(figsize=(9.0, 4.8))
    ax = fig.add_subplot()
    t, disp = displacement(robot)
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
    title(ax, f"Robot {rid} (no goal): displacement and connectivity{note}")
    fix_layout(fig, right=0.85)
    return save_figure(fig, path, log)


def _fig_trajectories(log: LogData) -> Figure:
    """Paths, start/final/goal markers, the r circle at the final poses and the final graph
    (edges ψ > 0, width ∝ ψ); ρ1/ρ2 are stated in the legend instead of drawn six times."""
    cfg = log.config
    ctl = cfg.control
    colors = robot_colors(log)
    fig = new_figure(figsize=(9.5, 6.0))
    ax = fig.add_subplot()
    angles = np.linspace(0.0, 2.0 * math.pi, 91)
    finals = {rid: xy for rid, r in log.robots.items() if (xy := position_at(r, math.inf))}
    for i, j, psi in graph_edges(log, finals):
        (x0, y0), (x1, y1) = finals[i], finals[j]
        ax.plot(
            [x0, x1],
            [y0, y1],
            color="0.6",
            lw=edge_width(psi),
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
        no_data(ax, "poses")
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
    set_arena(ax, log)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    title(ax, f"Trajectories — {cfg.name} ({pose_source(log).replace('_', ' ')})")
    fix_layout(fig, right=3.1)
    return fig


def _fig_commands(log: LogData) -> Figure:
    """v [m/s] and ω [rad/s] of every robot against ±v_max and ±ω_max (IV.20)."""
    ctl = log.config.limits
    colors = robot_colors(log)
    fig = new_figure(figsize=(9.0, 6.0))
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
        no_data(ax_v, "commands")
    ax_v.set_ylabel("v [m/s]")
    ax_w.set_ylabel("ω [rad/s]")
    ax_w.set_xlabel("time [s]")
    ax_v.legend(loc="upper right", fontsize=8, ncol=4)
    ax_w.legend(loc="upper right", fontsize=8)
    title(ax_v, "Commands per robot against the saturation limits (IV.20)")
    fix_layout(fig, rows=2, hgap=0.25)
    return fig


def _fig_estimator_error(log: LogData, metrics: dict[str, Any]) -> Figure:
    """|λ̂2 − λ2| per robot on a log axis, with release times."""
    colors = robot_colors(log)
    fig = new_figure(figsize=(9.0, 4.8))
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
        log_y(ax)
        ax.legend(loc="upper right", fontsize=8, ncol=3)
    else:
        no_data(ax, "estimates or true λ2")
    ax.grid(True, alpha=0.3, which="both")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("|λ̂2 − λ2| [-]")
    title(
        ax,
        f"Estimator error per robot (log scale, floor {LOG_LAMBDA_ERROR_FLOOR:g}; dotted: release)"
    )
    fix_layout(fig)
    return fig


def _fig_beta2_neighbors(log: LogData) -> Figure:
    """β2 (IV.3b) and the number of neighbours within ρ2, per robot, from the diagnostics."""
    colors = robot_colors(log)
    fig = new_figure(figsize=(9.0, 6.0))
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
        no_data(ax_b, "diagnostics")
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
    title(ax_b, "Connectivity gain β2 (IV.3b) and neighbour count per robot")
    fix_layout(fig, rows=2, hgap=0.25)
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
    xy = {rid: p for rid, r in log.robots.items() if (p := position_at(r, t)) is not None}
    edges = graph_edges(log, xy)
    for i, j, psi in edges:
        (x0, y0), (x1, y1) = xy[i], xy[j]
        ax.plot([x0, x1], [y0, y1], color="tab:blue", lw=edge_width(psi), alpha=0.6, gid="edge")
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
    colors = robot_colors(log)
    moments = key_moments(log, metrics)
    fig = new_figure(figsize=(3.2 * len(moments), 3.9))
    axes = fig.subplots(1, len(moments), squeeze=False)[0]
    fleet = log.fleet
    for ax, (label, t) in zip(axes, moments, strict=True):
        n_edges = _draw_graph(ax, log, t, colors)
        lam = ""
        if len(fleet):
            k = int(np.clip(np.searchsorted(fleet.t, t), 0, len(fleet) - 1))
            lam = f", λ2 = {fleet.lambda2[k]:.3f}"
        title(ax, f"{label}: t = {t:.2f} s{lam}\n{n_edges} edges", fontsize=9)
        set_arena(ax, log)
        ax.set_xlabel("x [m]")
    axes[0].set_ylabel("y [m]")
    fig.suptitle(
        f"Communication graph at key moments (edge width ∝ ψ(d), ρ2 = "
        f"{log.config.control.rho2:g} m)",
        fontsize=10,
    )
    fix_layout(fig, cols=len(moments), left=0.7, top=0.8, wgap=0.55)
    return fig


GRID_ROWS = ("pose", "true_pose", "estimator", "command", "connectivity", "agent status",
             "bridge status", "mocap status")
"""Row order of the completeness grid in health.png (any other stream comes after these)."""


def completeness_grid(comp: dict[str, Any]) -> tuple[list[str], list[str], dict[tuple[str, str],
                                                                             dict[str, Any]]]:
    """The completeness rows (agent.report.completeness) as a grid: channel × robot, with a
    `fleet` column for what is not one robot's (the mocap's frames, λ2, process statuses)."""
    cells: dict[tuple[str, str], dict[str, Any]] = {}
    for kind, per in (comp.get("channels") or {}).items():
        for who, row in per.items():
            if kind == "status":
                role, _, rid = who.rpartition("-")
                key = (f"{role} status", rid) if rid.isdigit() else (f"{who} status", "fleet")
            else:
                key = (kind, who if who.isdigit() else "fleet")
            cells[key] = row
    rows = [r for r in GRID_ROWS if any(k[0] == r for k in cells)]
    rows += sorted({k[0] for k in cells} - set(rows))
    cols = sorted({k[1] for k in cells if k[1].isdigit()}, key=int)
    cols += ["fleet"] if any(k[1] == "fleet" for k in cells) else []
    return rows, cols, cells


def _draw_completeness(ax: Axes, comp: dict[str, Any]) -> None:
    """One cell per stream, coloured by whether it holds the threshold, with its share written
    in: the same rounded figure as the summary and the page's table."""
    rows, cols, cells = completeness_grid(comp)
    if not cells:
        no_data(ax, "frame-stamped records")
        ax.set_axis_off()
        return
    thr = float(comp.get("threshold") or 1.0)
    img = np.ones((len(rows), len(cols), 3)) * 0.93
    for (r, c), row in cells.items():
        f = row["fraction"]
        rgb = (0.75, 0.9, 0.75) if f >= thr else (1.0, 0.85, 0.55) if f >= 0.9 else \
            (0.97, 0.6, 0.6)
        i, j = rows.index(r), cols.index(c)
        img[i, j] = rgb
        ax.text(j, i, numbers.percent(f), ha="center", va="center", fontsize=8, gid="cell")
    ax.imshow(img, aspect="auto", interpolation="nearest")
    ax.set_xticks(range(len(cols)), [f"robot {c}" if c.isdigit() else c for c in cols],
                  fontsize=8)
    ax.set_yticks(range(len(rows)), [r.replace("_", " ") for r in rows], fontsize=8)
    ax.tick_params(length=0)
    tot = comp["totals"]
    # a stream never heard adds nothing to the totals: the title names it
    never = comp.get("never_heard") or []
    unheard = f"never heard: {', '.join(never[:2])}{' …' if len(never) > 2 else ''}; " \
        if never else ""
    title(
        ax,
        f"Log completeness: share of the expected records each stream holds "
        f"({comp.get('basis')}; green ≥ {numbers.percent(thr)})\n"
        f"{numbers.count(tot['recorded'])} of {numbers.count(tot['expected'])} records; "
        f"{unheard}{startup_phrase(comp)}",
        fontsize=9,
    )


def _fig_health(log: LogData, metrics: dict[str, Any]) -> Figure:
    """Log completeness per stream (the one figure the page and summary show), and the agents'
    latency figures over time."""
    fig = new_figure(figsize=(9.0, 8.0))
    ax_c, ax_a, ax_t = fig.subplots(3, 1, height_ratios=(1.3, 1.0, 1.0))
    _draw_completeness(ax_c, metrics.get("completeness") or {})
    colors = robot_colors(log)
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
    title(
        ax_a,
        "Latency: age of the peer messages each agent used; its slowest tick", fontsize=10
    )
    if any_status:
        ax_a.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=7)
    fix_layout(fig, rows=3, left=1.05, right=1.1, top=0.6, hgap=0.65)
    return fig
