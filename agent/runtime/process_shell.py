"""The shell every fiedler process runs its service in: a stop flag set by SIGINT/SIGTERM with a
deadline, the fleet namespace, and one Zenoh session opened as this process's identity.

The commands (agent/cli/) parse their flags and call `serve` with a body; the body is the
service (agent/runtime/processes.py, emulators.py). Nothing here parses a command line.
"""

from __future__ import annotations

import contextlib
import faulthandler
import logging
import os
import re
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import zenoh
from fiedler.agent.config import ConfigError, ExperimentConfig
from fiedler.agent.net import wire
from fiedler.agent.net.transport import open_session, zenoh_config
from fiedler.agent.runtime.signals import dump_stacks_on, signal_event

STOP_DEADLINE_S = 30.0  # [s] after SIGINT/SIGTERM a process exits, finished or not (above
# every deadline `fiedler run` gives its children, 20 s for the recorder)


ORPHAN_DEADLINE_S = 2.0  # [s] the same for a child whose `fiedler run` died (issue 10: < 3 s)

Body = Callable[[zenoh.Session, ExperimentConfig, wire.KeySpace, threading.Event], None]


@dataclass(frozen=True)
class Endpoints:
    """Where a process's session goes: the fleet namespace (None: from the config), the Zenoh
    endpoints to listen on and connect to (added to runtime.listen/connect), a base json5,
    and whether every other process dials this one (transport.zenoh_config's rendezvous)."""

    fleet: str | None = None
    listen: Sequence[str] = ()
    connect: Sequence[str] = ()
    zenoh_config: Path | None = None
    rendezvous: bool = False


def _hard_exit(signum: int) -> None:
    # no logging here: the stuck thread may hold a handler's lock
    os.write(2, f"did not stop in time after signal {signum}: exiting now\n".encode())
    with contextlib.suppress(Exception):
        faulthandler.dump_traceback(all_threads=True)  # where it hung, for the log
    os._exit(128 + signum)


@contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """A stop flag set by SIGINT or SIGTERM (the service loops poll it)."""
    parent = os.getppid()

    def first(signum: int) -> None:
        # A stop that hangs is still a stop. An orphan (its `fiedler run` died: the signal is
        # PR_SET_PDEATHSIG's, and nobody escalates to SIGKILL) has ORPHAN_DEADLINE_S to zero
        # its robot and leave; anything else STOP_DEADLINE_S.
        orphan = os.getppid() != parent
        t = threading.Timer(ORPHAN_DEADLINE_S if orphan else STOP_DEADLINE_S, _hard_exit,
                            (signum,))
        t.daemon = True
        t.start()

    dump_stacks_on()  # `fiedler run` asks a child that misses its deadline where it hangs
    with signal_event((signal.SIGINT, signal.SIGTERM), on_first=first) as stop:
        yield stop


def fast_exit(code: int) -> None:
    """Flush the logs and standard streams, then end the process at once (os._exit)."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)


def fleet_name(cfg: ExperimentConfig, fleet: str | None) -> str:
    """The fleet namespace: --fleet, else runtime.fleet, else the sanitized config name."""
    name = fleet or cfg.runtime.fleet or re.sub(r"[^A-Za-z0-9_-]+", "_", cfg.name) or "fleet"
    try:
        wire.KeySpace(name)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    return name


def serve(
    cfg: ExperimentConfig,
    where: Endpoints,
    body: Body,
    *,
    identity: str,
    config_path: str | Path | None = None,
    mode: str | None = None,
) -> None:
    """Open this process's session (as `identity` when security is on) and run body.

    config_path: the experiment file, where a relative `security.credentials` is resolved.
    """
    from fiedler.agent.net.security import session_security

    keys = wire.KeySpace(fleet_name(cfg, where.fleet))
    zc = zenoh_config(cfg.runtime, listen=where.listen, connect=where.connect, mode=mode,
                      config_file=where.zenoh_config, rendezvous=where.rendezvous,
                      security=session_security(cfg, config_path, identity, keys))
    with stop_on_signals() as stop, open_session(zc) as session:
        body(session, cfg, keys, stop)
