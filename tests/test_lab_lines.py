"""Issue 11: the standalone lab commands say what they wait for and what they see.

Real processes on real Zenoh sessions, a real UDP stream of Tracker datagrams and a real
(silent) pseudo-terminal. Margins: every first line waits up to 60 s (imports and a Zenoh
session on a loaded 2-core machine); the silence line has to come after the watch's 1 s
threshold plus its 0.25 s check period, so 15 s is ample.
"""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import pytest
from fiedler.agent.net.transport import free_tcp_ports
from fiedler.mocap.vicon_datagram import pack_datagram

# Each test starts one or two processes, never a fleet: they run beside the fleet lane.
pytestmark = [pytest.mark.e2e, pytest.mark.light]
REPO = Path(__file__).resolve().parents[1]
THREE = REPO / "tests" / "configs" / "runtime_three.yaml"
FIRST_LINE_S = 60.0


class Proc:
    """A fiedler subprocess whose stderr lines are collected by a thread."""

    def __init__(self, *args: str, cwd: Path) -> None:
        self.p = subprocess.Popen([sys.executable, "-m", "fiedler.agent.cli", *args], cwd=cwd,
                                  stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self._q: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.p.stderr is not None
        for line in self.p.stderr:
            self._q.put(line.rstrip("\n"))

    def expect(self, fragment: str, timeout: float) -> str:
        """The first line (old or new) holding `fragment`, waiting up to `timeout` s."""
        deadline = time.monotonic() + timeout
        while True:
            for ln in self.lines:
                if fragment in ln:
                    return ln
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no line with {fragment!r} in {timeout:.0f} s; got:\n"
                                     + "\n".join(self.lines))
            with contextlib.suppress(queue.Empty):
                self.lines.append(self._q.get(timeout=min(left, 0.2)))

    def stop(self, timeout: float = 30.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
        rc = self.p.wait(timeout)
        time.sleep(0.2)
        while not self._q.empty():
            self.lines.append(self._q.get())
        return rc

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait(10)


def test_agent_says_it_waits_and_sees_its_bridge_come_and_go(tmp_path: Path) -> None:
    p_agent, p_bridge = free_tcp_ports(2)
    agent = Proc("agent", str(THREE), "--id", "1", "--fleet", f"lab{os.getpid()}",
                 "--listen", f"tcp/127.0.0.1:{p_agent}", cwd=tmp_path)
    bridge = None
    try:
        line = agent.expect("agent 1: waiting for", FIRST_LINE_S)
        assert "agent 2, agent 3, bridge 1, mocap" in line
        bridge = Proc("bridge", str(THREE), "--id", "1", "--fleet", f"lab{os.getpid()}",
                      "--listen", f"tcp/127.0.0.1:{p_bridge}",
                      "--connect", f"tcp/127.0.0.1:{p_agent}", cwd=tmp_path)
        line = agent.expect("agent 1: bridge 1 is up", FIRST_LINE_S)
        assert "still waiting for agent 2, agent 3, mocap" in line
        bridge.expect("bridge 1: agent 1 is up", FIRST_LINE_S)
        assert bridge.stop() == 0
        agent.expect("agent 1: bridge 1 left", 15.0)
        assert agent.stop() == 0
    finally:
        agent.kill()
        if bridge is not None:
            bridge.kill()
    assert not any("Traceback" in ln for ln in agent.lines)


def test_mocap_vicon_udp_says_what_it_waits_for_and_when_frames_start_and_stop(
        tmp_path: Path) -> None:
    cfg = tmp_path / "two.yaml"
    cfg.write_text(THREE.read_text() + "runtime: {start_timeout_s: 1.0}\n")
    (zport,) = free_tcp_ports(1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        uport = s.getsockname()[1]
    mocap = Proc("mocap", str(cfg), "--source", "vicon-udp", "--host", "127.0.0.1",
                 "--port", str(uport), "--listen", f"tcp/127.0.0.1:{zport}",
                 "--fleet", f"labm{os.getpid()}", cwd=tmp_path)
    try:
        mocap.expect("mocap: waiting for agent 1, agent 2, agent 3, bridge 1", FIRST_LINE_S)
        mocap.expect(f"mocap: waiting for vicon-udp frames on udp 127.0.0.1:{uport}",
                     FIRST_LINE_S)
        items = [(f"create{i}", (1000.0 * i, 0.0, 0.0), (0.0, 0.0, 0.0)) for i in (1, 2, 3)]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            first = None
            for n in range(3000):  # up to 30 s at 100 Hz, until the line appears
                tx.sendto(pack_datagram(n, items), ("127.0.0.1", uport))
                time.sleep(0.01)
                if n % 20 == 0 and first is None:
                    with contextlib.suppress(AssertionError):
                        first = mocap.expect("mocap: vicon-udp: first data", 0.01)
                if first is not None:
                    break
        assert first is not None, "\n".join(mocap.lines)
        assert "3 subjects: create1, create2, create3" in first
        mocap.expect("mocap: vicon-udp: silent for", 15.0)
        assert mocap.stop() == 0
    finally:
        mocap.kill()


def test_bridge_on_a_silent_port_says_so_on_the_terminal(tmp_path: Path) -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    port = os.ttyname(slave)
    (zport,) = free_tcp_ports(1)
    bridge = Proc("bridge", str(THREE), "--id", "1", "--backend", "create", "--port", port,
                  "--listen", f"tcp/127.0.0.1:{zport}", "--fleet", f"labb{os.getpid()}", "-v",
                  cwd=tmp_path)
    try:
        bridge.expect(f"bridge 1: waiting for the robot's sensor stream on {port}", FIRST_LINE_S)
        line = bridge.expect("no data from the robot", FIRST_LINE_S)
        assert "is it on, is the cable in?" in line and port in line
        assert bridge.stop() == 0
    finally:
        bridge.kill()
        os.close(master)
        os.close(slave)
    closing = [ln for ln in bridge.lines if f"closed {port}" in ln]
    assert closing and "never answered" in closing[0], bridge.lines
    assert not any("left in passive" in ln for ln in bridge.lines)
    # the diagnosis is printed once per cause, not on every poll
    assert sum("no data from the robot" in ln for ln in bridge.lines) == 1


def test_record_creates_a_missing_output_folder_and_finalizes_on_sigint(tmp_path: Path) -> None:
    """`record --out` into a folder that does not exist yet: created (it was a traceback)."""
    (zport,) = free_tcp_ports(1)
    out = tmp_path / "new" / "folder" / "lab.mcap"
    rec = Proc("record", str(THREE), "--out", str(out), "--listen", f"tcp/127.0.0.1:{zport}",
               "--fleet", f"labr{os.getpid()}", cwd=tmp_path)
    try:
        rec.expect("recorder: waiting for agent 1, agent 2, agent 3, bridge 1", FIRST_LINE_S)
        assert rec.stop() == 0, rec.lines
    finally:
        rec.kill()
    assert out.is_file() and out.stat().st_size > 0
