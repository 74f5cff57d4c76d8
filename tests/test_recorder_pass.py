"""The recorder's drain pass writes what one sample at a time writes (issue 16: its cost).

A pass decodes its true poses at once (`wire.truth_rows`) and encodes its poses column by
column at its end (`LogWriter.poses`). Both must leave the log, the counters and the safety
checks' true poses exactly as `_write_or_count` of each sample in turn leaves them, for good
samples and bad ones alike.
"""

from __future__ import annotations

import math
import random
import struct
import threading
from pathlib import Path

import pytest
from fiedler.agent.config import load_config
from fiedler.agent.log.writer import LogWriter
from fiedler.agent.net import wire
from fiedler.agent.runtime import recorder as rec_mod
from hypothesis import given
from hypothesis import strategies as st
from mcap.reader import make_reader

CONFIGS = Path(__file__).resolve().parent / "configs"
KNOWN = frozenset({1, 2, 3})
_FLOATS = [math.nan, math.inf, -math.inf, 1e300, -1e300, 1e4, 1e4 + 1e-9, -0.0, 1e10, 1e11]
_HUGE = [2**40, 2**40 + 1, 2**63 - 1, 2**64 - 1]


@st.composite
def truth_payload(draw: st.DrawFn) -> tuple[int, bytes]:
    """(key id, payload): a true pose, often damaged, on a key that may not be its own."""
    rid = draw(st.sampled_from([1, 2, 3, 7]))
    rec = wire.TruePose(rid, draw(st.integers(0, 10**6)), draw(st.floats(0, 1e4)),
                        draw(st.floats(-5, 5)), draw(st.floats(-5, 5)), draw(st.floats(-4, 4)),
                        draw(st.floats(-1, 1)), draw(st.floats(-3, 3)))
    data = bytearray(wire.encode(rec))
    for _ in range(draw(st.integers(0, 3))):
        op = draw(st.sampled_from(["flip", "u64", "f64", "truncate", "pad"]))
        at = draw(st.integers(0, len(data) - 1)) if data else 0
        if op == "flip" and data:
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "u64" and len(data) >= 8:
            at = min(at, len(data) - 8)
            data[at:at + 8] = struct.pack("<Q", draw(st.sampled_from(_HUGE)))
        elif op == "f64" and len(data) >= 8:
            at = min(at, len(data) - 8)
            data[at:at + 8] = struct.pack("<d", draw(st.sampled_from(_FLOATS)))
        elif op == "truncate":
            del data[at:]
        elif op == "pad":
            data += bytes(draw(st.integers(1, 8)))
    key_id = draw(st.sampled_from([rid, rid, rid, 1, 2]))
    return key_id, bytes(data)


@given(st.lists(truth_payload(), min_size=1, max_size=12))
def test_truth_rows_accept_exactly_what_decode_accepts(batch: list[tuple[int, bytes]]) -> None:
    ids, payloads = [k for k, _ in batch], [p for _, p in batch]
    rows = wire.truth_rows(payloads, ids, KNOWN)
    for key_id, payload, row in zip(ids, payloads, rows, strict=True):
        rec, reason = wire.decode(payload, wire.MsgType.TRUE_POSE, key_id, KNOWN)
        if rec is None:
            assert row is None, (reason, payload)
        else:
            assert row == (rec.robot_id, rec.step, rec.t_sim, rec.x, rec.y, rec.theta, rec.v,
                           rec.omega)


