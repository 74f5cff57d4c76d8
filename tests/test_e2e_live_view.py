"""Live view: while `fiedler run --live` goes on, Foxglove WebSocket clients of both names of the
protocol (foxglove.sdk.v1, the Foxglove app's; foxglove.websocket.v1, Lichtblick's and older
clients') subscribe and receive poses and estimates at the mocap's rate, a client that never
reads costs the run nothing, and the log stays complete. The front end that serves the old name
(agent/log/live.py) is also driven with raw sockets: renamed handshakes, garbage, resets."""

from __future__ import annotations

import base64
import hashlib
import json
import os
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from e2e_support import CONFIGS, Run, finish, kill_fleet, start_run
from fiedler.agent.log.live import BUFFER_MAX, HEAD_MAX, LiveView, parse_address
from fiedler.agent.net.transport import free_tcp_ports
from websockets.exceptions import WebSocketException
from websockets.sync.client import ClientConnection, connect

pytestmark = [pytest.mark.e2e]

NEW, OLD = "foxglove.sdk.v1", "foxglove.websocket.v1"
OP_MESSAGE_DATA = 0x01
WS_GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"  # RFC 6455 §1.3
WANTED = frozenset({"/robots/1/pose", "/robots/1/estimator", "/fleet/connectivity"})
WINDOW_S = 4.0  # [s] of log time over which robot 1's poses are counted
RATE_MIN_HZ = 90.0  # the mocap publishes at 100 Hz
DURATION_S = 12.0


@pytest.mark.light
def test_parse_address_defaults_to_loopback() -> None:
    assert parse_address("8765") == ("127.0.0.1", 8765)
    assert parse_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    with pytest.raises(Exception, match=r"PORT in 1\.\.65535"):
        parse_address("localhost:http")


# -- the front end, raw sockets ------------------------------------------------------------


def _upgrade(port: int, offers: list[str] | None, key: bytes) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    lines = [b"GET / HTTP/1.1", b"Host: 127.0.0.1", b"Upgrade: websocket",
             b"Connection: Upgrade", b"Sec-WebSocket-Key: " + key, b"Sec-WebSocket-Version: 13"]
    if offers is not None:
        lines.append(b"Sec-WebSocket-Protocol: " + ", ".join(offers).encode())
    s.sendall(b"\r\n".join(lines) + b"\r\n\r\n")
    return s


def _answer(s: socket.socket) -> tuple[bytes, dict[bytes, bytes]]:
    """The status line and headers (names lower-case) of what came back, up to the blank line
    (b"" when the front end closed without a word)."""
    buf = b""
    while b"\r\n\r\n" not in buf:
        got = s.recv(4096)
        if not got:
            break
        buf += got
    status, *rest = buf.split(b"\r\n\r\n")[0].split(b"\r\n")
    return status, {k.strip().lower(): v.strip()
                    for k, _, v in (ln.partition(b":") for ln in rest if ln)}


def _closed(s: socket.socket) -> bool:
    """The peer closed (EOF or reset) after whatever it sent."""
    try:
        while s.recv(4096):
            pass
    except ConnectionResetError:
        pass
    return True


