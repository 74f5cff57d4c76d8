"""Zenoh configuration and session lifetime for every fiedler process.

`zenoh_config` builds a `zenoh.Config` from the experiment's `runtime:` section (optionally
on top of a Zenoh json5 file passed through), with command-line endpoints taking precedence.
Defaults work on one machine without multicast: peer mode, multicast scouting off, gossip
on (docs/libraries.md §1.1: a peer does not forward between two others; gossip lets them meet).

`open_session` is a context manager that always closes the session: an open session with
callback subscribers hangs interpreter exit, and atexit cannot close it (docs/libraries.md §1.6).
Before the process's first session it caps Zenoh's own runtime threads (`LEAN_RUNTIME`)
unless ZENOH_RUNTIME is set or FIEDLER_ZENOH_THREADS=zenoh asks for Zenoh's own pools: the cap
halves every process's wake-ups, which is most of what a frame costs on a small computer
(docs/decisions.md §46, docs/runtime.md "Zenoh's own threads").
"""

from __future__ import annotations

import json
import logging
import os
import re
import socket
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zenoh
from fiedler.agent.config import ConfigError, RuntimeConfig

if TYPE_CHECKING:
    from fiedler.agent.net.security import Identity

Security = tuple["Identity", dict[str, Any]]

log = logging.getLogger(__name__)

LEAN_RUNTIME = (
    "(rx:(handover: app),acc:(handover: app),net:(handover: app),"
    "app:(worker_threads: 1),tx:(worker_threads: 1))"
)
"""Zenoh's runtime pools for one robot's process: receive, accept and network work handed to one
`app` worker, one `tx` worker (zenoh's ZENOH_RUNTIME syntax; read when the first session opens).
Set ZENOH_RUNTIME (e.g. to "()") to use Zenoh's defaults instead. The blocking pools keep Zenoh's
default bound: closing a transport parks its worker in `block_in_place` until tasks end, and those
tasks need a worker that a new blocking thread provides. With `max_blocking_threads: 1`, two
transports closing at once (peers stopping) took the last thread, and the recorder's stop hung in
4 of 4 runs of 20 robots (docs/decisions.md §46); the extra threads exist only while a close
waits."""


def zenoh_config(
    rt: RuntimeConfig,
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    mode: str | None = None,
    config_file: str | Path | None = None,
    security: Security | None = None,
    rendezvous: bool = False,
) -> zenoh.Config:
    """The Zenoh config of one process. listen/connect/mode/config_file override rt.

    rendezvous: every other process dials this one, so it dials no peer it hears of (routers
    still): a peer that dials it while it dials the peer would share a transport of two links
    (zenoh#2806; docs/decisions.md §45, §48).

    security: (identity, access-control section) from agent.security: every endpoint must be
    tls/…, the session authenticates with the identity's certificate under the fleet CA
    (mutual TLS) and enforces the fleet's access-control rules.
    """
    path = config_file or rt.zenoh_config
    if path is not None:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as err:
            raise ConfigError(f"{p}: cannot read Zenoh config ({err.strerror})") from None
        try:
            cfg = zenoh.Config.from_json5(text)
        except zenoh.ZError as err:
            raise ConfigError(f"{p}: invalid Zenoh json5: {zenoh_message(err)}") from None
    else:
        cfg = zenoh.Config()
    _insert(cfg, "mode", mode or rt.zenoh_mode)
    listen_eps = list(listen) or list(rt.listen)
    connect_eps = list(connect) or list(rt.connect)
    for kind, eps in (("listen", listen_eps), ("connect", connect_eps)):
        for ep in eps:
            check_endpoint(ep, kind)
    if listen_eps:
        _insert(cfg, "listen/endpoints", listen_eps)
    if connect_eps:
        _insert(cfg, "connect/endpoints", connect_eps)
        _insert(cfg, "connect/exit_on_failure", False)
    if path is None:
        _insert(cfg, "scouting/multicast/enabled", rt.multicast_scouting)
        if rt.multicast_interface:
            _insert(cfg, "scouting/multicast/interface", rt.multicast_interface)
        _insert(cfg, "scouting/gossip/enabled", rt.gossip)
        # One dialer per pair of peers: with Zenoh's default ("always") both peers dial, and
        # 72 % of a fleet's transports carried two links. A partition past the lease then
        # expires the links one at a time, the reconnect is merged into the stale transport
        # and declarations are never re-sent: a one-way split that never heals (zenoh#2806;
        # docs/decisions.md §45). Only a process that listens where it says can wait to be
        # dialed: a tool on Zenoh's default listener (plain tcp/[::]:0, no use to a TLS
        # fleet) keeps dialing everyone it hears of.
        if listen_eps:
            _insert(cfg, "scouting/gossip/autoconnect_strategy", AUTOCONNECT_STRATEGY)
        if rendezvous and listen_eps:
            _insert(cfg, "scouting/gossip/autoconnect", RENDEZVOUS_AUTOCONNECT)
        _insert(cfg, "transport/link/tx/lease", rt.lease_ms)
        # Zenoh's default is 2 batches per priority and a drop after 1 ms: a burst of six
        # express mocap poses into the recorder's link on a loaded 2-core machine overflowed
        # it (17 % of /tf lost). 16 batches absorb a burst; the drop rule stays
        # (agent/net/streams.py recovers what is still dropped for the recorder).
        _insert(cfg, "transport/link/tx/queue/size", dict.fromkeys(_PRIORITIES, TX_QUEUE_BATCHES))
        # Zenoh reassembles messages of up to 1 GiB by default: a flood of huge samples would
        # sit in a process's memory before any fiedler code could reject it. No fiedler
        # payload exceeds wire.MAX_SAMPLE_BYTES (≈ 51 kB: a MocapFrame of 999 robots).
        _insert(cfg, "transport/link/rx/max_message_size", MAX_MESSAGE_BYTES)
    if security is not None:
        from fiedler.agent.net.security import check_endpoints, tls_config

        identity, acl = security
        check_endpoints([*listen_eps, *connect_eps])
        _insert(cfg, "transport/link/tls", tls_config(identity))
        _insert(cfg, "access_control", acl)
    return cfg


