"""No silent loss: a 6-robot real-time run on a machine loaded by two busy loops records at least
99.9 % of every published stream, or its log names every missing record by sequence number.

The accounting itself is checked against the publishers: the number of records the recorder
expected from each mocap stream is the number of frames the mocap adapter says it published,
and from each agent's command stream its ticks plus its zero commands (their final status
records), so a recorder that lost the tail of a stream, or miscounted, fails too.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from e2e_support import finish, start_run
from fiedler.agent.log.reader import read_log
from fiedler.agent.report.completeness import COMPLETENESS_MIN, completeness

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

FORMATION = Path(__file__).resolve().parents[1] / "configs" / "formation.yaml"
BUSY = "while True: pass"


def n_named(ranges: list[list[int]]) -> int:
    return sum(b - a + 1 for a, b in ranges)


def test_loaded_six_robot_run_records_every_stream_or_names_the_gaps(tmp_path: Path) -> None:
    busy = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(2)]
    try:
        run = start_run(tmp_path, FORMATION, "--duration", "10", "--no-report")
        finish(run, 180)
    finally:
        for p in busy:
            p.kill()
            p.wait()
    output = run.output()
    assert run.out.exists(), output
    log = read_log(run.out)
    assert not log.truncated, output
    assert log.completeness is not None, "the recorder wrote no completeness record"
    comp = completeness(log)
    streams = log.completeness["streams"]
    ns = f"fiedler/{run.fleet}"
    # the fleet's mocap stream and every robot's agent-output stream were seen, each from
    # sequence number 0
    for rid in log.config.robot_ids:
        for key in (f"{ns}/mocap", f"{ns}/agent/{rid}/out"):
            assert key in streams, key
            assert streams[key]["first_sn"] == 0, (key, streams[key])
    # ≥ 99.9 % of every stream, or every missing record named
    for key, s in streams.items():
        if s["expected"] == 0:
            continue
        frac = s["recorded"] / s["expected"]
        assert frac >= COMPLETENESS_MIN or n_named(s["missing_sn"]) == s["missing"], (key, s)
        assert s["recorded"] + s["missing"] == s["expected"], (key, s)
    # the expected counts are the publishers' own counts
    last: dict[str, dict] = {}
    for st in log.statuses:
        last[st.process] = st.fields
    mocap = last["mocap"]
    assert mocap["state"] == "stopped"
    for rid in log.config.robot_ids:
        assert streams[f"{ns}/mocap"]["expected"] == mocap["counters"]["frames"]
        agent = last[f"agent-{rid}"]
        if agent.get("state") == "stopped":  # its final status made it into the log
            c = agent["counters"]
            # one Output per tick and per zero command, on `out` (with a state) or `cmd`
            sent = sum(streams.get(f"{ns}/agent/{rid}/{k}", {}).get("expected", 0)
                       for k in ("out", "cmd"))
            assert sent == c["ticks"] + c["zero_commands"]
    # what the log holds matches what the accounting says was recorded: every recorded mocap
    # frame holds each robot's pose, or says it was unseen (on a starved machine the bridge's
    # truth can be too old to show, docs/decisions.md §30)
    # (and a record older than t = 0, a first frame recovered after later ones, is counted)
    unseen = log.completeness["mocap_unseen"]
    early = log.completeness["mocap_before_t0"]
    for rid in log.config.robot_ids:
        s = streams[f"{ns}/mocap"]
        poses = log.topic_counts.get(f"/robots/{rid}/pose", 0)
        assert poses + unseen.get(str(rid), 0) + early.get(str(rid), 0) == s["recorded"], \
            (rid, poses, unseen, early, s)
    print(f"unseen {unseen}, before t = 0 {early}")
    # and the verdict agrees with the numbers
    assert comp["complete"] == (not comp["streams_below_threshold"] and comp["covers_duration"])
    print(f"completeness under load: {comp['totals']} min fraction {comp['min_fraction']:.5f}")