@pytest.mark.light
def test_front_end_renames_the_old_subprotocol_and_survives_garbage() -> None:
    (port,) = free_tcp_ports(1)
    view = LiveView("127.0.0.1", port)
    try:
        for offers, chosen in (([OLD], OLD), ([NEW], NEW), ([OLD, NEW], NEW), ([NEW, OLD], NEW)):
            key = base64.b64encode(os.urandom(16))
            with _upgrade(port, offers, key) as s:
                status, headers = _answer(s)
                assert status.startswith(b"HTTP/1.1 101"), (offers, status)
                assert headers[b"sec-websocket-protocol"] == chosen.encode(), offers
                # the accept hash is of the key alone: still right after the rename
                want = base64.b64encode(hashlib.sha1(key + WS_GUID).digest())
                assert headers[b"sec-websocket-accept"] == want
        for offers in (None, ["json"]):  # neither name: foxglove's own refusal
            with _upgrade(port, offers, base64.b64encode(os.urandom(16))) as s:
                assert _answer(s)[0].startswith(b"HTTP/1.1 400")
        garbage = [os.urandom(300) + b"\r\n\r\n", b"\x16\x03\x01\x02\x00\x01" + b"\x00" * 80
                   + b"\r\n\r\n", b"GET / HTTP/1.1\r\nno colon here\r\n\r\n",
                   b"A" * (HEAD_MAX + 10)]
        for junk in garbage:
            with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
                s.sendall(junk)
                assert _answer(s)[0] == b"HTTP/1.1 400 Bad Request", junk[:40]
                assert _closed(s)
        for _ in range(5):  # gone at once, and reset mid-request
            socket.create_connection(("127.0.0.1", port), timeout=5).close()
            s = socket.create_connection(("127.0.0.1", port), timeout=5)
            s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n")
            s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            s.close()
        # still serving, messages included, to a client of the old name
        with connect(f"ws://127.0.0.1:{port}", subprotocols=[OLD], open_timeout=5) as ws:
            assert ws.subprotocol == OLD
            assert json.loads(ws.recv(timeout=5))["op"] == "serverInfo"
            view.publish("/t", "S", b'{"type": "object"}', 5, b'{"a": 1}')
            adv = json.loads(ws.recv(timeout=5))
            assert adv["op"] == "advertise" and adv["channels"][0]["topic"] == "/t"
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 7, "channelId": adv["channels"][0]["id"]}]}))
            frame = _first_data(ws, lambda: view.publish("/t", "S", b"{}", 6, b'{"a": 2}'))
            assert struct.unpack_from("<IQ", frame, 1) == (7, 6) and frame[13:] == b'{"a": 2}'
    finally:
        view.close()
    assert not view._front.thread.is_alive()
    socket.create_server(("127.0.0.1", port)).close()  # the port is free again


def _first_data(ws: ClientConnection, publish: Any) -> bytes:
    """The first binary frame, publishing until it comes (the subscription is asynchronous)."""
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        publish()
        try:
            frame = ws.recv(timeout=0.2)
        except TimeoutError:
            continue
        if isinstance(frame, bytes):
            return frame
    raise AssertionError("no message data through the front end")


def test_a_client_that_never_reads_never_slows_the_publisher() -> None:
    """The stalled client's buffer in the front end fills to its bound and stops there; the
    publisher (the recorder's thread) never waits, and a reading client gets everything."""
    (port,) = free_tcp_ports(1)
    view = LiveView("127.0.0.1", port)
    slow = socket.socket()
    slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    slow.connect(("127.0.0.1", port))
    try:
        with connect(f"ws://127.0.0.1:{port}", subprotocols=[OLD], sock=slow, max_queue=2,
                     open_timeout=5, close_timeout=1) as stalled, \
                connect(f"ws://127.0.0.1:{port}", subprotocols=[NEW], open_timeout=5) as ws:
            schema, blob = b'{"type": "object"}', json.dumps({"pad": "x" * 1000}).encode()
            view.publish("/big", "S", schema, 0, blob)
            for c in (stalled, ws):
                assert json.loads(c.recv(timeout=5))["op"] == "serverInfo"
                adv = json.loads(c.recv(timeout=5))
                c.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": 1, "channelId": adv["channels"][0]["id"]}]}))
            _first_data(ws, lambda: view.publish("/big", "S", schema, 1, blob))
            worst, stalled_max = 0.0, 0
            for ns in range(2, 10_000):  # 10 MB for a client that takes nothing
                t = time.perf_counter()
                view.publish("/big", "S", schema, ns, blob)
                worst = max(worst, time.perf_counter() - t)
                if ns % 200 == 0:
                    while True:  # the reading client keeps up
                        try:
                            ws.recv(timeout=0.001)
                        except TimeoutError:
                            break
                    time.sleep(0.002)
                    stalled_max = max(stalled_max, *(len(lk.to_client)
                                                     for lk in view._front.links))
            # full, then no further: the front end stopped reading for it
            assert BUFFER_MAX <= stalled_max < BUFFER_MAX + 64 * 1024, stalled_max
            # a publish that waited for the stalled client would wait until the end
            assert worst < 1.0, f"a publish took {worst * 1e3:.0f} ms"
            last = b""
            view.publish("/big", "S", schema, 10**12, b'{"last": 1}')
            deadline = time.monotonic() + 10
            while last != b'{"last": 1}' and time.monotonic() < deadline:
                frame = ws.recv(timeout=5)
                if isinstance(frame, bytes):
                    last = frame[13:]
            assert last == b'{"last": 1}'
    finally:
        view.close()


