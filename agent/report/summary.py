"""The summary table `fiedler simulate`, `fiedler report` and index.html share, from the metrics
(agent.report.metrics) alone: one function for all three, so they cannot disagree."""

from __future__ import annotations

from typing import Any

from fiedler.agent.report.completeness import headline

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
    lines = fleet_lines(metrics)
    head = headline(metrics.get("completeness"))
    if head:
        lines.append(head + (" (truncated)" if metrics.get("truncated") else ""))
    return lines


def fleet_lines(metrics: dict[str, Any]) -> list[str]:
    """Connectivity and the closest pair, from the true poses."""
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
    return lines


def print_summary(console: Any, metrics: dict[str, Any], title: str, *,
                  completeness: bool = True) -> None:
    """Print the summary table and fleet lines on a rich Console (units kept: no markup).
    completeness=False: without the log's line (`fiedler run` prints it with its gaps)."""
    from rich.markup import escape
    from rich.table import Table

    table = Table(title=escape(title))
    for col in SUMMARY_COLUMNS:
        table.add_column(escape(col), justify="right")
    for row in summary_rows(metrics):
        table.add_row(*(escape(c) for c in row))
    console.print(table)
    for line in summary_lines(metrics) if completeness else fleet_lines(metrics):
        console.print(line, markup=False, highlight=False)
