"""Live view: the channels of the log, served over the Foxglove WebSocket protocol as written.

`fiedler record --live [HOST:]PORT` (and `fiedler run --live ...`, which passes it to its
recorder) starts foxglove-sdk's server (docs/runtime-facts.md §5) and hands it every message the
recorder writes to the MCAP file: same topic, same JSON bytes, same JSON Schema, same log time
(experiment time, ns). The Foxglove app shows the robots (`/tf`, `/robots/<id>/pose`, `/scene`),
λ̂2 against λ2 (`/robots/<id>/estimator`, `/fleet/connectivity`) while the run goes on:
"Open connection → Foxglove WebSocket → ws://127.0.0.1:8765".

Off by default. The address defaults to the loopback interface: the protocol has no
authentication, so serving on another interface (`--live 0.0.0.0:8765`) is an explicit choice.
A slow viewer never slows the recorder: the server keeps a bounded backlog per client and
drops the oldest messages of that client.
"""

from __future__ import annotations

import logging
import time

from fiedler.agent.config import ConfigError

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
BACKLOG = 2048  # [messages] per client before the server drops that client's oldest
LATCHED = frozenset({"/scene"})  # written once per log; re-sent for viewers who join late
RELATCH_S = 2.0


def parse_address(spec: str) -> tuple[str, int]:
    """'8765' → ('127.0.0.1', 8765); 'HOST:PORT' → (HOST, PORT). ConfigError when invalid."""
    host, sep, port_s = spec.strip().rpartition(":")
    if not sep:
        host, port_s = DEFAULT_HOST, spec.strip()
    host = host.strip("[]") or DEFAULT_HOST
    if not port_s.isdigit() or not 0 < int(port_s) < 65536:
        raise ConfigError(f"--live {spec!r}: expected [HOST:]PORT with PORT in 1..65535")
    return host, int(port_s)


class LiveView:
    """A Foxglove WebSocket server fed with the log's messages (see module doc)."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT) -> None:
        import foxglove

        self._fox = foxglove
        self._ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name="fiedler", host=host, port=port, context=self._ctx,
                message_backlog_size=BACKLOG,
            )
        except Exception as err:  # foxglove raises its own error types (e.g. port in use)
            raise ConfigError(f"--live {host}:{port}: cannot serve ({err})") from None
        self.host, self.port = host, self.server.port
        self._channels: dict[str, object] = {}
        self._latched: dict[str, tuple[int, bytes]] = {}
        self._last_relatch = time.monotonic()
        log.info("live view on ws://%s:%d", self.host, self.port)

    def publish(self, topic: str, schema_name: str, schema: bytes, ns: int, data: bytes) -> None:
        """One message as written to the log (JSON bytes, experiment time in ns)."""
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._fox.Channel(
                topic,
                schema=self._fox.Schema(name=schema_name, encoding="jsonschema", data=schema),
                message_encoding="json",
                context=self._ctx,
            )
        ch.log(data, log_time=ns)  # type: ignore[attr-defined]
        if topic in LATCHED:
            self._latched[topic] = (ns, data)
        now = time.monotonic()
        if now - self._last_relatch > RELATCH_S:  # viewers that connected late get the scene
            self._last_relatch = now
            for t, (t_ns, msg) in self._latched.items():
                self._channels[t].log(msg, log_time=t_ns)  # type: ignore[attr-defined]

    def close(self) -> None:
        for ch in self._channels.values():
            ch.close()  # type: ignore[attr-defined]
        self._channels.clear()
        self.server.stop()
