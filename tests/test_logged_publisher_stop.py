"""A logged publisher's undeclare never waits on the GIL it holds (docs/decisions.md §46).

zenoh-python's `AdvancedPublisher.undeclare()` ends the publisher's heartbeat task while it holds
the GIL. With Zenoh's runtime capped to one worker (the default since session 12) that worker
may be waiting for the GIL to run a subscriber callback, and then neither moves: agents' stops
hung so in a suite run and in 20-robot runs. Here a real outside process floods a subscriber
whose callback runs on Zenoh's thread (as the agent's mocap subscriber does), while the child
declares, uses and undeclares logged publishers over and over. The raw `undeclare()` hangs
within a few rounds; `LoggedPublisher.undeclare` must not.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from fiedler.agent.net import transport

ROUNDS = 40
ROUND_LIMIT_S = 20.0
"""[s] one round takes ~0.05 s (20 puts 2 ms apart, then the undeclare); a hung one never
ends. 400× a round, so a loaded 2-core machine cannot pass for a hang."""

CHILD = textwrap.dedent("""
    import faulthandler, os, subprocess, sys, time
    os.environ["ZENOH_RUNTIME"] = {runtime!r}
    import zenoh
    from fiedler.agent.config import RuntimeConfig
    from fiedler.agent.net.streams import declare_logged_publisher
    from fiedler.agent.net.transport import tcp_endpoint, zenoh_config
    port, flood_port, rounds, limit = {port}, {flood_port}, {rounds}, {limit}

    def session(listen, connect=None):
        return zenoh.open(zenoh_config(RuntimeConfig(), listen=[tcp_endpoint(listen)],
                                       connect=[tcp_endpoint(connect)] if connect else []))

    if sys.argv[1:2] == ["flood"]:
        parent = int(sys.argv[2])
        s = session(flood_port, port)
        pub = s.declare_publisher("lps/flood")
        while os.getppid() == parent:  # a hung parent leaves through faulthandler: so do we
            pub.put(b"x" * 100)
            time.sleep(0.0005)
        os._exit(0)
    s = session(port)
    flood = subprocess.Popen([sys.executable, __file__, "flood", str(os.getpid())],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    calls = [0]

    def on_sample(sample):
        calls[0] += sum(range(200))  # Python work, under the GIL, on Zenoh's thread

    sub = s.declare_subscriber("lps/flood", zenoh.handlers.Callback(on_sample, indirect=False))
    deadline = time.monotonic() + 60
    while calls[0] == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert calls[0], "the flood never arrived"
    try:
        for r in range(rounds):
            faulthandler.dump_traceback_later(limit, exit=True)  # C thread: needs no GIL
            pub = declare_logged_publisher(s, f"lps/logged/{{r}}")
            for _ in range(20):
                pub.put(b"y")
                time.sleep(0.002)
            pub.undeclare()
            faulthandler.cancel_dump_traceback_later()
        print("rounds done", flush=True)
    finally:
        flood.kill()
        sub.undeclare()
        s.close()
""")


@pytest.mark.e2e
@pytest.mark.light
def test_a_logged_publisher_undeclares_while_a_callback_waits_for_the_gil(
        tmp_path: Path) -> None:
    port, flood_port = transport.free_tcp_ports(2)
    script = tmp_path / "child.py"
    script.write_text(CHILD.format(runtime=transport.LEAN_RUNTIME, port=port,
                                   flood_port=flood_port, rounds=ROUNDS, limit=ROUND_LIMIT_S))
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=ROUNDS * ROUND_LIMIT_S + 60)
    assert proc.returncode == 0 and "rounds done" in proc.stdout, proc.stderr[-3000:]



RUNTIME_CHILD = textwrap.dedent("""
    import os, time
    from fiedler.agent.config import RuntimeConfig
    from fiedler.agent.net.transport import open_session, tcp_endpoint, zenoh_config
    with open_session(zenoh_config(RuntimeConfig(), listen=[tcp_endpoint({port})])) as s:
        s.declare_publisher("fiedler/test/x").put(b"1")
        time.sleep(0.5)
        print("RUNTIME", os.environ.get("ZENOH_RUNTIME") is not None,
              len(os.listdir("/proc/self/task")))
""")


def _session_threads(tmp_path: Path, choice: str | None) -> tuple[bool, int]:
    """(whether ZENOH_RUNTIME was set, the process's threads) of a child with one session."""
    script = tmp_path / f"child-{choice}.py"
    script.write_text(RUNTIME_CHILD.format(port=transport.free_tcp_ports(1)[0]))
    env = {k: v for k, v in os.environ.items()
           if k not in ("ZENOH_RUNTIME", "FIEDLER_ZENOH_THREADS")}
    if choice is not None:
        env["FIEDLER_ZENOH_THREADS"] = choice
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         env=env, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    _, capped, threads = next(ln for ln in out.stdout.splitlines()
                              if ln.startswith("RUNTIME")).split()
    return capped == "True", int(threads)


@pytest.mark.e2e
@pytest.mark.light
def test_every_process_caps_zenohs_threads_unless_told_otherwise(tmp_path: Path) -> None:
    """The capped runtime is the default (decisions §46) and leaves a session fewer threads;
    FIEDLER_ZENOH_THREADS=zenoh keeps Zenoh's own pools."""
    default, lean, pools = (_session_threads(tmp_path, c) for c in (None, "lean", "zenoh"))
    assert default[0] and lean[0] and not pools[0]
    assert default[1] < pools[1] and lean[1] < pools[1], (default, lean, pools)
