"""Stop flags set by signals, without taking a lock inside a signal handler.

A Python signal handler runs in the main thread between two bytecodes, possibly while that
thread holds a lock it is about to release. `threading.Event.set()` takes the event's internal
(non-reentrant) lock, so an `Event.set()` in a handler can deadlock the main thread if the
signal lands while it is inside `Event.wait()` on the same event; a `threading.Timer` started
there takes the threading module's own locks. Here the handler only writes the signal number
into a pipe; a relay thread reads it and does everything else (sets the event, starts the
deadline timer, logs) in an ordinary thread, where taking locks is safe.

`dump_stacks_on(SIGUSR1)` registers faulthandler, whose dump is async-signal-safe C and works
even when the main thread is stuck inside native code: `fiedler run` sends it to a child that
missed its stop deadline, so that child's log shows where it hung before the SIGKILL.
"""

from __future__ import annotations

import contextlib
import faulthandler
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Iterator

log = logging.getLogger(__name__)

DUMP_SIGNAL = signal.SIGUSR1  # "print every thread's stack to stderr" (faulthandler)


def dump_stacks_on(signum: int = DUMP_SIGNAL) -> None:
    """On `signum`, write every thread's Python stack to stderr and go on running."""
    with contextlib.suppress(RuntimeError, ValueError, OSError):  # no usable stderr
        faulthandler.register(signum, file=sys.stderr, all_threads=True, chain=False)


class StopFlag(threading.Event):
    """Set at the first signal; `count` says how many came (a second Ctrl-C means hurry)."""

    def __init__(self) -> None:
        super().__init__()
        self.count = 0


@contextlib.contextmanager
def signal_event(
    signals: Iterable[int], on_first: Callable[[int], None] | None = None
) -> Iterator[StopFlag]:
    """An event set when one of `signals` arrives; `on_first(signum)` runs once, on the relay
    thread, at the first one. The previous handlers come back on exit."""
    stop = StopFlag()
    r, w = os.pipe()
    os.set_blocking(w, False)  # a handler must never block: a full pipe loses a duplicate only

    def relay() -> None:
        first = True
        while True:
            try:
                data = os.read(r, 64)
            except OSError:
                return
            if not data:
                return  # write end closed: the context is over
            for signum in data:
                log.info("signal %d: stopping", signum)
                stop.count += 1  # only this thread writes it
                if first and on_first is not None:
                    first = False
                    on_first(signum)
            stop.set()

    thread = threading.Thread(target=relay, name="signal-relay", daemon=True)
    thread.start()

    def handler(signum: int, _frame: object) -> None:
        with contextlib.suppress(OSError):  # EAGAIN: the relay already has a byte to read
            os.write(w, bytes((signum & 0xFF,)))

    old = {s: signal.signal(s, handler) for s in signals}
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        os.close(w)
        thread.join(timeout=1.0)
        with contextlib.suppress(OSError):
            os.close(r)
