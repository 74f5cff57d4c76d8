"""The report people read: index.html with every plot and the animation, and plots that hold
the data they claim (checked on the figures' artists, not on file sizes).

Uses the synthetic log of test_report.py (answers known, see its docstring): 10 Hz for 10 s,
robots 1, 2 with goals, robot 3 without; v = 0.2 m/s while moving; β2 = −0.1 · id · λ2;
2 neighbours until frame 50, then 1.
"""

from __future__ import annotations

import html.parser
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fiedler.agent.core.graph import weight_matrix
from fiedler.agent.log.reader import read_log
from fiedler.agent.log.writer import LogWriter
from fiedler.agent.report.animation import ANIMATION_MAX_FRAMES
from fiedler.agent.report.figures import build_figures, key_moments
from fiedler.agent.report.metrics import compute_metrics
from fiedler.agent.report.summary import SUMMARY_COLUMNS, summary_rows
from fiedler.agent.report.write import write_report
from matplotlib.lines import Line2D
from PIL import Image
from test_report import config, lambda2, write_log


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, dict[str, Any], Path]:
    base = tmp_path_factory.mktemp("pages")
    write_log(base / "run.mcap")
    log = read_log(base / "run.mcap")
    out = base / "report"
    metrics = write_report(log, out)
    return log, metrics, out


