"""The report's animation.gif: robots, trails, the ψ-weighted graph, goals, time and λ2.

matplotlib draws what never changes (axes, grid, each goal's ★ and id in its robot's colour)
once; Pillow draws what moves (trails, robots, edges, the time and λ2) straight onto palette
images, so a frame costs a few line and text calls and no per-frame render or colour
quantization. A span in which nothing moves is one held frame that says so, wherever it comes
(a release hold, a robot parked at its goal): the playing time goes to motion.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from fiedler.agent.log.reader import LogData
from fiedler.agent.report.drawing import (
    arena_limits,
    edge_width,
    graph_edges,
    new_figure,
    robot_colors,
    set_arena,
)

if TYPE_CHECKING:
    from PIL import Image

ANIMATION_MAX_FRAMES = 150
"""Cap on the GIF's frames (spread over the run's motion) so the report stays fast."""
ANIMATION_SECONDS = 12.0
"""[s] playing time of the moving frames at most (a 40 s run plays faster than real time)."""
ANIMATION_PX = 720
"""[px] width of the GIF; its height follows the arena's shape."""
ANIMATION_MIN_PX = 600
"""[px] the GIF is never less tall than this."""
STILL_MIN_S = 1.0
"""[s] a span at least this long in which no robot moves by STILL_PX becomes one held frame."""
STILL_PX = 0.5
"""[px] movement below half a pixel does not show, so it does not count as moving."""
HOLD_MS = 1200
"""[ms] a held (still) frame stays on screen, long enough to read what it says."""
_DPI = 100
_FONT_PX = 15


def _rgb(c: Any) -> tuple[int, int, int]:
    return int(round(255 * c[0])), int(round(255 * c[1])), int(round(255 * c[2]))


def _still_spans(t: np.ndarray, px: np.ndarray) -> list[tuple[int, int]]:
    """[(i, j)] index spans of `t` (at least STILL_MIN_S long) over which no robot's pixel
    position moves STILL_PX from where it was at i; px is (T, robots, 2)."""
    spans = []
    i = 0
    for k in range(1, len(t)):
        if np.max(np.abs(px[k] - px[i])) >= STILL_PX:
            if t[k - 1] - t[i] >= STILL_MIN_S:
                spans.append((i, k - 1))
            i = k
    if len(t) and t[-1] - t[i] >= STILL_MIN_S:
        spans.append((i, len(t) - 1))
    return spans


def _pixel_steps(px: np.ndarray) -> np.ndarray:
    """Indices of the points of a path, each at least a pixel from the one kept before it."""
    keep = [0] if len(px) else []
    last = px[0] if len(px) else None
    for k in range(1, len(px)):
        if abs(px[k, 0] - last[0]) >= 1.0 or abs(px[k, 1] - last[1]) >= 1.0:
            keep.append(k)
            last = px[k]
    return np.array(keep, dtype=np.int64)


def _frame_times(t0: float, t1: float, still: list[tuple[float, float]], rate_hz: float
                 ) -> list[tuple[float, float | None]]:
    """(t, end of its still span or None) per frame: one frame per still span, the rest evenly
    spread over the moving time (at most one per logged frame), the last at t1."""
    moving: list[tuple[float, float]] = []
    at = t0
    for a, b in still:
        if a > at:
            moving.append((at, a))
        at = b
    if t1 > at:
        moving.append((at, t1))
    total = sum(b - a for a, b in moving)
    n = int(min(ANIMATION_MAX_FRAMES - len(still), max(2, round(total * rate_hz) + 1)))
    u = np.linspace(0.0, total, n) if total > 0 else np.zeros(0)
    frames: list[tuple[float, float | None]] = [(a, b) for a, b in still]
    edges = np.cumsum([0.0] + [b - a for a, b in moving])
    for x in u:
        s = min(int(np.searchsorted(edges, x, side="right")) - 1, len(moving) - 1)
        frames.append((moving[s][0] + float(x - edges[s]), None))
    if not frames:  # nothing logged: the first and the last moment, as any run has
        frames = [(t0, None), (t1, None)]
    return sorted(frames, key=lambda f: (f[0], f[1] is not None))


