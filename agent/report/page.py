"""The report's index.html: identification, checks, the summary table, the animation, every
plot with its caption, completeness and health, and the events.

Every number on the page goes through agent.report.numbers (rounded to what it means) and every
table is built from named columns: a nested value is never dumped as JSON text, which made the
recorder's accounting wider than the page (issue 18)."""

from __future__ import annotations

import html
from typing import Any

from fiedler.agent.log.reader import LogData
from fiedler.agent.report import numbers
from fiedler.agent.report.completeness import headline, rows_of
from fiedler.agent.report.figures import FIGURES
from fiedler.agent.report.summary import SUMMARY_COLUMNS, summary_lines, summary_rows
from fiedler.agent.report.verdict import missing_sn_text

EVENTS_SHOWN = 500
MISSING_SN_SHOWN = 6
"""Ranges of missing sequence numbers a table cell names (the rest: metrics.json)."""

# A long path, hash, message or list of numbers breaks inside its cell (td.w, code) instead of
# widening the table past the page; images scale down to the column.
_CSS = """
body { font-family: system-ui, sans-serif; max-width: 1100px; margin: 1.5em auto; padding: 0 1em;
       color: #222; line-height: 1.4; }
h1 { margin-bottom: 0.2em; } h2 { border-bottom: 1px solid #ddd; padding-bottom: 0.2em; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.92em; max-width: 100%; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
td.w { overflow-wrap: anywhere; }
th { background: #f3f3f3; } td.k, th.k { text-align: left; } td.k { font-family: monospace; }
.ok { color: #176117; font-weight: bold; } .bad { color: #b00020; font-weight: bold; }
.na { color: #777; } figure { margin: 1em 0 2em 0; } img { max-width: 100%; height: auto; }
figcaption { color: #555; font-size: 0.92em; } .lines { font-family: monospace; }
code { overflow-wrap: anywhere; }
"""


def _h(v: Any) -> str:
    return html.escape(numbers.plain(v))


def _check_cell(v: Any, good: bool) -> str:
    if v is None:
        return '<td class="na">n/a</td>'
    return f'<td class="{"ok" if good else "bad"}">{_h(v)}</td>'


def _table(head: list[str], rows: list[list[str]], align: str = "l") -> str:
    """A table of text cells (already formatted). `align` gives each column l (left), r (right)
    or w (left, and may break anywhere: hashes, messages, lists of numbers); its last letter
    holds for the columns after. Only w columns break inside a word, so a number or a topic
    stays on one line and the table still fits the page."""
    cls = {"l": " class=k", "r": "", "w": " class='k w'"}

    def cell(tag: str, a: str, c: str) -> str:
        if a == "r" and tag == "td":  # a number and its unit stay on one line: "78.8 %"
            c = c.replace(" ", "\u00a0").replace("\u2009", "\u202f")
        return f"<{tag}{cls[a]}>{html.escape(c)}</{tag}>"

    def cells(tag: str, row: list[str]) -> str:
        return "".join(cell(tag, align[i:i + 1] or align[-1], c) for i, c in enumerate(row))

    body = "".join(f"<tr>{cells('td', r)}</tr>" for r in rows)
    return f"<table><tr>{cells('th', head)}</tr>{body}</table>"


def _provenance(metrics: dict[str, Any]) -> str:
    rows = [
        [k, numbers.utc(v) if k.endswith("_utc") else numbers.plain(v)]
        for k, v in (metrics.get("provenance") or {}).items()
    ]
    return _table(["key", "value"], rows, "lw")


def _checks(metrics: dict[str, Any]) -> list[str]:
    parts = ["<table><tr><th class=k>check</th><th>value</th></tr>"]
    for k, v in (metrics.get("checks") or {}).items():
        # `truncated` is the one check where True is bad.
        cell = _check_cell(v, v is False if k == "truncated" else v is True)
        parts.append(f'<tr><td class="k">{_h(k)}</td>{cell}</tr>')
    parts.append("</table>")
    return parts


def _animation(anim: dict[str, Any] | None) -> str:
    if not anim:
        return ""
    still = anim.get("still_spans") or []
    skipped = ""
    if still:
        spans = ", ".join(f"{a:.1f}–{b:.1f} s" for a, b in still)
        skipped = f" Nothing moved over {spans}: shown as one held frame each, marked on it."
    return (
        f"<h2>The run</h2><figure><img src='{_h(anim['file'])}' alt='animation' "
        f"width='{_h(anim.get('width_px'))}'><figcaption>{_h(anim['frames'])} frames at "
        f"{_h(anim['fps'])} fps over the run: robots, their trails, their goals (★ in each "
        f"robot's colour) and the communication graph (edge width ∝ ψ); each frame shows its "
        f"time and the true λ2.{html.escape(skipped)}</figcaption></figure>"
    )


