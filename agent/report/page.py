"""The report's index.html: identification, checks, the summary table, the animation, every
plot with its caption, completeness and health, and the events."""

from __future__ import annotations

import html
import json
from typing import Any

from fiedler.agent.log.reader import LogData
from fiedler.agent.report.figures import FIGURES
from fiedler.agent.report.summary import SUMMARY_COLUMNS, summary_lines, summary_rows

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
