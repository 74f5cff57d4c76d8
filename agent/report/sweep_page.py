"""The page of a parameter sweep (`fiedler sweep`): index.html with the summary table and
sweep.png, the minimum λ2, the closest pair and the final formation error of every run, one
column per parameter cell, one dot per seed (red crosses: runs whose verdict failed).

It reads the rows summary.csv holds and nothing else, so the page written after a Ctrl-C shows
the runs that finished, the same as the CSV.
"""

from __future__ import annotations

import html
import math
from pathlib import Path
from typing import Any

from fiedler.agent.report import numbers
from fiedler.agent.report.drawing import title as axes_title

PLOT_NAME = "sweep.png"
PANELS = (
    ("lambda2_min", "min true λ2"),
    ("d_min_m", "closest pair [m]"),
    ("final_error_max_m", "final formation error, max [m]"),
)
_CSS = """
body { font-family: system-ui, sans-serif; max-width: 1200px; margin: 1.5em auto; padding: 0 1em;
       color: #222; line-height: 1.4; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.5em; text-align: right; }
th { background: #f3f3f3; } td.k { text-align: left; font-family: monospace; }
.ok { color: #176117; font-weight: bold; } .bad { color: #b00020; font-weight: bold; }
img { max-width: 100%; height: auto; } code { overflow-wrap: anywhere; }
"""


def _number(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def cell_label(row: dict[str, Any], keys: list[str]) -> str:
    return ", ".join(f"{k.rsplit('.', 1)[-1]}={row[k]}" for k in keys) or "(the config)"


def plot_sweep(rows: list[dict[str, Any]], keys: list[str], path: Path) -> bool:
    """sweep.png from the rows; False (nothing written) when no run finished with numbers."""
    from matplotlib.figure import Figure

    cells: list[str] = []
    members: dict[str, list[int]] = {}
    for i, r in enumerate(rows):
        label = cell_label(r, keys)
        if label not in members:
            cells.append(label)
        members.setdefault(label, []).append(i)
    # The seeds of one cell spread a little sideways, so that equal values stay countable.
    x: dict[int, float] = {}
    for c, label in enumerate(cells):
        idx = members[label]
        step = min(0.08, 0.6 / len(idx))
        for rank, i in enumerate(idx):
            x[i] = c + (rank - (len(idx) - 1) / 2) * step
    if not any(_number(r.get(k)) is not None for r in rows for k, _ in PANELS):
        return False
    many = len(cells) > 8  # then one rotated line per cell, else one line per key
    ticks = [c if many else c.replace(", ", "\n") for c in cells]
    w = min(18.0, max(8.0, 2.0 + 1.1 * len(cells)))
    bottom = 0.3 + (0.09 * max(map(len, cells)) if many else 0.2 * max(1, len(keys)))
    h = 6.6 + bottom
    fig = Figure(figsize=(w, h))
    axes = fig.subplots(len(PANELS), 1, sharex=True)
    for ax, (key, label) in zip(axes, PANELS, strict=True):
        for clean in (True, False):
            xs, ys = [], []
            for i, r in enumerate(rows):
                y = _number(r.get(key))
                if y is None or (r.get("verdict") == "clean") != clean:
                    continue
                xs.append(x[i])
                ys.append(y)
            if xs:
                ax.plot(xs, ys, "o" if clean else "x", color="tab:blue" if clean else "tab:red",
                        ms=5, ls="none", label="clean" if clean else "verdict failed")
        axes_title(ax, label, fontsize=9, loc="left")
        ax.grid(True, alpha=0.3)
        ax.tick_params(labelsize=8)
    axes[0].legend(fontsize=8, loc="best")
    axes[-1].set_xticks(range(len(cells)))
    axes[-1].set_xticklabels(ticks, rotation=90 if many else 0, fontsize=8)
    axes[-1].set_xlim(-0.5, len(cells) - 0.5)
    fig.subplots_adjust(left=0.8 / w, right=1 - 0.25 / w, top=1 - 0.35 / h, bottom=bottom / h,
                        hspace=0.3)
    fig.savefig(path, dpi=100)
    return True


def _cell(col: str, v: Any) -> str:
    if col == "verdict":
        cls = "ok" if v == "clean" else "bad"
        return f'<td class="k {cls}">{html.escape(str(v))}</td>'
    if col in ("run", "log") or (isinstance(v, str) and _number(v) is None):
        return f'<td class="k">{html.escape(numbers.plain(v if v != "" else None))}</td>'
    f = _number(v)
    return f"<td>{html.escape(numbers.plain(f if f is not None else v))}</td>"


def render_page(rows: list[dict[str, Any]], columns: list[str], keys: list[str], *,
                title: str, command: str, total: int, wall_s: float, interrupted: bool,
                plot: str | None) -> str:
    failed = sum(r.get("verdict") != "clean" for r in rows)
    state = (f"interrupted: {len(rows)} of {total} runs finished" if interrupted
             else f"{len(rows)} runs")
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "\n".join("<tr>" + "".join(_cell(c, r.get(c)) for c in columns) + "</tr>"
                     for r in rows)
    figure = (f'<figure><img src="{plot}" alt="sweep plots"><figcaption>Per parameter cell, '
              "one mark per seed: the minimum of the true λ2, the closest pair and the largest "
              "final distance of a robot to its goal.</figcaption></figure>") if plot else \
        "<p>No finished run to plot.</p>"
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>{_CSS}</style></head><body>
<h1>{html.escape(title)}</h1>
<p><code>{html.escape(command)}</code></p>
<p>{html.escape(state)}; <span class="{'bad' if failed else 'ok'}">{failed} not clean</span>;
{html.escape(numbers.seconds(wall_s))} wall time. Rows: <a href="summary.csv">summary.csv</a>.</p>
{figure}
<table><tr>{head}</tr>
{body}
</table></body></html>
"""


def write_sweep_page(out: Path, rows: list[dict[str, Any]], columns: list[str],
                     keys: list[str], *, title: str, command: str, total: int, wall_s: float,
                     interrupted: bool = False) -> Path:
    """index.html (and sweep.png when a run finished) in out; the page's path."""
    plot = PLOT_NAME if plot_sweep(rows, keys, out / PLOT_NAME) else None
    page = out / "index.html"
    page.write_text(render_page(rows, columns, keys, title=title, command=command, total=total,
                                wall_s=wall_s, interrupted=interrupted, plot=plot),
                    encoding="utf-8")
    return page
