"""The report tells one story (issue 18): the log's completeness is one figure, the same in the
summary, the terminal, health.png, the page's table and the `log_complete` check; every number
on the page is rounded to what it means; no table is a JSON dump; the animation is large,
colours each goal like its robot and holds still spans as one frame.

Logs are written here at 10 Hz for 10 s (robots 1, 2 with goals, robot 3 without, as in
test_report.py); only the parts under test are drawn, so the module stays fast.
"""

from __future__ import annotations

import html.parser
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fiedler.agent.log.reader import LogData, read_log
from fiedler.agent.log.writer import LogWriter
from fiedler.agent.report import animation
from fiedler.agent.report.drawing import robot_colors
from fiedler.agent.report.figures import build_figures
from fiedler.agent.report.metrics import compute_metrics
from fiedler.agent.report.page import render_html
from fiedler.agent.report.summary import summary_lines
from fiedler.agent.report.verdict import completeness_lines
from PIL import Image
from test_report import config

TICK_MS = 80.19258800004536
"""An agent's slowest tick as a status record carries it: the page must say 80.2 ms."""


class _Text(html.parser.HTMLParser):
    """The page's visible text (not its style sheet) and its table rows, as cell lists."""

    def __init__(self) -> None:
        super().__init__()
        self.text: list[str] = []
        self.rows: list[list[str]] = []
        self._skip = False
        self._cell = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self._skip = tag in ("style", "script")
        if tag == "tr":
            self.rows.append([])
        if tag in ("td", "th") and self.rows:
            self.rows[-1].append("")
            self._cell = True

    def handle_endtag(self, tag: str) -> None:
        self._skip = False
        self._cell = self._cell and tag not in ("td", "th")

    def handle_data(self, data: str) -> None:
        if self._skip:
            return
        data = data.replace("\u00a0", " ").replace("\u202f", "\u2009")
        self.text.append(data)
        if self._cell:
            self.rows[-1][-1] += data


def page_of(metrics: dict[str, Any], log: LogData) -> _Text:
    p = _Text()
    p.feed(render_html(metrics, log))
    return p


def sim_log(path: Path, late: int = 0, gap: range = range(0)) -> None:
    """In-process log; robot 3 publishes from frame `late` on; robot 2 has no pose in `gap`."""
    with LogWriter(path, config(), source="simulate") as w:
        for n in range(101):
            t = n / 10.0
            for rid, y in ((1, 0.0), (2, 1.0), (3, 2.0)):
                if rid == 3 and n < late:
                    continue
                x = min(max(0.2 * (t - 2.0), 0.0), 1.0) if rid != 3 else 0.0
                if not (rid == 2 and n in gap):
                    w.pose(t, rid, x, y, 0.0, truth=True)
                w.command(t, rid, 0.0, 0.0)
                w.estimator(t, rid, (0.0,) * 5, 1.5, t >= 2.0)
            w.fleet(t, 1.5, 1.0, 1.0, (1, 2))