@pytest.mark.light
def test_a_taken_port_fails_the_run_in_one_line_before_it_starts(tmp_path: Path) -> None:
    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        out = subprocess.run(
            [sys.executable, "-m", "fiedler.agent.cli", "run",
             str(CONFIGS / "runtime_three.yaml"), "--out", str(tmp_path / "run.mcap"),
             "--no-status", "--live", f"127.0.0.1:{port}"],
            capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stdout + out.stderr
    lines = (out.stdout + out.stderr).strip().splitlines()
    assert lines == [f"error: --live 127.0.0.1:{port}: cannot serve (Address already in use)"]
    assert not (tmp_path / "run.mcap").exists()


# -- a real run, three viewers -------------------------------------------------------------


@dataclass
class Viewer:
    """What one client got: its subprotocol, each wanted topic's last message and log times."""

    offer: str
    subprotocol: str | None = None
    got: dict[str, dict[str, Any]] = field(default_factory=dict)
    times: dict[str, list[int]] = field(default_factory=dict)
    error: str | None = None

    def enough(self) -> bool:
        t = self.times.get("/robots/1/pose", [])
        return self.got.keys() >= WANTED and len(t) > 1 and t[-1] - t[0] > WINDOW_S * 1e9


def _connect(port: int, offer: str, run: Run, **kw: Any) -> ClientConnection:
    deadline = time.monotonic() + 60
    while True:
        try:
            return connect(f"ws://127.0.0.1:{port}", subprotocols=[offer], open_timeout=2, **kw)
        except (OSError, WebSocketException):
            if time.monotonic() > deadline or run.proc.poll() is not None:
                raise AssertionError("no live view server came up") from None
            time.sleep(0.2)


def _subscribe(ws: ClientConnection, msg: dict[str, Any], topics: frozenset[str] | None,
               subs: dict[int, tuple[str, int]]) -> None:
    """Answer an advertise (subscribe to `topics`, None: all) or an 'Unknown channel ID'."""
    unknown = re.fullmatch(r"Unknown channel ID: (\d+)", msg.get("message", ""))
    if msg.get("op") == "status" and unknown:
        # foxglove-sdk sends an advertise before it registers the channel for this client
        # (websocket/connected_client.rs, advertise_channels): a client that answers at once
        # can be told the channel is unknown. Ask again, as a client that reads the status would.
        cid = int(unknown.group(1))
        again = [{"id": sid, "channelId": c} for sid, (_, c) in subs.items() if c == cid]
        time.sleep(0.05)
        ws.send(json.dumps({"op": "subscribe", "subscriptions": again}))
    elif msg.get("op") == "advertise":
        new = []
        for c in msg["channels"]:
            if topics is None or c["topic"] in topics:
                assert c["encoding"] == "json"
                json.loads(c["schema"])  # the log's JSON Schema comes along
                subs[len(subs) + 1] = (c["topic"], c["id"])
                new.append({"id": len(subs), "channelId": c["id"]})
        if new:
            ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))


def _watch(port: int, run: Run, v: Viewer) -> None:
    try:
        with _connect(port, v.offer, run) as ws:
            v.subprotocol = ws.subprotocol
            subs: dict[int, tuple[str, int]] = {}
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and not v.enough():
                try:
                    frame = ws.recv(timeout=1.0)
                except TimeoutError:
                    continue
                if isinstance(frame, str):
                    _subscribe(ws, json.loads(frame), WANTED, subs)
                    continue
                assert frame[0] == OP_MESSAGE_DATA
                sid, t_ns = struct.unpack_from("<IQ", frame, 1)
                topic = subs[sid][0]
                v.got[topic] = json.loads(frame[13:])
                v.times.setdefault(topic, []).append(t_ns)
    except Exception as err:  # reported by the test that reads this viewer
        v.error = f"{type(err).__name__}: {err}"


