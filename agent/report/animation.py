"""The report's animation.gif: robots, trails, the ψ-weighted graph, goals, time and λ2."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from fiedler.agent.log.reader import LogData
from fiedler.agent.report.drawing import (
    edge_width,
    graph_edges,
    new_figure,
    robot_colors,
    set_arena,
)

ANIMATION_MAX_FRAMES = 150
"""Cap on the GIF's frames (subsampled evenly over the run) so the report stays fast."""
ANIMATION_SECONDS = 12.0
"""[s] playing time of the GIF at most (a 40 s run plays faster than real time)."""


def write_animation(log: LogData, path: Path) -> dict[str, Any]:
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
    colors = robot_colors(log)
    robots = {rid: r.best_pose for rid, r in log.robots.items() if len(r.best_pose)}
    t0 = min((float(p.t[0]) for p in robots.values()), default=0.0)
    t1 = max((float(p.t[-1]) for p in robots.values()), default=0.0)
    n = int(min(ANIMATION_MAX_FRAMES, max(2, round((t1 - t0) * cfg.rate_hz) + 1)))
    times = np.linspace(t0, t1, n)
    # Play in at most ANIMATION_SECONDS (faster than real time for long runs), never above
    # 30 fps (browsers slow down GIF frames shorter than 20 ms).
    fps = int(np.clip(round(n / min(ANIMATION_SECONDS, max(t1 - t0, 1.0))), 1, 30))
    fig = new_figure(figsize=(4.8, 4.8), dpi=64)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.13, 0.1, 0.84, 0.84))
    goals = [r.goal for r in cfg.robots if r.goal is not None]
    if goals:
        g = np.array(goals)
        ax.plot(g[:, 0], g[:, 1], "*", color="0.4", ms=10)
    set_arena(ax, log)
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
        segs = graph_edges(log, xy)
        edges.set_segments([[xy[i], xy[j]] for i, j, _ in segs])
        edges.set_linewidths([edge_width(psi) for _, _, psi in segs])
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
