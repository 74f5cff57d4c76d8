"""The one line a lab process prints when something appears, goes silent or comes back.

Every line goes to the `fiedler.events` logger (shown unless -q; the CLI sets its handler up):
a stream's first data, a gap and its end (SilenceWatch), a process of the fleet up or gone
(PresenceWatch), a pose source's frames (AnnouncedSource) and a robot that answers or why not
(AnnouncedBackend). None of them touches the service it watches.
"""

from __future__ import annotations

import contextlib
import logging
import re
import threading
import time

from fiedler.agent.interfaces import DriveBackend, PoseSource

EVENTS = "fiedler.events"  # the logger of the lab lines (shown unless -q)
events = logging.getLogger(EVENTS)


class SilenceWatch:
    """Announces when a stream appears, goes silent for `silent_s` and comes back (one line
    each, on the fiedler.events logger); `seen()` on every item, `check()` now and then."""

    def __init__(self, what: str, silent_s: float = 1.0,
                 clock: object = time.monotonic) -> None:
        self.what = what
        self.silent_s = silent_s
        self.clock = clock
        self.last: float | None = None
        self.silent = False
        self._lock = threading.Lock()  # seen() on a Zenoh thread, check() on a timer

    def seen(self, detail: str = "") -> None:
        with self._lock:
            now = self.clock()  # type: ignore[operator]
            if self.last is None:
                events.info("%s: first data%s", self.what, f" ({detail})" if detail else "")
            elif self.silent:
                events.info("%s: data again after a %.1f s gap", self.what, now - self.last)
            self.last, self.silent = now, False

    def check(self) -> None:
        with self._lock:
            if self.last is None or self.silent:
                return
            quiet_for = self.clock() - self.last  # type: ignore[operator]
            if quiet_for >= self.silent_s:
                self.silent = True
                events.warning("%s: silent for %.1f s", self.what, quiet_for)


def tick_watch(watch: SilenceWatch, stop: threading.Event) -> None:
    """Check `watch` four times a second until `stop` (a daemon thread's target)."""
    while not stop.wait(0.25):
        watch.check()


class PresenceWatch:
    """The lab line for every process of the fleet that appears or leaves (liveliness tokens
    `<ns>/alive/<role>/<id>`), and at start what this process is waiting for.

    Declared on the command's own session next to the service; it never touches the service.
    """

    def __init__(self, session: object, keys: object, me: str, wants: list[str]) -> None:
        self.me = me
        self.missing = set(wants)
        self.seen: set[str] = set()
        if wants:
            events.info("%s: waiting for %s", me, ", ".join(sorted(wants)))
        self._sub = session.liveliness().declare_subscriber(  # type: ignore[attr-defined]
            f"{keys.ns}/alive/**", self._on_alive, history=True)  # type: ignore[attr-defined]

    def _on_alive(self, sample: object) -> None:
        import zenoh

        parts = str(sample.key_expr).rsplit("/", 2)  # type: ignore[attr-defined]
        who = f"{parts[-2]} {parts[-1]}" if parts[-2] in ("agent", "bridge", "vcreate") \
            else parts[-2]
        if who == self.me:
            return
        if sample.kind == zenoh.SampleKind.PUT:  # type: ignore[attr-defined]
            if who in self.seen:
                return
            self.seen.add(who)
            self.missing.discard(who)
            rest = f"; still waiting for {', '.join(sorted(self.missing))}" if self.missing \
                else ""
            events.info("%s: %s is up%s", self.me, who, rest)
        else:
            self.seen.discard(who)
            events.warning("%s: %s left (silent or stopped)", self.me, who)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()


class AnnouncedSource:
    """A PoseSource that says (fiedler.events) when its frames start, stop and resume."""

    def __init__(self, inner: PoseSource, what: str, silent_s: float = 1.0) -> None:
        self.inner = inner
        self.watch = SilenceWatch(what, silent_s)

    def read(self, timeout: float) -> object:
        frame = self.inner.read(timeout)
        if frame is not None:
            seen = [b.name for b in frame.bodies if b.pose is not None]  # type: ignore[attr-defined]
            self.watch.seen(f"{len(seen)} subjects: {', '.join(seen)}")
        else:
            self.watch.check()
        return frame

    def close(self) -> None:
        self.inner.close()

    def __getattr__(self, name: str) -> object:
        return getattr(self.inner, name)


class AnnouncedBackend:
    """A DriveBackend that says (fiedler.events) when the robot answers, and why not: the
    create backend's diagnosis ("no data from the robot ...") reaches the terminal once per
    cause instead of only the status record."""

    def __init__(self, inner: DriveBackend, what: str) -> None:
        self.inner = inner
        self.what = what
        self.last: tuple[bool, str] | None = None

    def poll(self) -> object:
        st = self.inner.poll()
        cause = re.sub(r"[0-9.]+ ?(s|bytes)\b", "", st.reason)  # type: ignore[attr-defined]
        if cause.startswith("waiting for the first"):
            cause = ""
        key = (bool(st.ok), cause)  # type: ignore[attr-defined]
        if key != self.last and (st.ok or cause):  # type: ignore[attr-defined]
            if st.ok:  # type: ignore[attr-defined]
                events.info("%s: robot answering (mode %s)", self.what, st.mode)  # type: ignore[attr-defined]
            else:
                events.warning("%s: %s", self.what, st.reason)  # type: ignore[attr-defined]
            self.last = key
        return st

    def drive(self, v: float, omega: float) -> None:
        self.inner.drive(v, omega)

    def stop(self) -> None:
        self.inner.stop()

    def close(self) -> None:
        self.inner.close()

    def __getattr__(self, name: str) -> object:
        return getattr(self.inner, name)
