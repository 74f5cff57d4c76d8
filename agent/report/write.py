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
    health.png                the share of its expected records each stream holds (the one
                              completeness figure, agent.report.completeness); agents' latency
    no_goal_robot_<id>.png    for each robot without a goal: displacement from its start and λ2
    animation.gif             the run, ≤ animation.ANIMATION_MAX_FRAMES frames over its motion
    metrics.json              the numbers (agent.report.metrics.compute_metrics)

and returns the metrics dict. Times are seconds of experiment time (t = 0 at frame 0), lengths
metres. What the numbers check is docs/maths.md §7 (C1 λ2 > 0, C2 d_min > r, C3 formation errors,
C5 the dragged robot, C7 estimator tracking). The parts: metrics (the numbers), figures and
drawing (the PNGs), animation (the GIF), page (index.html), summary (the table that `fiedler
simulate`, `fiedler report` and index.html share), completeness (how much of the log is there)
and numbers (how every figure shown is rounded).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from fiedler.agent.log.reader import LogData, read_log
from fiedler.agent.report.animation import write_animation
from fiedler.agent.report.drawing import save_figure
from fiedler.agent.report.figures import build_figures, plot_no_goal_robot
from fiedler.agent.report.metrics import compute_metrics
from fiedler.agent.report.page import render_html

logger = logging.getLogger(__name__)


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
        plots.append(save_figure(fig, out / name, data))
    plots += [
        plot_no_goal_robot(data, int(rid), out / f"no_goal_robot_{rid}.png", metrics)
        for rid in metrics["no_goal_robots"]
    ]
    metrics["plots"] = plots
    metrics["animation"] = write_animation(data, out / "animation.gif")
    (out / "metrics.json").write_text(
        json.dumps(metrics, indent=2, allow_nan=False) + "\n", encoding="utf-8"
    )
    (out / "index.html").write_text(render_html(metrics, data), encoding="utf-8")
    logger.info("report for %s written to %s", data.path, out)
    return metrics