def _stream(cfg, keys: wire.KeySpace, lockstep: bool) -> list[tuple[str, bytes]]:
    """A fleet's samples as a recorder hears them, with the faults it must take: true poses
    before the first mocap frame, re-sent ones, a late mocap frame, damaged and forged
    samples, an occluded robot, unknown ids."""
    rng = random.Random(7)
    out: list[tuple[str, bytes]] = []
    ids = cfg.robot_ids
    t0 = 0.0 if lockstep else 1.7e9

    def truth(rid: int, step: int) -> tuple[str, bytes]:
        return keys.truth(rid), wire.encode(wire.TruePose(
            rid, step, step * cfg.dt, 0.1 * rid + 0.001 * step, -0.2 * rid, 0.01 * step,
            0.1, 0.0))

    def frame(n: int) -> tuple[str, bytes]:
        poses = [wire.encode(wire.MocapPose(
            rid, n, t0 + n * cfg.dt, t0 + n * cfg.dt, 0.1 * rid + 0.001 * n, -0.2 * rid,
            0.01 * n, occluded=(rid == 2 and 12 <= n < 15))) for rid in ids]
        return keys.mocap, wire.encode_mocap_frame(poses)

    out += [truth(rid, 0) for rid in ids]  # before any mocap frame
    for n in range(40):
        out.append(frame(n))
        if n == 20:
            out.append(frame(18))  # late
        for rid in ids:
            out.append(truth(rid, n + 1))
            cmd = wire.encode(wire.Command(rid, n, n, t0 + n * cfg.dt, t0 + n * cfg.dt,
                                           0.05 * rid, 0.01 * n))
            diag = wire.encode(wire.Diag(rid, n, {"lambda2_hat": 1.5, "health": n % 3}))
            out.append((keys.cmd(rid), wire.encode_output(cmd, diag if n % 5 == 0 else None)))
        if n % 7 == 3:
            out.append(truth(1, n))  # re-sent
        if n % 9 == 4:
            key, good = truth(3, n + 1)
            bad = bytearray(good)
            bad[rng.randrange(len(bad))] ^= 1 << rng.randrange(8)
            out.append((key, bytes(bad)))
            out.append((keys.truth(2), good))  # robot 3's pose on robot 2's key
            out.append((keys.truth(9), good))  # no such robot
            out.append((keys.truth(3), good[:-3]))
        if n % 10 == 0:
            out.append((keys.status("mocap"), wire.encode(wire.Status("mocap", {"n": n}))))
    return out


def _messages(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    by_topic: dict[str, list[tuple[int, bytes]]] = {}
    with path.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append((message.log_time, message.data))
    return by_topic


@pytest.mark.parametrize("lockstep", [False, True], ids=["realtime", "lockstep"])
def test_a_drain_pass_writes_what_one_sample_at_a_time_writes(tmp_path: Path,
                                                               lockstep: bool) -> None:
    cfg = load_config(CONFIGS / "runtime_three.yaml")
    keys = wire.KeySpace("t")
    stream = _stream(cfg, keys, lockstep)
    recs = {}
    for how in ("alone", "passes"):
        rec = rec_mod.Recorder(None, keys, cfg, tmp_path / f"{how}.mcap",  # type: ignore[arg-type]
                               stop=threading.Event(), lockstep=lockstep)
        with LogWriter(rec.out, cfg, source="run") as w:
            if how == "alone":
                for key, data in stream:
                    rec._write_or_count(w, key, data, True)
            else:
                rng, at = random.Random(1), 0
                while at < len(stream):  # passes of 1 to 60 samples
                    n = rng.randint(1, 60)
                    rec._write_pass(w, stream[at:at + n])
                    at += n
            rec._finish_frame(w)
        recs[how] = rec
    alone, passes = recs["alone"], recs["passes"]
    assert alone.counts["TruePose"] > 100 and alone.counts["duplicate"] > 0
    assert alone.rejects.total > 0 and alone.unseen[2] == 3
    assert passes.counts == alone.counts
    assert passes.rejects.as_dict() == alone.rejects.as_dict()
    assert passes.truth_xy == alone.truth_xy and passes.last_pose == alone.last_pose
    assert passes.unseen == alone.unseen
    got, want = _messages(tmp_path / "passes.mcap"), _messages(tmp_path / "alone.mcap")
    assert sorted(got) == sorted(want)
    for topic in want:
        assert got[topic] == want[topic], topic