class _Refs(html.parser.HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.imgs: list[str] = []
        self.links: list[str] = []
        self.text: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        if tag == "img" and a.get("src"):
            self.imgs.append(str(a["src"]))
        if tag == "a" and a.get("href"):
            self.links.append(str(a["href"]))

    def handle_data(self, data: str) -> None:
        self.text.append(data)


def test_index_html_shows_every_plot_the_animation_and_the_summary(synthetic) -> None:
    _, m, out = synthetic
    page = (out / "index.html").read_text(encoding="utf-8")
    refs = _Refs()
    refs.feed(page)
    assert refs.imgs == ["animation.gif", *m["plots"]]
    for src in refs.imgs:
        assert (out / src).is_file() and (out / src).stat().st_size > 5_000, src
    assert "metrics.json" in refs.links
    text = " ".join(refs.text)
    for col in SUMMARY_COLUMNS:  # units survive into the page
        assert col in text
    for row in summary_rows(m):
        assert all(cell in text for cell in row)
    # the checks table says what failed (robot 3 overestimates for 3 s > 2 s)
    assert re.search(r'estimator_overestimate_within_2s</td>\s*<td class="bad">False', page)
    assert "git_revision" in text and "start_time_utc" in text


def test_animation_is_a_subsampled_gif_of_the_run(synthetic, tmp_path: Path) -> None:
    _, m, out = synthetic
    gif = Image.open(out / "animation.gif")
    assert gif.format == "GIF"
    # every logged frame but the 20 before the release at 2.0 s, held as one (test_report_story)
    assert gif.n_frames == m["animation"]["frames"] == 1 + 81
    assert gif.size[0] >= 600
    first = np.asarray(gif.convert("RGB"))
    gif.seek(gif.n_frames - 1)
    last = np.asarray(gif.convert("RGB"))
    assert (first != last).any()  # the robots moved between the first and the last frame
    # A long log is subsampled to the cap.
    cfg = config().with_overrides(rate_hz=100.0, duration_s=20.0)
    path = tmp_path / "long.mcap"
    with LogWriter(path, cfg, source="simulate") as w:
        for n in range(2001):
            for rid, y in ((1, 0.0), (2, 1.0), (3, 2.0)):
                w.pose(n / 100.0, rid, 0.0005 * n, y, 0.0, truth=True)
    m2 = write_report(path, tmp_path / "long")
    assert Image.open(tmp_path / "long" / "animation.gif").n_frames == ANIMATION_MAX_FRAMES
    assert m2["animation"]["frames"] == ANIMATION_MAX_FRAMES


def _lines(ax: Any) -> list[Line2D]:
    return [ln for ln in ax.get_lines() if len(ln.get_xdata())]


def _hlines(ax: Any) -> set[float]:
    out = set()
    for ln in ax.get_lines():
        y = np.asarray(ln.get_ydata(), dtype=float)
        if len(y) == 2 and y[0] == y[1] and list(ln.get_xdata()) == [0, 1]:
            out.add(round(float(y[0]), 9))
    return out


def test_commands_plot_shows_v_and_omega_against_their_limits(synthetic) -> None:
    log, m, _ = synthetic
    fig = build_figures(log, m)["commands.png"]
    ax_v, ax_w = fig.axes
    lim = log.config.limits
    assert _hlines(ax_v) == {lim.v_max, -lim.v_max}
    assert _hlines(ax_w) == {lim.omega_max, -lim.omega_max}
    series = {ln.get_label(): ln for ln in _lines(ax_v) if ln.get_label().startswith("robot")}
    assert set(series) == {"robot 1", "robot 2", "robot 3"}
    np.testing.assert_allclose(series["robot 1"].get_ydata(), log.robots[1].command.v)
    assert "[m/s]" in ax_v.get_ylabel() and "[rad/s]" in ax_w.get_ylabel()
    r1 = m["robots"]["1"]
    assert r1["v_abs_max_mps"] == pytest.approx(0.2) and r1["v_max_mps"] == lim.v_max


def test_estimator_error_is_absolute_and_on_a_log_axis(synthetic) -> None:
    log, m, _ = synthetic
    ax = build_figures(log, m)["estimator_error.png"].axes[0]
    assert ax.get_yscale() == "log"
    series = {ln.get_label(): ln for ln in _lines(ax) if ln.get_label().startswith("robot")}
    t = np.asarray(series["robot 2"].get_xdata())
    # robot 2 estimates 1.1 λ2: its error is 0.1 λ2
    np.testing.assert_allclose(series["robot 2"].get_ydata(), [0.1 * lambda2(x) for x in t])
    # robot 1 is exact: drawn at the floor, not dropped
    assert np.all(np.asarray(series["robot 1"].get_ydata()) > 0)


def test_beta2_and_neighbour_count_come_from_the_diagnostics(synthetic) -> None:
    log, m, _ = synthetic
    ax_b, ax_n = build_figures(log, m)["beta2_neighbors.png"].axes
    beta = {ln.get_label(): ln for ln in _lines(ax_b) if ln.get_label().startswith("robot")}
    t = np.asarray(beta["robot 3"].get_xdata())
    np.testing.assert_allclose(beta["robot 3"].get_ydata(), [-0.3 * lambda2(x) for x in t])
    counts = [np.asarray(ln.get_ydata()) for ln in _lines(ax_n)]
    assert len(counts) == 3 and all(set(c.tolist()) == {1.0, 2.0} for c in counts)


def test_graph_snapshots_at_start_min_lambda2_release_and_end(synthetic) -> None:
    log, m, _ = synthetic
    fig = build_figures(log, m)["graph_snapshots.png"]
    moments = key_moments(log, m)
    assert [label for label, _ in moments] == ["start", "release", "min λ2", "end"]
    assert [t for _, t in moments] == pytest.approx([0.0, 2.0, 6.0, 10.0])
    c = log.config.control
    for ax, (label, t) in zip(fig.axes, moments, strict=True):
        assert ax.get_title().startswith(f"{label}: t = {t:.2f} s")
        robots = [ln for ln in ax.get_lines() if ln.get_gid() == "robot"]
        edges = [ln for ln in ax.get_lines() if ln.get_gid() == "edge"]
        xy = np.array([[ln.get_xdata()[0], ln.get_ydata()[0]] for ln in robots])
        w = weight_matrix(xy, c.rho1, c.rho2)
        assert len(robots) == 3
        assert len(edges) == int(np.count_nonzero(np.triu(w, 1) > 0))
        expect_x = [min(max(0.2 * (t - 2.0), 0.0), 1.0)] * 2  # robots 1, 2 (truth)
        np.testing.assert_allclose(sorted(xy[:2, 0]), expect_x, atol=1e-9)


def test_trajectories_plot_is_uncluttered(synthetic) -> None:
    """One r circle per robot (no ρ1/ρ2 circles), the final graph, labels clear of markers."""
    log, m, _ = synthetic
    ax = build_figures(log, m)["trajectories.png"].axes[0]
    r = log.config.control.r
    circles = []
    for ln in ax.get_lines():
        x, y = np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float)
        if len(x) > 50 and np.allclose(x[0], x[-1]) and np.allclose(y[0], y[-1]):
            circles.append(float(np.mean(np.hypot(x - x.mean(), y - y.mean()))))
    assert len(circles) == 3 and circles == pytest.approx([r] * 3, rel=0.02)
    assert any(ln.get_gid() == "final-edge" for ln in ax.get_lines())
    labels = [a for a in ax.texts if a.get_text() in {"1", "2", "3"}]
    assert len(labels) == 3
    for a in labels:
        # offset of at least 10 points from the start marker (marker radius ≈ 3.5 points)
        assert math.hypot(*a.xyann) >= 10.0
    legend = " ".join(t.get_text() for t in ax.get_legend().get_texts())
    assert "ρ2 = 2.3 m" in legend and "r = 0.4 m" in legend