def _completeness(metrics: dict[str, Any]) -> list[str]:
    """The one completeness story: the headline, how it was counted, and every stream."""
    comp = metrics.get("completeness") or {}
    head = headline(comp)
    parts = ["<h2>Log completeness and runtime health</h2>",
             f"<p>{html.escape(head or 'The log holds no frame-stamped records.')}</p>"]
    startup = comp.get("startup") or {}
    span = comp.get("counted_span_s")
    dmg = comp.get("damage")
    facts = [
        ["counted by", str(comp.get("method", numbers.NONE))],
        ["counted span", f"{span[0]:.2f}–{span[1]:.2f} s" if span else
         "each stream from its first to its last record"],
        ["start-up (until every channel published)",
         f"{numbers.seconds(startup.get('duration_s'))} (last: "
         f"{startup.get('last') or numbers.NONE})"],
        ["threshold per stream", numbers.percent(comp.get("threshold"))],
        ["log ends at", f"{numbers.seconds(comp.get('t_end_s'))} of "
         f"{numbers.seconds(comp.get('duration_s'))}"
         + ("" if comp.get("covers_duration", True) else " (short)")],
        ["truncated", str(comp.get("truncated"))],
        ["damage", "none" if not dmg else f"{dmg['chunks_lost']} chunk(s) lost"],
    ]
    parts.append(_table(["", ""], facts, "lw"))
    rows = rows_of(comp)
    if rows:
        seq = comp.get("basis") == "sequence numbers"
        head_row = ["stream", "robot / process", "expected", "recorded", "recovered",
                    "missing", "held"] + (["missing sequence numbers"] if seq else [])
        table = []
        for r in rows:
            row = [r["topic"], r["robot"], numbers.count(r["expected"]),
                   numbers.count(r["recorded"]), numbers.count(r["recovered"]),
                   numbers.count(r["missing"]), numbers.percent(r["fraction"])]
            if seq:
                row.append(r.get("note") or
                           missing_sn_text(r.get("missing_sn") or [], MISSING_SN_SHOWN) or "—")
            table.append(row)
        parts.append(_table(head_row, table, "llrrrrrw"))
    h = metrics.get("health") or {}
    parts.append(
        f"<p>Runtime health: {numbers.count(h.get('status_records') or 0)} status records; "
        f"largest peer message age {_h(h.get('msg_age_frames_max'))} frames; slowest agent "
        f"tick {html.escape(numbers.ms(h.get('tick_ms_max')))}.</p>"
    )
    return parts


def _events(log: LogData | None) -> list[str]:
    if log is None or not log.events:
        return []
    rows = [
        [f"{e.t:.2f}", e.kind, numbers.plain(e.robot_id), e.message]
        for e in log.events[:EVENTS_SHOWN]
    ]
    parts = ["<h2>Events</h2>", _table(["t [s]", "kind", "robot", "message"], rows, "rlrw")]
    if len(log.events) > EVENTS_SHOWN:
        parts.append(f"<p>… and {len(log.events) - EVENTS_SHOWN} more.</p>")
    return parts


def render_html(metrics: dict[str, Any], log: LogData | None = None) -> str:
    """index.html: identification, checks, the summary table, the animation, every plot with
    a caption, completeness and health, and the events (when `log` is given)."""
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        "<meta name='viewport' content='width=device-width, initial-scale=1'>",
        f"<title>fiedler report — {_h(metrics.get('experiment'))}</title>",
        f"<style>{_CSS}</style></head><body>",
        f"<h1>{_h(metrics.get('experiment'))}</h1>",
        f"<p>log <code>{_h(metrics.get('log'))}</code> ({_h(metrics.get('source'))}), "
        f"{numbers.count(metrics.get('message_count') or 0)} messages, t_end "
        f"{numbers.seconds(metrics.get('t_end_s', 0.0))}"
        f"{' — <span class=bad>TRUNCATED</span>' if metrics.get('truncated') else ''}. "
        "Numbers: <a href='metrics.json'>metrics.json</a>.</p>",
        "<h2>Provenance</h2>",
        _provenance(metrics),
        "<h2>Checks</h2>",
        *_checks(metrics),
        "<h2>Summary</h2>",
        _table(list(SUMMARY_COLUMNS), [list(r) for r in summary_rows(metrics)], "r"),
        "<p class='lines'>" + "<br>".join(html.escape(x) for x in summary_lines(metrics))
        + "</p>",
        _animation(metrics.get("animation")),
    ]
    for name in metrics.get("plots", []):
        caption = FIGURES.get(name)
        if caption is None and name.startswith("no_goal_robot_"):
            caption = "A robot without a goal: how far it moved and when λ2 fell below ᾱ."
        parts.append(
            f"<h2>{_h(name.removesuffix('.png').replace('_', ' '))}</h2><figure>"
            f"<img src='{_h(name)}' alt='{_h(name)}'><figcaption>{_h(caption)}</figcaption>"
            "</figure>"
        )
    parts += _completeness(metrics)
    parts += _events(log)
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
