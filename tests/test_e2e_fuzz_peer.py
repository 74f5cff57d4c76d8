"""A real outside peer fuzzes a running fleet with mutated copies of its own records (issue 17).

Security off (the default): any peer on the network may publish on the fleet's keys. The test
session joins a real-time run, captures the records the fleet publishes (mocap frames, agent
Outputs, true poses, statuses), then publishes seeded mutations of them on the same keys: bit
flips, truncation, padding, fields overwritten with NaN, inf, huge or negative numbers, and
junk. Before issue 17 one such packet killed the recorder (`struct.error` in the MCAP writer)
and agents (`OverflowError` on a 64-bit frame number). Here no process may die or print a
traceback, every process must stop cleanly, the recorder must count every record it rejects
(as many as the project's own decoder rejects of what was sent), and the MCAP must be
stock-readable with every genuine stream complete.

A forged record that decodes as valid is taken like a genuine one: without credentials that is
the documented threat model (docs/security.md), so the run's verdict is not asserted.
"""

from __future__ import annotations

import random
import struct
import threading
import time
from pathlib import Path

import pytest
import zenoh
from e2e_support import CONFIGS, finish, monitor_for_run, wait_for
from fiedler.agent.config import load_config
from fiedler.agent.log.reader import read_log
from fiedler.agent.net import wire
from mcap.reader import make_reader

pytestmark = pytest.mark.e2e

THREE = CONFIGS / "runtime_three.yaml"
SEED = 17
PER_KEY = 40  # captured records per key
CAPTURE_S = 2.0
N_FUZZ = 5000
FUZZ_S = 5.0  # at most this long: N_FUZZ spread over it (1000 per second)
FLOATS = (float("nan"), float("inf"), float("-inf"), 1e308, -1e308, 5e-324)
INTS = (2**63 - 1, -(2**63), -1, 2**32 - 1)