def run_log(path: Path, recorded: int, expected: int = 10_000) -> None:
    """A `fiedler run`-like log: agents' status records and the recorder's accounting, in which
    robot 2's state stream holds `recorded` of `expected` records."""
    cfg = config()
    missing = expected - recorded
    with LogWriter(path, cfg, source="run") as w:
        for n in range(101):
            t = n / 10.0
            for rid, y in ((1, 0.0), (2, 1.0), (3, 2.0)):
                w.pose(t, rid, 0.0, y, 0.0)
                w.command(t, rid, 0.0, 0.0)
                if n % cfg.state_every == 0:
                    w.estimator(t, rid, (0.0,) * 5, 1.5, t >= 2.0)
                if n % 10 == 0:
                    w.status(t, f"agent-{rid}", {"msg_age_frames": 1.0,
                                                 "counters": {"tick_ms_max": TICK_MS}})
            w.fleet(t, 1.5, 1.0, 1.0, (1, 2))
        # every stream the fleet owes (agent.net.streams.expected_keys) held whole...
        whole = {"fiedler/t/mocap": "/robots/all/pose",
                 "fiedler/t/status/mocap": "/processes/mocap/status"}
        for rid in (1, 2, 3):
            whole[f"fiedler/t/agent/{rid}/out"] = f"/robots/{rid}/estimator"
            for proc in (f"agent-{rid}", f"bridge-{rid}"):
                whole[f"fiedler/t/status/{proc}"] = f"/processes/{proc}/status"
        streams = {key: {"topic": topic, "robot_id": None, "expected": 101, "recorded": 101,
                         "recovered": 0, "missing": 0, "missing_sn": []}
                   for key, topic in whole.items()}
        # ...but robot 2's states
        streams["fiedler/t/agent/2/out"] = {
            "topic": "/robots/2/estimator", "robot_id": 2, "expected": expected,
            "recorded": recorded, "recovered": 7, "missing": missing,
            "missing_sn": [[100, 100 + missing - 1]] if missing else [],
        }
        w.completeness({"method": "zenoh-ext source sequence numbers", "streams": streams,
                        "totals": {}})


def cells(metrics: dict[str, Any], log: LogData) -> list[str]:
    """The share written into each cell of health.png's completeness grid."""
    ax = build_figures(log, metrics)["health.png"].axes[0]
    return [t.get_text() for t in ax.texts if t.get_gid() == "cell"]


@pytest.mark.parametrize(("recorded", "shown", "complete"),
                         [(9986, "99.8 %", False), (9990, "99.9 %", True)])
def test_completeness_is_one_figure_everywhere(tmp_path: Path, recorded: int, shown: str,
                                               complete: bool) -> None:
    """99.86 % fails the 99.9 % threshold: every place says 99.8 % and the check fails; every
    place says 99.9 % of a stream that passes."""
    run_log(tmp_path / "run.mcap", recorded)
    log = read_log(tmp_path / "run.mcap")
    m = compute_metrics(log)
    comp = m["completeness"]
    assert comp["basis"] == "sequence numbers"
    assert comp["worst"] == "/robots/2/estimator"
    assert m["checks"]["log_complete"] is complete
    said = f"worst /robots/2/estimator {shown}"
    assert any(said in line for line in summary_lines(m))  # simulate, report, the page
    assert said in completeness_lines(comp)[0]  # run, report
    page = page_of(m, log)
    row = next(r for r in page.rows if r and r[0] == "/robots/2/estimator")
    assert row[2:7] == ["10\u2009000", f"{recorded // 1000}\u2009{recorded % 1000:03d}", "7",
                        str(10_000 - recorded), shown]
    checks = {r[0]: r[1] for r in page.rows if len(r) == 2}
    assert checks["log_complete"] == str(complete)
    assert said in " ".join(page.text)
    assert shown in cells(m, log)


def test_the_start_up_span_is_named_and_a_later_gap_still_counts(tmp_path: Path) -> None:
    """Robot 3's process starts at 1.0 s: the frames before are no loss (the older report
    called such a log 90 % complete); robot 2's ten lost poses after it are."""
    sim_log(tmp_path / "late.mcap", late=10)
    log = read_log(tmp_path / "late.mcap")
    m = compute_metrics(log)
    comp = m["completeness"]
    assert comp["basis"] == "frames"
    assert comp["startup"]["t_all_published_s"] == pytest.approx(1.0)
    assert comp["startup"]["last"].startswith("/robots/3/")
    assert comp["counted_span_s"] == [pytest.approx(1.0), pytest.approx(10.0)]
    assert comp["min_fraction"] == 1.0 and m["checks"]["log_complete"] is True
    assert "start-up 0.00–1.00 s" in summary_lines(m)[-1]

    sim_log(tmp_path / "gap.mcap", late=10, gap=range(40, 50))
    log = read_log(tmp_path / "gap.mcap")
    m = compute_metrics(log)
    row = m["completeness"]["channels"]["true_pose"]["2"]
    assert (row["expected"], row["recorded"], row["missing"]) == (91, 81, 10)
    assert m["checks"]["log_complete"] is False
    assert "worst /robots/2/true_pose 89.0 %" in summary_lines(m)[-1]
    assert "89.0 %" in cells(m, log)
    table = next(r for r in page_of(m, log).rows if r and r[0] == "/robots/2/true_pose")
    assert table[-1] == "89.0 %"