def _stall(port: int, run: Run, done: threading.Event, v: Viewer) -> None:
    """Subscribe to every channel, then never read again: a tiny receive buffer and a queue of
    two frames make the front end's buffer toward it full within a second."""
    try:
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        deadline = time.monotonic() + 60
        while sock.connect_ex(("127.0.0.1", port)) != 0:
            if time.monotonic() > deadline or run.proc.poll() is not None:
                raise AssertionError("no live view server came up")
            sock.close()
            sock = socket.socket()
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            time.sleep(0.2)
        with connect(f"ws://127.0.0.1:{port}", subprotocols=[v.offer], sock=sock,
                     open_timeout=5, max_queue=2, close_timeout=1) as ws:
            v.subprotocol = ws.subprotocol
            subs: dict[int, tuple[str, int]] = {}
            # Channels come as the recorder first writes them, which a loaded machine delays
            # by seconds (a fixed 3 s after connecting once saw none): read until the wanted
            # ones are subscribed and no advertise came for a second, then never again.
            deadline, quiet_since = time.monotonic() + 60, time.monotonic()
            while time.monotonic() < deadline and run.proc.poll() is None and not (
                    {t for t, _ in subs.values()} >= WANTED
                    and time.monotonic() - quiet_since > 1.0):
                try:
                    frame = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg.get("op") == "advertise":
                        quiet_since = time.monotonic()
                    _subscribe(ws, msg, None, subs)
            v.got = {topic: {} for topic, _ in subs.values()}
            done.wait(120)
    except Exception as err:
        v.error = f"{type(err).__name__}: {err}"


@dataclass
class LiveRun:
    run: Run
    rc: int
    output: str
    port: int
    viewers: dict[str, Viewer]
    stalled: Viewer


@pytest.fixture(scope="module")
def live_run(tmp_path_factory: pytest.TempPathFactory) -> LiveRun:
    """One run for every test below: a client of each name and one that stalls, at once."""
    (port,) = free_tcp_ports(1)
    run = start_run(tmp_path_factory.mktemp("live"), CONFIGS / "runtime_three.yaml",
                    "--duration", repr(DURATION_S), "--live", f"127.0.0.1:{port}")
    viewers = {p: Viewer(p) for p in (NEW, OLD)}
    stalled, done = Viewer(OLD), threading.Event()
    threads = [threading.Thread(target=_watch, args=(port, run, v), daemon=True)
               for v in viewers.values()]
    threads.append(threading.Thread(target=_stall, args=(port, run, done, stalled), daemon=True))
    try:
        for t in threads:
            t.start()
        rc = finish(run, 120)
        done.set()
        for t in threads:
            t.join(10)
    finally:
        done.set()
        if run.proc.poll() is None:
            kill_fleet(run.fleet, run.proc)
    return LiveRun(run, rc, run.output(), port, viewers, stalled)


@pytest.mark.parametrize("offer", [NEW, OLD])
def test_a_client_of_either_name_receives_live_poses_at_the_mocap_rate(
        live_run: LiveRun, offer: str) -> None:
    v = live_run.viewers[offer]
    assert v.error is None, v.error
    assert v.subprotocol == offer  # the old name is answered with the old name
    assert v.got.keys() >= WANTED, f"received only {sorted(v.got)}"
    pose = v.got["/robots/1/pose"]
    assert pose["frame_id"] == "world" and set(pose["pose"]["position"]) == {"x", "y", "z"}
    est = v.got["/robots/1/estimator"]
    assert {"y", "z1", "z2", "w1", "w2", "lambda2_hat", "released"} <= est.keys()
    assert v.got["/fleet/connectivity"]["lambda2"] > 0
    # the rate in the log's own time (message stamps), not in the client's wall clock
    t = sorted(set(v.times["/robots/1/pose"]))
    t0 = t[0]
    n = sum(1 for x in t if t0 <= x < t0 + WINDOW_S * 1e9)
    print(f"{offer}: robot 1's pose at {n / WINDOW_S:.1f} Hz of log time")
    assert n / WINDOW_S >= RATE_MIN_HZ, f"{n} poses in {WINDOW_S} s of log time"


def test_the_run_shows_its_live_url_and_a_stalled_client_costs_nothing(
        live_run: LiveRun) -> None:
    out = live_run.output
    assert live_run.rc == 0, out
    assert out.count(f"live view: ws://127.0.0.1:{live_run.port} (Foxglove or Lichtblick") == 1
    s = live_run.stalled
    assert s.error is None and s.subprotocol == OLD, s.error
    assert len(s.got) > 10, sorted(s.got)  # it subscribed to every channel, then stopped
    summary = live_run.run.summary()
    assert summary["checks"]["log_complete"] is True, summary["checks"]
    assert not summary["died"] and not summary["unclean_stop"], summary