def mutate(rng: random.Random, data: bytes) -> bytes:
    """One seeded mutation of a captured record."""
    b = bytearray(data)
    kind = rng.randrange(7)
    if kind == 0 and b:  # bit flips
        for _ in range(rng.randint(1, 8)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
    elif kind == 1:  # truncation
        del b[rng.randrange(len(b) + 1):]
    elif kind == 2:  # padding
        b += rng.randbytes(rng.randint(1, 64))
    elif kind == 3 and len(b) >= 8:  # a float field, aligned or not, made non-finite or huge
        struct.pack_into("<d", b, rng.randrange(len(b) - 7), rng.choice(FLOATS))
    elif kind == 4 and len(b) >= 8:  # an integer field (frame, stamp, count, id) out of range
        i = rng.randrange(len(b) - 7)
        v = rng.choice(INTS)
        struct.pack_into("<q" if v < 0 or v >= 2**32 else "<Q", b, i, v)
    elif kind == 5 and len(b) >= 4:  # a 32-bit field set to all ones
        struct.pack_into("<I", b, rng.randrange(len(b) - 3), 0xFFFFFFFF)
    else:  # junk
        b = bytearray(rng.randbytes(rng.randint(0, 300)))
    return bytes(b)


def test_a_fuzzing_outside_peer_kills_nothing_and_every_rejection_is_counted(
    tmp_path: Path,
) -> None:
    cfg = load_config(THREE)
    known = frozenset(cfg.robot_ids)
    gen = monitor_for_run(tmp_path, THREE, "--duration", "16", "--no-report")
    captured: dict[str, list[bytes]] = {}
    lock = threading.Lock()

    def capture(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if sample.kind != zenoh.SampleKind.PUT or "/@" in key:
            return
        with lock:
            slot = captured.setdefault(key, [])
            if len(slot) < PER_KEY:
                slot.append(sample.payload.to_bytes())

    try:
        mon, run = next(gen)
        wait_for(lambda: all(mon.status(f"agent-{r}").get("state") == "released"
                             for r in cfg.robot_ids), 60, "every agent released")
        sub = mon.session.declare_subscriber(f"{mon.keys.ns}/**", capture)
        time.sleep(CAPTURE_S)
        sub.undeclare()
        with lock:
            pool = [(k, v) for k, vs in sorted(captured.items()) for v in vs]
        kinds = {mon.keys.classify(k)[0] for k, _ in pool}
        assert {wire.MsgType.MOCAP_FRAME, wire.MsgType.OUTPUT, wire.MsgType.TRUE_POSE,
                wire.MsgType.STATUS} <= kinds, kinds

        rng = random.Random(SEED)
        expected = wire.RejectCounter()  # what the project's decoder rejects of what is sent
        t_end = time.monotonic() + FUZZ_S
        for i in range(N_FUZZ):
            key, data = rng.choice(pool)
            bad = mutate(rng, data)
            wire.decode_samples(mon.keys, key, bad, known, expected)
            # BLOCK: nothing sent is dropped at this end, so the recorder hears all of it
            mon.session.put(key, bad, congestion_control=zenoh.CongestionControl.BLOCK)
            pause = (t_end - time.monotonic()) / (N_FUZZ - i)
            if pause > 0:
                time.sleep(pause)
        assert expected.total > 0.3 * N_FUZZ, expected.as_dict()
        rc = finish(run, 90)
    finally:
        gen.close()

    output = run.output()
    summary = run.summary()
    assert summary["died"] == [] and summary["unclean_stop"] == [], (rc, output)
    assert all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]
    logs = {p.name: p.read_text(errors="replace") for p in (run.report_dir / "logs").glob("*.log")}
    assert "Traceback" not in output
    assert not [n for n, text in logs.items() if "Traceback" in text], \
        [n for n, text in logs.items() if "Traceback" in text]

    final = summary["final_status"]
    recorder = final["recorder"]
    # Every mutated record the decoder refuses is refused and counted by the recorder (which
    # hears every key); the fleet's own records are never refused. The recorder's inbox is a
    # ring that drops its oldest when the writer falls behind (a starved recorder on a loaded
    # machine); the fleet's samples are interleaved with the fuzz, so a drop leaves gaps in
    # their sequence numbers (recovered or missing). Without such a gap nothing was lost and
    # the counts are equal; with one, the recorder can only have counted fewer, never more.
    got = dict(recorder["rejects"])
    want = expected.as_dict()
    totals = recorder["streams"]
    lost_on_the_way = totals["recovered"] + totals["missing"] > 0
    if lost_on_the_way:
        assert recorder["rejects_total"] <= expected.total, (got, want)
        assert all(got.get(k, 0) <= v for k, v in want.items()), (got, want)
        print(f"recorder fell behind ({totals}): {recorder['rejects_total']} of "
              f"{expected.total} rejects counted")
    else:
        assert recorder["rejects_total"] == expected.total, (got, want)
    for r in cfg.robot_ids:
        assert final[f"agent-{r}"]["rejects_total"] > 0, final[f"agent-{r}"]
        assert final[f"bridge-{r}"]["rejects_total"] > 0, final[f"bridge-{r}"]

    with run.out.open("rb") as f:  # the stock reader: summary, footer, every message
        reader = make_reader(f)
        assert reader.get_summary() is not None
        n = sum(1 for _ in reader.iter_messages())
    assert n > 0
    log = read_log(run.out)
    assert not log.truncated and log.completeness is not None
    streams = log.completeness["streams"]
    assert streams
    incomplete = {k: s for k, s in streams.items() if s["expected"] and s["missing"]}
    if lost_on_the_way:  # a starved recorder: what it lost, it names by sequence number
        for key, s in incomplete.items():
            named = sum(b - a + 1 for a, b in s["missing_sn"])
            assert s["recorded"] + s["missing"] == s["expected"] and named == s["missing"], \
                (key, s)
    else:
        assert not incomplete, incomplete
