"""What the figures and the animation share: robot colours, a bare Figure, the arena, the
ψ-weighted graph (II.1) at given positions, and saving a PNG. matplotlib is imported inside
the functions that need it, so importing this module (or the metrics) loads none of it."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from fiedler.agent.log.reader import LogData, RobotLog

if TYPE_CHECKING:  # matplotlib is imported when a figure is drawn: the summary needs none
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

_DPI = 110


def robot_colors(log: LogData) -> dict[int, Any]:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return {rid: cmap(i % 10) for i, rid in enumerate(sorted(log.robots))}


def new_figure(**kwargs: Any) -> Figure:
    from matplotlib.figure import Figure

    return Figure(**kwargs)


def fix_layout(fig: Figure, rows: int = 1, cols: int = 1, *, left: float = 0.85,
               right: float = 0.25, top: float = 0.45, bottom: float = 0.55, hgap: float = 0.55,
               wgap: float = 0.6) -> Figure:
    """Place the axes by margins and gaps in inches, once. Constrained layout measured every
    tick label twice per figure before drawing it, a third of the report's PNG time; the
    report's figures are few and fixed, so their margins can be too."""
    w, h = fig.get_size_inches()
    axes_h = (h - top - bottom - (rows - 1) * hgap) / rows
    axes_w = (w - left - right - (cols - 1) * wgap) / cols
    fig.subplots_adjust(left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h,
                        hspace=hgap / axes_h, wspace=wgap / axes_w)
    return fig


_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def _power_of_ten(v: float, _pos: Any = None) -> str:
    if v <= 0:
        return ""
    e = round(float(np.log10(v)))
    return f"10{str(e).translate(_SUPERSCRIPT)}" if abs(np.log10(v) - e) < 1e-9 else ""


def log_y(ax: Axes) -> None:
    """A log y axis labelled 10⁻³ in plain text: matplotlib's default labels are mathtext,
    parsed per label per draw, a fifth of such a figure's time."""
    from matplotlib.ticker import FuncFormatter, NullFormatter

    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(FuncFormatter(_power_of_ten))
    ax.yaxis.set_minor_formatter(NullFormatter())


def title(ax: Axes, text: str, **kwargs: Any) -> None:
    """An axes title at its fixed place (y = 1): matplotlib otherwise moves an unplaced title
    above any top tick labels, measuring the axes' tight box at every draw for it (18 such
    measurements per report); these figures have no top labels, and the PNGs are identical."""
    ax.set_title(text, y=1.0, **kwargs)


def no_data(ax: Axes, what: str) -> None:
    ax.text(0.5, 0.5, f"no {what} in the log", transform=ax.transAxes, ha="center", va="center")


def _mark_truncated(fig: Figure, log: LogData) -> None:
    if log.truncated:
        fig.text(0.99, 0.01, "log truncated", ha="right", va="bottom", color="red", fontsize=9)


def save_figure(fig: Figure, path: Path, log: LogData) -> str:
    _mark_truncated(fig, log)
    fig.savefig(path, dpi=_DPI)
    return path.name


def position_at(robot: RobotLog, t: float) -> tuple[float, float] | None:
    """[m] the robot's (best) position at the sample nearest to t, None without poses."""
    p = robot.best_pose
    if not len(p):
        return None
    k = int(np.clip(np.searchsorted(p.t, t), 0, len(p) - 1))
    if k > 0 and abs(p.t[k - 1] - t) < abs(p.t[k] - t):
        k -= 1
    return float(p.x[k]), float(p.y[k])


def graph_edges(log: LogData, xy: dict[int, tuple[float, float]]) -> list[tuple[int, int, float]]:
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


def arena_limits(log: LogData) -> tuple[tuple[float, float], tuple[float, float]] | None:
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


def set_arena(ax: Axes, log: LogData) -> None:
    lims = arena_limits(log)
    if lims is not None:
        ax.set_xlim(*lims[0])
        ax.set_ylim(*lims[1])
    ax.set_aspect("equal", adjustable="box")
    ax.grid(True, alpha=0.3)


def edge_width(psi: float) -> float:
    return 0.4 + 3.0 * min(psi, 1.0)