TX_QUEUE_BATCHES = 16
MAX_MESSAGE_BYTES = 64 * 1024
"""[B] largest Zenoh message a fiedler process accepts (fiedler's largest: ≈ 51 kB)."""
AUTOCONNECT_STRATEGY = {"peer": {"to_router": "always", "to_peer": "greater-zid"}}
"""Gossip dials a discovered peer only from the side with the greater Zenoh id."""
RENDEZVOUS_AUTOCONNECT = {"peer": ["router"]}
"""What a rendezvous dials of what gossip tells it: routers only (its peers dial it)."""
_PRIORITIES = ("control", "real_time", "interactive_high", "interactive_low", "data_high", "data",
               "data_low", "background")


def _insert(cfg: zenoh.Config, key: str, value: object) -> None:
    try:
        cfg.insert_json5(key, json.dumps(value))
    except zenoh.ZError as err:
        raise ConfigError(f"zenoh config {key}={value!r}: {zenoh_message(err)}") from None


_ENDPOINT = re.compile(r"^(?P<proto>[a-z0-9-]+)/(?P<addr>[^?#]+)(?:[?#].*)?$")
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")


def check_endpoint(ep: str, kind: str = "listen") -> None:
    """Refuse a malformed Zenoh endpoint with one line (Zenoh's own error names the Rust source
    file of the build machine and hides which endpoint it means)."""
    m = _ENDPOINT.match(ep)
    if m is None:
        raise ConfigError(f"{kind} endpoint {ep!r}: not of the form <protocol>/<address>, "
                          "e.g. tcp/192.168.1.10:7447")
    if m["proto"] not in _IP_PROTOCOLS:
        return
    host, sep, port = m["addr"].rpartition(":")
    lo = 0 if kind == "listen" else 1
    if not sep or not host or not port.isdigit() or not lo <= int(port) <= 65535:
        raise ConfigError(f"{kind} endpoint {ep!r}: needs <host>:<port> with a port in "
                          f"{lo}..65535, e.g. {m['proto']}/192.168.1.10:7447")


def zenoh_message(err: BaseException) -> str:
    """Zenoh's error text as one readable line: no Rust source paths, no Json5Err wrapper."""
    text = str(err)
    m = re.search(r'Json5Err\(Message \{ msg: "(.*?)", location', text, re.S)
    if m:
        text = m.group(1)
    text = re.sub(r"\s+at \S+\.rs:\d+\.?", "", text)
    text = re.sub(r"\s+", " ", text).strip(" .")
    return text.replace("[", "").replace("]", "")


@contextmanager
def open_session(cfg: zenoh.Config) -> Iterator[zenoh.Session]:
    """Open a Zenoh session and close it on every exit path."""
    if os.environ.get("FIEDLER_ZENOH_THREADS", "lean") != "zenoh":
        os.environ.setdefault("ZENOH_RUNTIME", LEAN_RUNTIME)
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as err:
        msg = zenoh_message(err)
        hint = ""
        if "Address already in use" in msg:
            hint = " (another process listens there: pick another port or stop it)"
        elif "Cannot assign requested address" in msg:
            hint = " (that address is not one of this machine's interfaces)"
        elif "lookup address" in msg:
            hint = " (a host name in --listen/--connect does not resolve)"
        raise ConfigError(f"cannot open Zenoh session: {msg}{hint}") from None
    try:
        yield session
    finally:
        close_session(session)


def close_session(session: zenoh.Session) -> None:
    """Close a session, idempotently; a failing close is logged, never raised."""
    try:
        if not session.is_closed():
            session.close()
    except zenoh.ZError as err:  # pragma: no cover - closing twice or a broken link
        log.warning("zenoh session close failed: %s", err)


def free_tcp_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """n distinct TCP ports that were free a moment ago (held open together while chosen)."""
    socks: list[socket.socket] = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind((host, 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def tcp_endpoint(port: int, host: str = "127.0.0.1", *, tls: bool = False) -> str:
    """A TCP endpoint; tls=True: the same port with TLS on top (security on)."""
    return f"{'tls' if tls else 'tcp'}/{host}:{port}"
