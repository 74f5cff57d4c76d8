"""A stream that never appears does not read as complete (issue 18, docs/decisions.md §33).

Sequence numbers count what a publisher published; a publisher that published nothing leaves no
numbers, so the recorder's accounting used to hold only what it heard and a run whose agent 3
never published anything passed `log_complete`. Now the streams the config's robots owe
(agent.net.streams.expected_keys) are in the recorder's record whether heard or not, the report
adds them to an older record that lacks them, and a stream never heard holds 0 and is named.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh
from e2e_support import plain_config
from fiedler.agent.config import load_config
from fiedler.agent.log.reader import read_log
from fiedler.agent.log.writer import LogWriter
from fiedler.agent.net import transport, wire
from fiedler.agent.net.streams import (
    NEVER_HEARD,
    StreamBook,
    declare_logged_publisher,
    expected_keys,
)
from fiedler.agent.report.completeness import headline
from fiedler.agent.report.figures import build_figures
from fiedler.agent.report.metrics import compute_metrics
from fiedler.agent.report.page import render_html
from fiedler.agent.report.verdict import completeness_lines
from fiedler.agent.runtime import recorder as rec_mod
from test_report import config
from test_report_story import sim_log

KEYS = wire.KeySpace("t")
THREE = Path(__file__).parent / "configs" / "runtime_three.yaml"


def owed(ns: str = "fiedler/t") -> set[str]:
    """What a run of robots 1-3 owes, written out: the rule under test, not its code."""
    out = {f"{ns}/mocap", f"{ns}/status/mocap"}
    for rid in (1, 2, 3):
        out |= {f"{ns}/agent/{rid}/out", f"{ns}/status/agent-{rid}", f"{ns}/status/bridge-{rid}"}
    return out


def test_the_config_fleet_owes_its_streams_and_families_extend_to_every_robot() -> None:
    assert set(expected_keys(KEYS, [1, 2, 3])) == owed()
    # one robot's true pose heard: a simulating backend owes every robot's
    with_truth = set(expected_keys(KEYS, [1, 2, 3], heard={"fiedler/t/sim/truth/2"}))
    assert with_truth == owed() | {f"fiedler/t/sim/truth/{r}" for r in (1, 2, 3)}
    # a virtual Create that joined owes its status and true pose, and so does every robot's
    joined = set(expected_keys(KEYS, [1, 2, 3], joined={"vcreate/1", "recorder/0"}))
    assert joined == with_truth | {f"fiedler/t/status/vcreate-{r}" for r in (1, 2, 3)}
    # a process outside the config's robots owes nothing
    assert set(expected_keys(KEYS, [1, 2, 3], joined={"agent/9"})) == owed()


def test_the_recorder_record_names_the_one_stream_it_never_heard() -> None:
    book = StreamBook()
    for key in sorted(owed() - {"fiedler/t/agent/3/out"}):
        for sn in range(5):
            book.seen(key, sn)
    rec = book.summary(KEYS, expect=expected_keys(KEYS, [1, 2, 3], book.heard()))
    row = rec["streams"]["fiedler/t/agent/3/out"]
    assert row["heard"] is False and row["note"] == NEVER_HEARD
    assert (row["topic"], row["robot_id"], row["recorded"]) == ("/robots/3/estimator", 3, 0)
    assert rec["never_heard"] == ["fiedler/t/agent/3/out"]
    assert rec["totals"]["never_heard"] == 1
    assert all(s["heard"] for k, s in rec["streams"].items() if k != "fiedler/t/agent/3/out")


def run_log(path: Path, record: str) -> None:
    """A `fiedler run`-like log of robots 1-3 (10 s at 10 Hz), whose recorder's accounting
    holds every owed stream whole ("whole"), lacks robot 3's outputs ("old": a recorder that
    listed only what it heard) or names them never heard ("new")."""
    cfg = config()
    with LogWriter(path, cfg, source="run") as w:
        for n in range(101):
            t = n / 10.0
            for rid, y in ((1, 0.0), (2, 1.0), (3, 2.0)):
                w.pose(t, rid, 0.0, y, 0.0)
                if rid != 3:
                    w.command(t, rid, 0.0, 0.0)
                    w.estimator(t, rid, (0.0,) * 5, 1.5, True)
            w.fleet(t, 1.5, 1.0, 1.0, (1, 2))
        book = StreamBook()
        for key in sorted(owed()):
            if record == "whole" or key != "fiedler/t/agent/3/out":
                for sn in range(101):
                    book.seen(key, sn)
        summary: dict[str, Any] = book.summary(KEYS)
        if record == "new":
            summary = book.summary(KEYS, expect=expected_keys(KEYS, cfg.robot_ids))
        if record == "old":  # as an older recorder wrote it: no `heard`, no `never_heard`
            summary.pop("never_heard")
            for s in summary["streams"].values():
                s.pop("heard")
        w.completeness(summary)


@pytest.mark.parametrize("record", ["old", "new"])
def test_a_robot_never_heard_fails_log_complete_and_is_named(tmp_path: Path, record: str) -> None:
    run_log(tmp_path / "run.mcap", record)
    log = read_log(tmp_path / "run.mcap")
    m = compute_metrics(log)
    comp = m["completeness"]
    row = comp["channels"]["estimator"]["3"]
    assert (row["recorded"], row["fraction"], row["note"]) == (0, 0.0, NEVER_HEARD)
    assert comp["never_heard"] == ["/robots/3/estimator"]
    assert "/robots/3/estimator" in comp["streams_below_threshold"]
    assert m["checks"]["log_complete"] is False and "log_complete" in m["verdict"]["failed"]
    assert "/robots/3/estimator" in m["verdict"]["reasons"]["log_complete"]
    assert "never heard: /robots/3/estimator" in (headline(comp) or "")
    assert "    /robots/3/estimator: never heard (0 records of its publisher)" \
        in completeness_lines(comp)
    assert "never heard" in render_html(m, log)
    assert "never heard: /robots/3/estimator" in \
        build_figures(log, m)["health.png"].axes[0].get_title()


def test_the_same_log_with_every_owed_stream_heard_is_complete(tmp_path: Path) -> None:
    run_log(tmp_path / "run.mcap", "whole")
    m = compute_metrics(read_log(tmp_path / "run.mcap"))
    assert m["completeness"]["never_heard"] == []
    assert m["checks"]["log_complete"] is True and "log_complete" not in m["verdict"]["reasons"]


def test_a_simulated_log_counts_a_robot_without_records_by_frames(tmp_path: Path) -> None:
    """No recorder accounting: the frames count owes every robot of the config its frames."""
    sim_log(tmp_path / "sim.mcap", late=101)  # robot 3 never logged anything
    m = compute_metrics(read_log(tmp_path / "sim.mcap"))
    comp = m["completeness"]
    assert comp["basis"] == "frames" and comp["channels"]["true_pose"]["3"]["recorded"] == 0
    assert m["checks"]["log_complete"] is False


def _put_all(pubs: dict[str, Any], frame: int) -> None:
    for key, pub in pubs.items():
        if key.endswith("/mocap"):
            pub.put(wire.encode_mocap_frame([wire.encode(wire.MocapPose(
                rid, frame, frame * 0.01, time.time(), 0.0, float(rid), 0.0))
                for rid in (1, 2, 3)]))
        elif key.endswith("/out"):
            rid = int(key.rsplit("/", 2)[-2])
            pub.put(wire.encode_output(wire.encode(wire.Command(
                rid, frame, frame, frame * 0.01, time.time(), 0.0, 0.0))))
        elif frame % 25 == 0:
            pub.put(wire.encode(wire.Status(key.rsplit("/", 1)[-1], {"state": "running"})))


@pytest.mark.e2e
@pytest.mark.light  # one in-process recorder and one publishing session
def test_a_real_recorder_writes_the_agent_that_never_published(tmp_path: Path) -> None:
    """A real Recorder on a real Zenoh link; a fleet session publishes every owed stream of
    runtime_three but agent 3's (as if it had died on a bad flag), for 1.5 s."""
    cfg = load_config(THREE)
    keys = wire.KeySpace(f"owed{time.monotonic_ns()}")
    ep = transport.tcp_endpoint(transport.free_tcp_ports(1)[0])
    out = tmp_path / "run.mcap"
    stop = threading.Event()
    rs = zenoh.open(plain_config(listen=[ep]))
    fleet = zenoh.open(plain_config(listen=[], connect=[ep]))
    worker = threading.Thread(target=rec_mod.Recorder(rs, keys, cfg, out, stop=stop).run,
                              daemon=True)
    try:
        worker.start()
        silent = {keys.out(3), keys.status("agent-3")}
        pubs = {k: declare_logged_publisher(fleet, k)
                for k in expected_keys(keys, cfg.robot_ids) if k not in silent}
        time.sleep(0.5)  # the recorder's subscriber meets the publishers
        for frame in range(150):
            _put_all(pubs, frame)
            time.sleep(0.01)
        time.sleep(0.3)
        stop.set()
        worker.join(10.0)
        alive = worker.is_alive()
        for pub in pubs.values():
            pub.undeclare()
    finally:
        fleet.close()
        if not worker.is_alive():
            rs.close()
    assert not alive, "the recorder did not stop"
    log = read_log(out)
    assert log.completeness is not None
    streams = log.completeness["streams"]
    ns = keys.ns
    assert sorted(log.completeness["never_heard"]) == [f"{ns}/agent/3/out",
                                                        f"{ns}/status/agent-3"]
    assert streams[f"{ns}/agent/3/out"]["heard"] is False
    assert streams[f"{ns}/agent/2/out"]["heard"] and streams[f"{ns}/agent/2/out"]["recorded"]
    m = compute_metrics(log)
    assert m["completeness"]["never_heard"] == ["/processes/agent-3/status",
                                                "/robots/3/estimator"]
    assert m["checks"]["log_complete"] is False
    assert "/robots/3/estimator" in m["verdict"]["reasons"]["log_complete"]