def background(log: LogData, colors: dict[int, Any]
                ) -> tuple[Image.Image, Any, tuple[float, float]]:
    """The static part, rendered once: arena, grid, axes and each goal in its robot's colour
    with its id. Returns the RGB image, the axes' data → display transform and the pixel at
    which the frame's time and λ2 go (the axes' top left corner)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from PIL import Image

    cfg = log.config
    # As tall as the arena is for the width, so the equal-aspect axes leave no empty band.
    lims = arena_limits(log)
    aspect = 1.0 if lims is None else (lims[1][1] - lims[1][0]) / (lims[0][1] - lims[0][0])
    axes_w = 0.87 * ANIMATION_PX
    height = int(np.clip(axes_w * aspect + 90, ANIMATION_MIN_PX, 1.5 * ANIMATION_PX))
    fig = new_figure(figsize=(ANIMATION_PX / _DPI, height / _DPI), dpi=_DPI)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.1, 55 / height, 0.87, 1 - 90 / height))
    for r in cfg.robots:
        if r.goal is None:
            continue
        c = colors.get(r.id, (0.4, 0.4, 0.4, 1.0))
        ax.plot(r.goal[0], r.goal[1], "*", color=c, ms=16, mec="black", mew=0.7, gid="goal")
        ax.annotate(str(r.id), r.goal, textcoords="offset points", xytext=(8, 6), color=c,
                    fontsize=10, fontweight="bold")
    set_arena(ax, log)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.text(0.1, 1 - 8 / height, f"{cfg.name}: robots, trails, goals ★ (each in its robot's "
             "colour), graph (width ∝ ψ)", fontsize=9, va="top")
    canvas.draw()
    image = Image.fromarray(np.asarray(canvas.buffer_rgba())[..., :3].copy())
    box = ax.get_window_extent()  # after the draw: the equal aspect has shrunk the axes
    return image, ax.transData, (float(box.x0) + 8.0, image.height - float(box.y1) + 6.0)


def frame_label(t: float, lambda2: float | None, still_until: float | None) -> str:
    """What every frame says: its time and the true λ2, and for a held frame how long nothing
    moves."""
    text = f"t = {t:5.2f} s" + ("" if lambda2 is None else f"    λ2 = {lambda2:.3f}")
    if still_until is not None:
        text += f"\nnothing moves until t = {still_until:.2f} s (held, not played)"
    return text


def _palette(background: Image.Image, exact: list[tuple[int, int, int]]) -> Image.Image:
    """The background on a palette that also holds every colour drawn later exactly."""
    from PIL import Image

    n = 256 - len(exact)
    bg = background.quantize(colors=n, method=Image.Quantize.MEDIANCUT)
    pal = (bg.getpalette() or [])[: 3 * n]
    pal += [0] * (3 * n - len(pal))
    for c in exact:
        pal += list(c)
    bg.putpalette(pal)
    return bg


def write_animation(log: LogData, path: Path) -> dict[str, Any]:
    """An animated GIF of the run, ANIMATION_PX square: robots, trails, the ψ-weighted graph,
    goals, and on every frame its time and the true λ2.

    Frames are spread evenly over the time something moves (≤ ANIMATION_MAX_FRAMES); each span
    of at least STILL_MIN_S with nothing moving is one held frame saying so. Returns the GIF's
    file name, frame count, fps of the moving frames, width and the still spans [s].
    """
    from matplotlib import font_manager
    from PIL import ImageDraw, ImageFont

    cfg = log.config
    colors = robot_colors(log)
    robots = {rid: r.best_pose for rid, r in log.robots.items() if len(r.best_pose)}
    ids = sorted(robots)
    t0 = min((float(p.t[0]) for p in robots.values()), default=0.0)
    t1 = max((float(p.t[-1]) for p in robots.values()), default=0.0)
    background_rgb, to_px, corner = background(log, colors)
    height = background_rgb.height

    def pixels(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        xy = to_px.transform(np.column_stack([x, y]))
        xy[:, 1] = height - xy[:, 1]
        return xy

    px = {rid: pixels(p.x, p.y) for rid, p in robots.items()}
    # Where every robot is on a grid of the logged frames (≤ 2000 of them), to find stillness.
    grid = np.linspace(t0, t1, int(min(2000, max(2, round((t1 - t0) * cfg.rate_hz) + 1))))
    at = {rid: np.clip(np.searchsorted(p.t, grid), 0, len(p) - 1) for rid, p in robots.items()}
    moved = np.stack([px[rid][at[rid]] for rid in ids], axis=1) if ids else np.zeros((0, 0, 2))
    still = [(float(grid[i]), float(grid[j])) for i, j in _still_spans(grid, moved)] if ids \
        else []
    frames = _frame_times(t0, t1, still, cfg.rate_hz)
    moving_s = (t1 - t0) - sum(b - a for a, b in still)
    n_moving = sum(1 for _, end in frames if end is None)
    # Play the moving frames in at most ANIMATION_SECONDS, never above 30 fps (browsers slow
    # down GIF frames shorter than 20 ms).
    fps = int(np.clip(round(n_moving / min(ANIMATION_SECONDS, max(moving_s, 1.0))), 1, 30))
    edge_rgb = (121, 173, 210)  # tab:blue at 60 % over white, as the plots draw edges
    exact = [(0, 0, 0), (255, 255, 255), edge_rgb] + [_rgb(colors[rid]) for rid in ids]
    base = _palette(background_rgb, exact)
    ink = {c: 256 - len(exact) + k for k, c in enumerate(exact)}
    font = ImageFont.truetype(font_manager.findfont("DejaVu Sans"), _FONT_PX)
    # A trail is drawn from its points a pixel apart: the same line, a fraction of the points.
    kept = {rid: _pixel_steps(px[rid]) for rid in ids}
    lam_t = log.fleet.t
    images = []
    durations = []
    for t, still_end in frames:
        cur = {rid: int(np.clip(np.searchsorted(robots[rid].t, t), 0, len(robots[rid]) - 1))
               for rid in ids}
        frame = base.copy()
        draw = ImageDraw.Draw(frame)
        xy = {rid: (float(robots[rid].x[cur[rid]]), float(robots[rid].y[cur[rid]]))
              for rid in ids}
        for i, j, psi in graph_edges(log, xy):
            a, b = px[i][cur[i]], px[j][cur[j]]
            draw.line([tuple(a), tuple(b)], fill=ink[edge_rgb],
                      width=max(1, round(edge_width(psi) * _DPI / 72)))
        for rid in ids:
            k = cur[rid]
            idx = kept[rid][: int(np.searchsorted(kept[rid], k, side="right"))]
            trail = px[rid][np.append(idx, k)]
            trail = trail[np.isfinite(trail).all(axis=1)]
            if len(trail) > 1:  # a flat list of numbers: Pillow's cheapest argument
                draw.line(trail.ravel().tolist(), fill=ink[_rgb(colors[rid])], width=2)
        for rid in ids:
            x, y = px[rid][cur[rid]]
            if not (np.isfinite(x) and np.isfinite(y)):
                continue
            draw.ellipse((x - 6, y - 6, x + 6, y + 6), fill=ink[_rgb(colors[rid])],
                         outline=ink[(0, 0, 0)])
        lam = None
        if len(lam_t):
            lam = float(log.fleet.lambda2[int(np.clip(np.searchsorted(lam_t, t), 0,
                                                      len(lam_t) - 1))])
        text = frame_label(t, lam, still_end)
        box = draw.multiline_textbbox(corner, text, font=font)
        draw.rectangle((box[0] - 4, box[1] - 3, box[2] + 4, box[3] + 3), fill=ink[(255, 255, 255)])
        draw.multiline_text(corner, text, font=font, fill=ink[(0, 0, 0)])
        images.append(frame)
        durations.append(HOLD_MS if still_end is not None else round(1000 / fps))
    images[0].save(path, save_all=True, append_images=images[1:], duration=durations, loop=0,
                   optimize=False)
    return {"file": path.name, "frames": len(images), "fps": fps, "width_px": background_rgb.width,
            "still_spans": [[a, b] for a, b in still]}
