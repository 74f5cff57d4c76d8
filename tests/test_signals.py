"""Stop flags set by signals (runtime/signals.py): the handler takes no lock, so a SIGTERM that
lands while the main thread is inside the stop event's own critical section still stops the
process, where `Event.set()` in the handler deadlocks it (the naive control below)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

# The main thread holds the event's internal lock when the signal lands: exactly the state of
# a thread inside `stop.wait(...)` between taking the condition and sleeping on it.
CHILD = textwrap.dedent("""
    import os, signal, sys, threading, time
    from fiedler.agent.runtime.signals import signal_event

    def naive():
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        return stop

    if sys.argv[1] == "naive":
        stop = naive()
        calls = []
    else:
        calls = []
        ctx = signal_event([signal.SIGTERM], on_first=calls.append)
        stop = ctx.__enter__()
    print("armed", flush=True)
    with stop._cond:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)  # the handler runs here, in this thread, with the lock held
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
    print("set" if stop.wait(5.0) else "not set", calls, flush=True)
""")


def run_child(kind: str, after_armed_s: float) -> tuple[str, str] | None:
    """(stdout, stderr) of the child, or None if it has not ended `after_armed_s` after it
    said it was about to signal itself (the time before that is Python's start-up, unbounded
    on a loaded machine, and not what is measured)."""
    proc = subprocess.Popen([sys.executable, "-c", CHILD, kind], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline().strip()
        assert first == "armed", (first, proc.stderr and proc.stderr.read())
        out, err = proc.communicate(timeout=after_armed_s)
        return out, err
    except subprocess.TimeoutExpired:
        return None
    finally:
        proc.kill()
        proc.wait()


def test_a_signal_inside_the_events_critical_section_still_stops_the_process() -> None:
    done = run_child("relay", after_armed_s=20.0)
    assert done is not None, "the process deadlocked on its own stop event"
    # set, and on_first ran once for two signals, with the signal's number
    assert done[0].split() == ["set", f"[{int(signal.SIGTERM)}]"], done


def test_control_event_set_in_the_handler_deadlocks_there() -> None:
    """Why the relay exists: the same child with `stop.set()` in the handler never ends."""
    # the child has 0.1 s of sleeps left once armed: 3 s is 30 times that
    done = run_child("naive", after_armed_s=3.0)
    assert done is None, f"expected a deadlock, got {done!r}"


def test_previous_handlers_come_back_and_the_relay_thread_ends() -> None:
    import threading

    from fiedler.agent.runtime.signals import signal_event

    before = signal.getsignal(signal.SIGUSR2)
    with signal_event([signal.SIGUSR2]) as stop:
        os.kill(os.getpid(), signal.SIGUSR2)
        assert stop.wait(5.0)
    assert signal.getsignal(signal.SIGUSR2) is before
    deadline = time.monotonic() + 5.0
    while any(t.name == "signal-relay" for t in threading.enumerate()):
        assert time.monotonic() < deadline, "the relay thread outlived its context"
        time.sleep(0.01)


@pytest.mark.e2e
def test_a_child_that_misses_its_stop_deadline_logs_its_stacks_before_the_kill(tmp_path) -> None:
    """`fiedler run`'s escalation: SIGUSR1 makes a fiedler process print every thread's stack
    (faulthandler) and go on running; the stack names the function it is stuck in."""
    script = textwrap.dedent("""
        import signal, sys, time
        from fiedler.agent.runtime.signals import dump_stacks_on
        dump_stacks_on()
        def stuck_in_teardown():
            print("ready", flush=True)
            time.sleep(30)
        stuck_in_teardown()
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGUSR1)
        time.sleep(0.5)
        assert proc.poll() is None, "the dump must not end the process"
    finally:
        proc.kill()
        _, err = proc.communicate(timeout=10)
    assert "stuck_in_teardown" in err, err


@pytest.mark.e2e
@pytest.mark.light
def test_children_late_to_stop_are_dumped_and_killed_together(tmp_path) -> None:
    """A starved 40-robot run never ended: each agent late to stop got its stack dump, 0.3 s
    and its kill one after another, then the bridges. Twelve children that ignore SIGTERM are
    all dumped (each log names where it hangs) and killed within one deadline, one dump wait
    and one reaping second (serially: at least 12 × 0.3 s more)."""
    from fiedler.agent.runtime.orchestrator import DUMP_WAIT_S, Child, Fleet

    script = textwrap.dedent("""
        import signal, time
        from fiedler.agent.runtime.signals import dump_stacks_on
        dump_stacks_on()
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        def stuck_in_undeclare():
            print("ready", flush=True)
            time.sleep(60)
        stuck_in_undeclare()
    """)
    children = [Child(f"agent-{i}", "agent", [sys.executable, "-c", script],
                      tmp_path / f"agent-{i}.log") for i in range(12)]
    fleet = Fleet(children)
    fleet.start()
    try:
        deadline = time.monotonic() + 60
        while not all("ready" in c.log_path.read_text() for c in children):
            assert time.monotonic() < deadline, "the children did not start"
            time.sleep(0.05)
        timeout = 0.5
        t0 = time.monotonic()
        fleet.stop_role("agent", timeout)
        took = time.monotonic() - t0
    finally:
        fleet.kill_group()
    assert all(c.killed and c.proc.poll() is not None for c in children)
    assert all("stuck_in_undeclare" in c.log_path.read_text() for c in children)
    # one deadline + one dump wait + one reaping second, and 0.9 s for a loaded machine;
    # serially it was ≥ 0.5 + 12 × 0.3 = 4.1 s
    assert took < timeout + DUMP_WAIT_S + 1.0 + 0.9, took
