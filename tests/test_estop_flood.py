"""Issue 10, item 5: an estop that always lands, under a flood of hostile records.

Three real `fiedler bridge` processes (loopback robots, real time) and a test session that drives
them at 50 Hz like their agents; a separate flood process puts about 40,000 records/s of garbage
and random commands on the estop and agent-output keys (tests/tools/flood.py, loopback only,
bounded).
The operator (agent.estop.EstopSender) engages and clears the estop 30 times. An engagement
lands when every bridge acknowledged it AND every robot's applied wheel speeds, from its true
pose records, are zero from then on while the estop holds, despite the driving and the flood.
"""

from __future__ import annotations

import itertools
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
import zenoh
from e2e_support import CONFIGS, REPO, TruthTap, plain_config, wait_for
from fiedler.agent.net import wire
from fiedler.agent.net.estop import EstopSender
from fiedler.agent.net.transport import free_tcp_ports

pytestmark = pytest.mark.e2e

CONFIG = CONFIGS / "runtime_three.yaml"
IDS = (1, 2, 3)
ENGAGEMENTS = 30
FLOOD_RATE = 40_000.0  # [records/s] offered by the flood process
HOLD_S = 0.2  # [s] the wheels must stay zero this long under each engagement


def test_estop_lands_30_of_30_under_a_40k_per_s_flood(tmp_path: Path) -> None:
    fleet = f"f{uuid.uuid4().hex[:10]}"
    keys = wire.KeySpace(fleet)
    ports = free_tcp_ports(1 + len(IDS))
    hub = f"tcp/127.0.0.1:{ports[0]}"
    session = zenoh.open(plain_config(listen=[hub]))
    procs: list[subprocess.Popen[bytes]] = []
    applied = TruthTap()  # the wheels' applied (v, ω), from the bridges' true poses
    stop_driving = threading.Event()
    try:
        sub = session.declare_subscriber(keys.truth("*"), applied.on_sample)
        sender = EstopSender(session, keys, frozenset(IDS))
        for rid, port in zip(IDS, ports[1:], strict=True):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "fiedler.agent.cli", "bridge", str(CONFIG), "--id",
                 str(rid), "--backend", "loopback", "--clock", "realtime", "--fleet", fleet,
                 "--listen", f"tcp/127.0.0.1:{port}", "--connect", hub],
                cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        wait_for(lambda: all(applied.since(r) for r in IDS), 30, "every bridge's truth")
        pubs = {r: session.declare_publisher(keys.out(r), priority=zenoh.Priority.REAL_TIME,
                                             express=True) for r in IDS}

        def drive() -> None:  # what the agents would do: 50 Hz of v = 0.2 m/s
            n = 0
            while not stop_driving.wait(0.02):
                n += 1
                for r, p in pubs.items():
                    p.put(wire.encode_output(wire.encode(
                        wire.Command(r, n, n, time.time(), time.time(), 0.2, 0.0))))

        driver = threading.Thread(target=drive, daemon=True)
        driver.start()
        wait_for(lambda: all(applied.of(r)[-1, 1] > 0.1 for r in IDS), 10,
                 "every robot driving")
        flood = subprocess.Popen(
            [sys.executable, str(REPO / "tests" / "tools" / "flood.py"), hub, fleet,
             ",".join(map(str, IDS)), str(FLOOD_RATE), "120"],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        procs.append(flood)
        time.sleep(1.0)  # let the flood reach full rate (nothing waited on: a load ramp)
        landed, acked_ms, stop_ms = 0, [], []
        failures: list[str] = []
        for k in range(ENGAGEMENTS):
            t_send = time.monotonic()
            res = sender.send(True, timeout_s=2.0)
            t_ack = time.monotonic()
            # Zero wheels seen within 50 ms of the last ack, then held for HOLD_S. "Seen" is
            # this process's receive time: when it was itself starved (a loaded machine), the
            # truth records arrive late in a burst, so its longest gap between two arrivals
            # around the engagement is added (10 ms at 100 Hz when it is not starved).
            time.sleep(HOLD_S)
            wheels_ok = True
            for r in IDS:
                rows = applied.of(r, t_send)[:, :3].tolist()  # t, v, ω
                zero_from = next((t for t, v, w in rows if v == 0.0 and w == 0.0), None)
                held = [(v, w) for t, v, w in rows if zero_from is not None and t >= zero_from]
                arrivals = applied.of(r, t_send - 0.5)[:, 0].tolist()
                starved = max((b - a for a, b in itertools.pairwise(arrivals)), default=0.0)
                if zero_from is None or zero_from > t_ack + 0.05 + starved or \
                        any(held_vw != (0.0, 0.0) for held_vw in held):
                    wheels_ok = False
                    failures.append(f"#{k} robot {r}: zero from {zero_from}, ack {t_ack}, "
                                    f"longest arrival gap {starved:.3f} s, held {set(held)}")
                else:
                    stop_ms.append(1e3 * (zero_from - t_send))
            if res.landed and wheels_ok:
                landed += 1
                acked_ms.append(1e3 * max(res.acked.values()))
            else:
                failures.append(f"#{k}: {res.describe()}")
            clear = sender.send(False, timeout_s=2.0)
            assert clear.landed, clear.describe()
            t_clear = time.monotonic()
            wait_for(lambda t=t_clear: all((applied.of(r, t)[:, 1] > 0.1).any() for r in IDS),
                     5, "every robot driving again")
        flood.send_signal(signal.SIGTERM)
        flood_out = flood.communicate(timeout=10)[0].decode()
        stop_driving.set()
        driver.join(2)
        sub.undeclare()
        sender.close()
    finally:
        stop_driving.set()
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
        session.close()
    sent, secs = flood_out.split()[1], flood_out.split()[3]
    rate = int(sent) / float(secs)
    acked_ms.sort()
    stop_ms.sort()

    def p50_max(xs: list[float]) -> str:
        return f"p50 {xs[len(xs) // 2]:.1f} ms, max {xs[-1]:.1f} ms" if xs else "none"

    print(f"\nflood {rate:.0f} records/s; {landed}/{ENGAGEMENTS} landed; all-acked "
          f"{p50_max(acked_ms)}; wheels zero after send {p50_max(stop_ms)}")
    assert landed == ENGAGEMENTS, failures[:10]
    # the flood was real: most of it went out (the rate is the test's load, not a speed claim)
    assert rate > 0.5 * FLOOD_RATE, flood_out


@pytest.mark.light
def test_estop_ack_record_round_trips_and_is_validated() -> None:
    keys = wire.KeySpace("fl")
    ack = wire.EstopAck(2, True, 1765800000.125, 1765800000.5)
    data = wire.encode(ack)
    assert wire.decode_sample(keys, keys.estop_ack(2), data, frozenset(IDS)) == ack
    rejects = wire.RejectCounter()
    assert wire.decode_sample(keys, keys.estop_ack(3), data, frozenset(IDS), rejects) is None
    assert wire.decode_sample(keys, keys.estop_ack(2), data[:-1], frozenset(IDS), rejects) is None
    assert rejects.as_dict() == {"estop_ack.id": 1, "estop_ack.size": 1}


@pytest.mark.light
def test_fiedler_estop_names_the_bridges_that_did_not_answer() -> None:
    """No bridge is up: the sender repeats for --timeout, then says so in one line, rc 1."""
    fleet = f"f{uuid.uuid4().hex[:10]}"
    r = subprocess.run(
        [sys.executable, "-m", "fiedler.agent.cli", "estop", str(CONFIG), "--fleet", fleet,
         "--timeout", "0.3"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "estop engaged: NOT acknowledged by bridges [1, 2, 3]" in r.stdout
    assert "Traceback" not in r.stderr


@pytest.mark.light
def test_live_table_shows_who_is_estopped() -> None:
    from fiedler.agent.runtime.status_view import status_table
    from rich.console import Console

    statuses = {"bridge-1": {"state": "estop", "estop": True},
                "bridge-2": {"state": "driving", "estop": False},
                "bridge-3": {"state": "estop", "estop": True}}
    table = status_table([1, 2, 3], statuses, {}, title="t")
    console = Console(width=200, record=True)
    console.print(table)
    text = console.export_text()
    assert "ESTOPPED: robots 1, 3" in text
    calm = status_table([1, 2], {"bridge-1": {"estop": False}}, {}, title="t")
    c2 = Console(width=200, record=True)
    c2.print(calm)
    assert "ESTOPPED" not in c2.export_text()