def test_completeness_counts_missing_frames(tmp_path: Path) -> None:
    """Drop 10 poses of robot 2: that channel alone misses 10 frames; no channel is logged
    without estimator records at all, so none is counted (not a loss: not in this layout)."""
    cfg = config()
    path = tmp_path / "gaps.mcap"
    with LogWriter(path, cfg, source="simulate") as w:
        for n in range(101):
            t = n / 10.0
            for rid, y in ((1, 0.0), (2, 1.0), (3, 2.0)):
                if not (rid == 2 and 40 <= n < 50):
                    w.pose(t, rid, 0.0, y, 0.0)
                w.command(t, rid, 0.0, 0.0)
            w.fleet(t, 1.0, 1.0, 1.0, (1, 2))
    log = read_log(path)
    m = compute_metrics(log)
    c = m["completeness"]
    assert c["basis"] == "frames" and c["counted_span_s"] == [0.0, 10.0]
    pose2 = c["channels"]["pose"]["2"]
    assert (pose2["expected"], pose2["recorded"], pose2["missing"]) == (101, 91, 10)
    assert c["channels"]["pose"]["1"]["missing"] == 0
    assert c["channels"]["command"]["2"]["missing"] == 0
    assert "estimator" not in c["channels"]
    assert c["min_fraction"] == pytest.approx(91 / 101) and c["worst"] == "/robots/2/pose"
    assert m["checks"]["log_complete"] is False
    ax = build_figures(log, m)["health.png"].axes[0]
    assert "90.0 %" in [t.get_text() for t in ax.texts if t.get_gid() == "cell"]


def test_completeness_expects_a_state_every_state_every_frames_in_a_run(tmp_path: Path) -> None:
    """A run with state_every 2 logs the states the agents sent, one every 2nd frame: the
    estimator channel is complete with half the frames, and a gap in it still shows."""
    cfg = config().model_copy(update={"state_every": 2})
    path = tmp_path / "run.mcap"
    with LogWriter(path, cfg, source="run") as w:
        for n in range(101):
            t = n / 10.0
            for rid, y in ((1, 0.0), (2, 1.0), (3, 2.0)):
                w.pose(t, rid, 0.0, y, 0.0)
                w.command(t, rid, 0.0, 0.0)
                if n % 2 == 0 and not (rid == 3 and 40 <= n < 60):
                    w.estimator(t, rid, (0.0,) * 5, 1.0, False)
            w.fleet(t, 1.0, 1.0, 1.0, (1, 2))
    c = compute_metrics(read_log(path))["completeness"]
    assert c["basis"] == "frames" and c["method"] == "frames (no recorder accounting)"
    est = c["channels"]["estimator"]
    assert (est["1"]["recorded"], est["1"]["expected"], est["1"]["missing"]) == (51, 51, 0)
    assert (est["3"]["recorded"], est["3"]["expected"], est["3"]["missing"]) == (41, 51, 10)
    assert c["min_fraction"] == pytest.approx(41 / 51)
    assert c["complete"] is False  # no recorder accounting: a run log cannot show it is whole


def test_a_log_without_data_still_gets_a_whole_report(tmp_path: Path) -> None:
    """A recorder that stopped before the first frame: every page part is there and says so."""
    with LogWriter(tmp_path / "empty.mcap", config(), source="run"):
        pass
    m = write_report(tmp_path / "empty.mcap", tmp_path / "rep")
    assert (tmp_path / "rep" / "index.html").is_file()
    assert all((tmp_path / "rep" / name).is_file() for name in m["plots"])
    assert 1 <= m["animation"]["fps"] <= 30 and m["animation"]["frames"] == 2
    assert m["completeness"]["channels"] == {} and m["completeness"]["min_fraction"] is None
    assert m["health"]["tick_ms_max"] is None
    figs = build_figures(read_log(tmp_path / "empty.mcap"), m)
    said = [t.get_text() for t in figs["commands.png"].axes[0].texts]
    assert said == ["no commands in the log"]
