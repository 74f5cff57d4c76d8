"""Where the time of `fiedler report` goes: reading the log, the metrics, each plot, the GIF.

    .venv/bin/python bench/report.py out/formation.mcap   # after `fiedler simulate` of formation

Prints a markdown table of CPU seconds (process time, which a loaded machine inflates less than
wall time) and wall seconds per stage. Nothing here is asserted by a test.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from fiedler.agent.log.reader import read_log
from fiedler.agent.report.animation import write_animation
from fiedler.agent.report.drawing import save_figure
from fiedler.agent.report.figures import build_figures
from fiedler.agent.report.metrics import compute_metrics
from fiedler.agent.report.page import render_html


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path)
    args = ap.parse_args()
    rows: list[tuple[str, float, float]] = []

    def stage(name: str, fn, *a):  # type: ignore[no-untyped-def]
        c, w = time.process_time(), time.perf_counter()
        out = fn(*a)
        rows.append((name, time.process_time() - c, time.perf_counter() - w))
        return out

    log = stage("read_log", read_log, args.log)
    metrics = stage("compute_metrics", compute_metrics, log)
    figs = stage("build figures", build_figures, log, metrics)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        for name, fig in figs.items():
            stage(f"save {name}", save_figure, fig, out / name, log)
        anim = stage("animation.gif", write_animation, log, out / "animation.gif")
        stage("index.html", render_html, {**metrics, "plots": list(figs)}, log)
    print(f"{args.log}: {log.message_count} messages; GIF {anim['frames']} frames\n")
    print("| stage | CPU [s] | wall [s] |\n|---|---|---|")
    for name, cpu, wall in rows:
        print(f"| {name} | {cpu:.2f} | {wall:.2f} |")
    print(f"| **total** | {sum(r[1] for r in rows):.2f} | {sum(r[2] for r in rows):.2f} |")


if __name__ == "__main__":
    main()
