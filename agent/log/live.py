"""Live view: the channels of the log, served over the Foxglove WebSocket protocol as written.

`fiedler record --live [HOST:]PORT` (and `fiedler run --live ...`, which passes it to its
recorder and prints the address on its terminal) starts foxglove-sdk's server
(docs/runtime-facts.md §5) and hands it every message the recorder writes to the MCAP file:
same topic, same JSON bytes, same JSON Schema, same log time (experiment time, ns). The
Foxglove app and Lichtblick show the robots (`/tf`, `/robots/<id>/pose`, `/scene`), λ̂2 against
λ2 (`/robots/<id>/estimator`, `/fleet/connectivity`) while the run goes on: "Open connection →
Foxglove WebSocket → ws://127.0.0.1:8765".

Both names of the protocol are served: foxglove-sdk 0.30 accepts only the subprotocol
`foxglove.sdk.v1` (the Foxglove app) and answers HTTP 400 to `foxglove.websocket.v1`
(Lichtblick, older Foxglove Studio, ws-protocol clients), the same protocol under its former
name. So foxglove's server listens on an ephemeral loopback port and a small front end
(`_Front`) listens on HOST:PORT: it reads each client's upgrade request, renames an offer of
only the old name to the new one and the server's answer back, then copies bytes both ways
untouched (docs/decisions.md §32). A request that is not HTTP gets 400 from the front end; one
that offers neither name gets foxglove's 400.

Off by default. The address defaults to the loopback interface: the protocol has no
authentication, so serving on another interface (`--live 0.0.0.0:8765`) is an explicit choice.
A slow viewer never slows the recorder: the front end buffers at most BUFFER_MAX bytes per
direction and client and then stops reading, the server keeps a bounded backlog per client
and drops the oldest messages of that client, and the recorder only ever hands messages to
the server.
"""

from __future__ import annotations

import contextlib
import logging
import re
import selectors
import socket
import threading
import time

from fiedler.agent.config import ConfigError

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
BACKLOG = 2048  # [messages] per client before the server drops that client's oldest
LATCHED = frozenset({"/scene"})  # written once per log; re-sent for viewers who join late
RELATCH_S = 2.0
NEW_NAME = b"foxglove.sdk.v1"  # the only subprotocol foxglove-sdk 0.30 accepts
OLD_NAME = b"foxglove.websocket.v1"  # the same protocol as Lichtblick and Studio name it
HEAD_MAX = 16 * 1024  # [bytes] of an upgrade request or answer; browsers send ~0.5 KiB
HANDSHAKE_S = 10.0  # [s] for a client's request and the server's answer, then it is closed
LINGER_S = 5.0  # [s] to hand what is buffered to a peer after the other side closed
BUFFER_MAX = 1 << 20  # [bytes] per direction and client before the front end stops reading
CLIENTS_MAX = 32  # connections at once; more are closed as they come
CHUNK = 64 * 1024
BAD_REQUEST = b"HTTP/1.1 400 Bad Request\r\nConnection: close\r\nContent-Length: 0\r\n\r\n"
_REQUEST_LINE = re.compile(rb"[A-Z]+ \S+ HTTP/1\.[01]")
_TOKEN = re.compile(rb"[!#$%&'*+.^_`|~0-9A-Za-z-]+")


def parse_address(spec: str) -> tuple[str, int]:
    """'8765' → ('127.0.0.1', 8765); 'HOST:PORT' → (HOST, PORT). ConfigError when invalid."""
    host, sep, port_s = spec.strip().rpartition(":")
    if not sep:
        host, port_s = DEFAULT_HOST, spec.strip()
    host = host.strip("[]") or DEFAULT_HOST
    if not port_s.isdigit() or not 0 < int(port_s) < 65536:
        raise ConfigError(f"--live {spec!r}: expected [HOST:]PORT with PORT in 1..65535")
    return host, int(port_s)


def live_url(host: str, port: int) -> str:
    return f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"