def test_every_number_on_the_page_is_rounded_and_no_table_is_a_dump(tmp_path: Path) -> None:
    run_log(tmp_path / "run.mcap", 9990)
    log = read_log(tmp_path / "run.mcap")
    m = compute_metrics(log)
    assert m["health"]["tick_ms_max"] == TICK_MS  # metrics.json keeps the precision
    text = " ".join(page_of(m, log).text)
    assert "slowest agent tick 80.2 ms" in text
    long_floats = re.findall(r"\d+\.\d{5,}", text)
    assert not long_floats, long_floats
    # the recorder's accounting, provenance and checks are tables of cells, not JSON text
    assert not re.search(r'[{\[]\s*"|":\s', text), re.search(r'.{40}[{\[]\s*".{40}', text)
    assert "missing_sn" not in text and "zenoh-ext source sequence numbers" in text


@pytest.fixture(scope="module")
def anim(tmp_path_factory: pytest.TempPathFactory) -> tuple[LogData, dict[str, Any], Path]:
    base = tmp_path_factory.mktemp("anim")
    sim_log(base / "run.mcap")
    log = read_log(base / "run.mcap")
    return log, animation.write_animation(log, base / "animation.gif"), base / "animation.gif"


def test_the_animation_is_large_and_colours_each_goal_like_its_robot(anim) -> None:
    log, info, path = anim
    gif = Image.open(path)
    assert gif.size[0] >= 600 and gif.size[1] >= 600
    assert info["width_px"] == gif.size[0]
    first = np.asarray(gif.convert("RGB")).astype(int)
    _, to_px, _ = animation.background(log, robot_colors(log))
    colors = robot_colors(log)
    seen = {}
    for r in log.config.robots:
        if r.goal is None:
            continue
        x, y = to_px.transform([r.goal])[0]
        px = first[int(round(gif.size[1] - y)), int(round(x))]
        want = np.array([round(255 * c) for c in colors[r.id][:3]])
        assert np.abs(px - want).max() <= 24, (r.id, px, want)
        seen[r.id] = tuple(px)
    assert len(set(seen.values())) == len(seen) == 2  # two goals, two colours, none grey


def test_the_animation_holds_a_still_span_as_one_frame_and_labels_every_frame(anim) -> None:
    """Nobody moves before the release at 2.0 s nor after the arrival at 7.0 s: one held frame
    each, and every logged frame between."""
    log, info, path = anim
    assert info["still_spans"] == [[pytest.approx(0.0), pytest.approx(2.0)],
                                   [pytest.approx(7.0), pytest.approx(10.0)]]
    gif = Image.open(path)
    assert gif.n_frames == info["frames"] == 2 + 51  # 2.0 .. 7.0 s at 10 Hz
    assert gif.info["duration"] == animation.HOLD_MS
    gif.seek(1)
    assert gif.info["duration"] < animation.HOLD_MS
    label = animation.frame_label(3.25, 1.5, None)
    assert "t =  3.25 s" in label and "λ2 = 1.500" in label
    assert "nothing moves until t = 2.00 s" in animation.frame_label(0.0, 1.5, 2.0)
    # the time and λ2 box changes from frame to frame (time goes on)
    _, _, (x, y) = animation.background(log, robot_colors(log))
    boxes = []
    for k in (1, 2):
        gif.seek(k)
        boxes.append(np.asarray(gif.convert("RGB"))[int(y): int(y) + 30, int(x): int(x) + 250])
    assert (boxes[0] != boxes[1]).any()
