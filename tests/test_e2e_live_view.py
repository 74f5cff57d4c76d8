"""Live view: while `fiedler run --live` goes on, a Foxglove WebSocket client (the protocol the
Foxglove app speaks; foxglove-sdk 0.30 serves it as subprotocol foxglove.sdk.v1) subscribes and
receives poses and estimates."""

from __future__ import annotations

import json
import re
import struct
import time
from pathlib import Path

import pytest
from e2e_support import CONFIGS, finish, start_run
from fiedler.agent.log.live import parse_address
from fiedler.agent.net.transport import free_tcp_ports
from websockets.exceptions import WebSocketException
from websockets.sync.client import connect

pytestmark = [pytest.mark.e2e]

SUBPROTOCOL = "foxglove.sdk.v1"  # foxglove-sdk 0.30 (the Foxglove app offers it)
OP_MESSAGE_DATA = 0x01


def test_parse_address_defaults_to_loopback() -> None:
    assert parse_address("8765") == ("127.0.0.1", 8765)
    assert parse_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    with pytest.raises(Exception, match=r"PORT in 1\.\.65535"):
        parse_address("localhost:http")


def test_websocket_client_receives_live_poses_and_estimates(tmp_path: Path) -> None:
    (port,) = free_tcp_ports(1)
    run = start_run(tmp_path, CONFIGS / "runtime_three.yaml", "--duration", "30",
                    "--no-report", "--live", f"127.0.0.1:{port}")
    got: dict[str, dict] = {}
    times: dict[str, list[int]] = {}
    try:
        ws = None
        deadline = time.monotonic() + 60
        while ws is None:
            try:
                ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                             open_timeout=2)
            except (OSError, WebSocketException):
                if time.monotonic() > deadline or run.proc.poll() is not None:
                    raise AssertionError("no live view server came up") from None
                time.sleep(0.2)
        with ws:
            assert ws.subprotocol == SUBPROTOCOL
            wanted = {"/robots/1/pose", "/robots/1/estimator", "/fleet/connectivity"}
            subs: dict[int, str] = {}
            chan_of: dict[int, int] = {}  # subscription id → channel id
            deadline = time.monotonic() + 60
            # until every wanted topic came, and robot 1's pose twice (what is asserted below):
            # a subscription re-sent after "Unknown channel ID" can start after the others
            while time.monotonic() < deadline and not (
                    wanted <= got.keys() and len(times.get("/robots/1/pose", ())) >= 2):
                try:
                    frame = ws.recv(timeout=1.0)
                except TimeoutError:
                    continue
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    unknown = re.fullmatch(r"Unknown channel ID: (\d+)", msg.get("message", ""))
                    if msg.get("op") == "status" and unknown:
                        # foxglove-sdk sends an advertise before it registers the channel for
                        # this client (websocket/connected_client.rs, advertise_channels): a
                        # client that answers at once can be told the channel is unknown.
                        # Ask again, as a client that reads the status would.
                        cid = int(unknown.group(1))
                        again = [sid for sid, ch in chan_of.items() if ch == cid]
                        time.sleep(0.05)
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": sid, "channelId": cid} for sid in again]}))
                        continue
                    if msg.get("op") == "advertise":
                        new = [c for c in msg["channels"] if c["topic"] in wanted]
                        for c in new:
                            assert c["encoding"] == "json"
                            json.loads(c["schema"])  # the log's JSON Schema comes along
                            sid = len(subs) + 1
                            subs[sid] = c["topic"]
                            chan_of[sid] = c["id"]
                        if new:
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                                {"id": sid, "channelId": c["id"]}
                                for sid, c in zip(range(len(subs) - len(new) + 1,
                                                        len(subs) + 1), new, strict=True)]}))
                    continue
                assert frame[0] == OP_MESSAGE_DATA
                sid, t_ns = struct.unpack_from("<IQ", frame, 1)
                topic = subs[sid]
                got[topic] = json.loads(frame[13:])
                times.setdefault(topic, []).append(t_ns)
        assert run.proc.poll() is None, "the run ended before the client got its messages"
    finally:
        run.proc.send_signal(2)  # Ctrl-C: the run stops early on purpose
        finish(run, 60)
    assert wanted <= got.keys(), f"received only {sorted(got)}"
    pose = got["/robots/1/pose"]
    assert pose["frame_id"] == "world" and set(pose["pose"]["position"]) == {"x", "y", "z"}
    est = got["/robots/1/estimator"]
    assert {"y", "z1", "z2", "w1", "w2", "lambda2_hat", "released"} <= est.keys()
    assert got["/fleet/connectivity"]["lambda2"] > 0
    # several live messages, their log times (experiment time) advancing
    assert len(times["/robots/1/pose"]) >= 2 and times["/robots/1/pose"][-1] > \
        times["/robots/1/pose"][0]