def listen(host: str, port: int) -> socket.socket:
    """The front end's listening socket; ConfigError (one line) when HOST:PORT cannot serve."""
    try:
        family = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0][0]
        sock = socket.socket(family, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as servers do
            sock.bind((host, port))
            sock.listen(64)
        except OSError:
            sock.close()
            raise
        return sock
    except OSError as err:  # in use, no such interface, unknown host name
        raise ConfigError(f"--live {host}:{port}: cannot serve ({err.strerror or err})") \
            from None


def check_serveable(spec: str) -> tuple[str, int]:
    """`fiedler run` asks before any process starts, so a taken port costs one line, not a
    recorder that dies under a starting fleet; the recorder binds it again moments later."""
    host, port = parse_address(spec)
    listen(host, port).close()
    return host, port


def rewrite_request(head: bytes) -> tuple[bytes, bool] | None:
    """A client's upgrade request as foxglove-sdk accepts it, and whether the answer must be
    renamed back; None when `head` (up to the blank line) is not an HTTP request."""
    lines = head.split(b"\r\n")
    if not _REQUEST_LINE.fullmatch(lines[0]):
        return None
    offered: list[bytes] = []
    for line in lines[1:]:
        name, sep, value = line.partition(b":")
        if not sep or not _TOKEN.fullmatch(name):
            return None
        if name.lower() == b"sec-websocket-protocol":
            offered += [t.strip() for t in value.split(b",")]
    if OLD_NAME not in offered or NEW_NAME in offered:
        return head, False  # foxglove decides: accepts the new name, 400 for neither
    kept = [ln for ln in lines if ln.partition(b":")[0].lower() != b"sec-websocket-protocol"]
    return b"\r\n".join([*kept, b"Sec-WebSocket-Protocol: " + NEW_NAME]), True


def rewrite_response(head: bytes) -> bytes:
    """The server's answer with the subprotocol the client asked for. Sec-WebSocket-Accept is
    a hash of the client's key alone, so it stays valid."""
    lines = head.split(b"\r\n")
    if not lines[0].startswith(b"HTTP/1.1 101"):
        return head  # a refusal goes back as it is
    return b"\r\n".join(b"Sec-WebSocket-Protocol: " + OLD_NAME
                        if ln.partition(b":")[0].lower() == b"sec-websocket-protocol" else ln
                        for ln in lines)


class _Link:
    """One client and its connection to foxglove's server, with a bounded buffer each way."""

    def __init__(self, client: socket.socket) -> None:
        self.client = client
        self.server: socket.socket | None = None
        self.to_server = bytearray()
        self.to_client = bytearray()
        self.head = bytearray()  # the request, then the answer, until their blank line
        self.phase = "request"  # → "answer" → "pipe"
        self.rename = False
        self.closing = False  # one side is gone: hand over what is buffered, then close
        self.deadline = time.monotonic() + HANDSHAKE_S


class _Front:
    """The front end (see module doc): one daemon thread, `selectors`, non-blocking sockets.
    Nothing a client sends reaches the recorder's thread; an error closes that client only."""

    def __init__(self, listener: socket.socket, upstream: tuple[str, int]) -> None:
        self.upstream = upstream
        self.listener = listener
        listener.setblocking(False)
        self.sel = selectors.DefaultSelector()
        self.sel.register(listener, selectors.EVENT_READ, None)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self.sel.register(self._wake_r, selectors.EVENT_READ, None)
        self.links: set[_Link] = set()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="live-front", daemon=True)
        self.thread.start()

    def close(self) -> None:
        self._stop.set()
        with contextlib.suppress(OSError):  # the select times out within 1 s anyway
            self._wake_w.send(b"x")
        self.thread.join(2.0)
        if self.thread.is_alive():  # pragma: no cover - a wedged thread only leaks its sockets
            log.warning("live view: front end did not stop")
            return
        for link in list(self.links):
            self._drop(link)
        for s in (self.listener, self._wake_r, self._wake_w):
            s.close()
        self.sel.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready = self.sel.select(timeout=1.0)
                for key, mask in ready:
                    if key.data is None:
                        if key.fileobj is self.listener:
                            self._accept()
                        else:
                            self._wake_r.recv(64)
                    elif key.data[0] in self.links:
                        self._step(key.data[0], key.data[1], mask)
                now = time.monotonic()
                for link in [lk for lk in self.links if lk.deadline < now]:
                    self._drop(link)  # a silent client, a stalled handshake or linger
            except Exception:  # pragma: no cover - never let a client end the live view
                log.exception("live view: front end error")

    def _accept(self) -> None:
        for _ in range(16):
            try:
                sock, _ = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as err:  # e.g. out of file descriptors: try again later
                log.warning("live view: accept failed: %s", err)
                return
            if len(self.links) >= CLIENTS_MAX:
                sock.close()
                continue
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            link = _Link(sock)
            self.links.add(link)
            self.sel.register(sock, selectors.EVENT_READ, (link, "client"))

    def _step(self, link: _Link, side: str, mask: int) -> None:
        try:
            if mask & selectors.EVENT_WRITE:
                self._send(link, side)
            if mask & selectors.EVENT_READ and link in self.links:
                self._receive(link, side)
        except OSError as err:  # reset, refused, broken pipe: this client only
            log.debug("live view: client dropped: %s", err)
            self._drop(link)
            return
        except Exception:  # pragma: no cover - a bug costs that client, never the recorder
            log.exception("live view: client dropped")
            self._drop(link)
            return
        if link in self.links:
            self._settle(link)

    def _send(self, link: _Link, side: str) -> None:
        sock, buf = (link.client, link.to_client) if side == "client" \
            else (link.server, link.to_server)
        if buf and sock is not None:
            del buf[:sock.send(buf, socket.MSG_NOSIGNAL)]

    def _receive(self, link: _Link, side: str) -> None:
        sock = link.client if side == "client" else link.server
        assert sock is not None
        data = sock.recv(CHUNK)
        if not data:  # that side is done: what it sent still goes to the other
            link.closing = True
            link.deadline = time.monotonic() + LINGER_S
            return
        if side == "client":
            if link.phase == "request":
                self._request(link, data)
            else:
                link.to_server += data
        elif link.phase == "answer":
            self._answer(link, data)
        else:
            link.to_client += data

    def _request(self, link: _Link, data: bytes) -> None:
        link.head += data
        end = link.head.find(b"\r\n\r\n")
        if end < 0:
            if len(link.head) > HEAD_MAX:
                self._refuse(link)
            return
        done = rewrite_request(bytes(link.head[:end]))
        if done is None:
            self._refuse(link)
            return
        head, link.rename = done
        link.to_server += head + bytes(link.head[end:])
        link.head.clear()
        link.phase = "answer"
        server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        server.setblocking(False)
        server.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        link.server = server
        self.sel.register(server, selectors.EVENT_WRITE, (link, "server"))
        server.connect_ex(self.upstream)  # loopback; a failure shows at the first send

    def _answer(self, link: _Link, data: bytes) -> None:
        link.head += data
        end = link.head.find(b"\r\n\r\n")
        if end < 0:
            if len(link.head) > HEAD_MAX:
                self._drop(link)
            return
        head = bytes(link.head[:end])
        link.to_client += (rewrite_response(head) if link.rename else head) \
            + bytes(link.head[end:])
        link.head.clear()
        link.phase = "pipe"
        link.deadline = float("inf")  # a viewer may stay as long as it likes

    def _refuse(self, link: _Link) -> None:
        link.to_client[:] = BAD_REQUEST
        link.closing = True
        link.deadline = time.monotonic() + LINGER_S

    def _settle(self, link: _Link) -> None:
        """Each socket's interest: read while the buffer it fills has room (and nothing is
        closing), write while its own buffer holds bytes. A full buffer stops the reading,
        so a slow client backs up into foxglove's per-client backlog, which drops."""
        if link.closing and not link.to_client and not (link.server and link.to_server):
            self._drop(link)
            return
        open_ = not link.closing
        self._interest(link.client, "client", link,
                       open_ and len(link.to_server) < BUFFER_MAX, bool(link.to_client))
        if link.server is not None:
            self._interest(link.server, "server", link, open_ and link.phase != "request"
                           and len(link.to_client) < BUFFER_MAX, bool(link.to_server))

    def _interest(self, sock: socket.socket, side: str, link: _Link, read: bool,
                  write: bool) -> None:
        events = (selectors.EVENT_READ if read else 0) | (selectors.EVENT_WRITE if write else 0)
        key = self.sel.get_map().get(sock)
        if key is None:
            if events:
                self.sel.register(sock, events, (link, side))
        elif not events:
            self.sel.unregister(sock)
        elif events != key.events:
            self.sel.modify(sock, events, key.data)

    def _drop(self, link: _Link) -> None:
        self.links.discard(link)
        for sock in (link.client, link.server):
            if sock is None:
                continue
            if sock in self.sel.get_map():
                self.sel.unregister(sock)
            sock.close()


class LiveView:
    """A Foxglove WebSocket server fed with the log's messages, behind the front end that
    serves both names of its subprotocol (see module doc)."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT) -> None:
        import foxglove

        listener = listen(host, port)  # first: the user's port is what can be taken
        self._fox = foxglove
        self._ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name="fiedler", host="127.0.0.1", port=0, context=self._ctx,
                message_backlog_size=BACKLOG,
            )
        except Exception as err:  # foxglove raises its own error types
            listener.close()
            raise ConfigError(f"--live {host}:{port}: cannot serve ({err})") from None
        self.host, self.port = host, listener.getsockname()[1]
        self._front = _Front(listener, ("127.0.0.1", self.server.port))
        self._channels: dict[str, object] = {}
        self._latched: dict[str, tuple[int, bytes]] = {}
        self._last_relatch = time.monotonic()
        log.info("live view on %s (foxglove-sdk on 127.0.0.1:%d behind it)",
                 live_url(self.host, self.port), self.server.port)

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
        self._front.close()
