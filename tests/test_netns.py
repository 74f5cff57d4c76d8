"""Issue 10, items 3–4: real hosts and partitions, with Linux network namespaces.

Three "hosts" (network namespaces) on a virtual switch (a Linux bridge in a fourth namespace,
joined by veth pairs): `base` runs the recorder and the mocap adapter (and, in the router
variant, `fiedler router`); `r1` runs robot 1's bridge and agent; `r2` runs robots 2 and 3.
Every process is started by hand with explicit endpoints on its host's address, as on real
computers. The test's own session reaches the switch through a fifth veth. Mid-run, robot 1's
host is cut off for 3 s (`ip link set eth0 down` in r1): robot 1 must stop within the stated
bound (observed from inside r1 by tests/tools/tap.py, on the system-wide monotonic clock), the
others must stay connected and collision-free, and robot 1 must rejoin and finish.

Skips with a clear reason where `ip netns` is unavailable (not root, no iproute2).
Namespaces and links are always removed by the fixture.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh
from e2e_support import CONFIGS, REPO, StatusBoard, plain_config, wait_for
from fiedler.agent.config import load_config
from fiedler.agent.log.reader import read_log
from fiedler.agent.net import wire
from fiedler.agent.net.security import identities, init_credentials, session_security
from fiedler.agent.net.transport import zenoh_config
from fiedler.agent.runtime.orchestrator import rendezvous_connects

pytestmark = pytest.mark.e2e

CONFIG = CONFIGS / "runtime_three.yaml"
HOSTS = {"base": 1, "r1": 2, "r2": 3, "test": 254}  # host → last octet
CUT_S = 3.0  # [s] how long robot 1's host is cut off
# A cut past the Zenoh lease: everyone drops robot 1's processes by liveliness (and they drop
# everyone), so it must rejoin from scratch (issue 17). The fleet's lease is set to 4 s there
# (runtime.lease_ms; 10 s by default), so the cut outlasts it by 2 s in 6 s, not in 12.
PAST_LEASE_MS = 4000
LONG_CUT_S = PAST_LEASE_MS / 1000 + 2.0
# Bound on "partitioned robot stopped" (docs/runtime.md, "Partitions"): without mocap frames its
# agent commands zero after own_pose_max_age_s (0.1 s) + one idle wake-up (0.05 s); whatever
# the agent does, the bridge's deadman zeroes the wheels deadman_s (0.2 s) after the last
# command, + one bridge poll (5 ms) + one true-pose period (10 ms) until the tap sees it.
PARTITION_STOP_BOUND_S = 0.2 + 0.005 + 0.01 + 0.085  # = 0.3 s, with 85 ms for scheduling
ARRIVE_S = 60.0  # [s] deadline for robot 1 at its goal after the link returns (~3–5 s here)
ARRIVED_M = 0.03  # [m] "at its goal" for ending the run; the log's final check is 5 cm


def _netns_problem() -> str | None:
    if shutil.which("ip") is None:
        return "iproute2 (`ip`) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    name = f"probe{uuid.uuid4().hex[:6]}"
    r = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if r.returncode != 0:
        return f"`ip netns add` failed: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


NETNS_PROBLEM = _netns_problem()
needs_netns = pytest.mark.skipif(NETNS_PROBLEM is not None,
                                 reason=f"ip netns unavailable: {NETNS_PROBLEM}")


def sh(*args: str) -> None:
    r = subprocess.run(list(args), capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: {r.stderr.strip()}")


@dataclass
class Lab:
    """The namespaces, their addresses, and every process started in them."""

    tag: str
    subnet: str
    procs: list[tuple[str, subprocess.Popen[bytes]]] = field(default_factory=list)
    log_dir: Path = Path()
    scheme: str = "tcp"

    def ns(self, host: str) -> str:
        return f"{self.tag}-{host}"

    def ip(self, host: str) -> str:
        return f"{self.subnet}.{HOSTS[host]}"

    def ep(self, host: str, port: int) -> str:
        return f"{self.scheme}/{self.ip(host)}:{port}"

    def start(self, host: str, name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        logf = (self.log_dir / f"{name}.log").open("wb")
        p = subprocess.Popen(["ip", "netns", "exec", self.ns(host), *argv], cwd=REPO,
                             stdin=subprocess.DEVNULL, stdout=logf, stderr=subprocess.STDOUT,
                             start_new_session=True)
        self.procs.append((name, p))
        return p

    def link(self, host: str, up: bool) -> None:
        sh("ip", "-n", self.ns(host), "link", "set", "eth0", "up" if up else "down")

    def stop(self, names: tuple[str, ...], timeout: float = 10.0) -> None:
        group = [(n, p) for n, p in self.procs if n.startswith(names) and p.poll() is None]
        for _, p in group:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGTERM)
        for _, p in group:
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[Lab]:
    tag = f"f{uuid.uuid4().hex[:5]}"
    lab = Lab(tag, f"10.{200 + int(tag[1:3], 16) % 50}.{int(tag[3:5], 16)}", log_dir=tmp_path)
    made: list[str] = []
    host_links: list[str] = []
    try:
        sw = lab.ns("sw")
        sh("ip", "netns", "add", sw)
        made.append(sw)
        sh("ip", "-n", sw, "link", "add", "br0", "type", "bridge")
        sh("ip", "-n", sw, "link", "set", "br0", "up")
        for host in HOSTS:
            port = f"{tag}{host[:3]}"[:15]  # the switch-side end of the host's veth
            if host == "test":  # the test's own session, in this (root) namespace
                sh("ip", "link", "add", f"{tag}h", "type", "veth", "peer", "name", port)
                host_links.append(f"{tag}h")
                sh("ip", "link", "set", port, "netns", sw)
                sh("ip", "addr", "add", f"{lab.ip(host)}/24", "dev", f"{tag}h")
                sh("ip", "link", "set", f"{tag}h", "up")
            else:
                ns = lab.ns(host)
                sh("ip", "netns", "add", ns)
                made.append(ns)
                sh("ip", "-n", ns, "link", "set", "lo", "up")
                sh("ip", "-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", port)
                sh("ip", "-n", ns, "link", "set", port, "netns", sw)
                sh("ip", "-n", ns, "addr", "add", f"{lab.ip(host)}/24", "dev", "eth0")
                sh("ip", "-n", ns, "link", "set", "eth0", "up")
            sh("ip", "-n", sw, "link", "set", port, "master", "br0")
            sh("ip", "-n", sw, "link", "set", port, "up")
        yield lab
    finally:
        for _, p in lab.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(5)
        for link in host_links:
            subprocess.run(["ip", "link", "del", link], capture_output=True)
        for ns in reversed(made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def _tap_rows(path: Path) -> np.ndarray:
    rows = [ln.split() for ln in path.read_text().splitlines() if ln.count(" ") == 4]
    return np.array(rows, dtype=float).reshape(-1, 5)


@needs_netns
# Plain router mode is not its own case: secure-router runs the same topology with TLS on top.
@pytest.mark.parametrize("topology", ["peers", "secure-peers", "secure-router",
                                      "peers-past-lease"])
def test_three_hosts_run_the_formation_and_survive_a_3_s_partition(lab: Lab, tmp_path: Path,
                                                                   topology: str) -> None:
    """secure-peers: the lab set-up of docs/security.md (credentials from `keys init`, tls/
    endpoints, every process with its own certificate and the fleet's rules); secure-router:
    the same behind a router that holds the rules (it is the sender, runtime-facts §3)."""
    config = CONFIG
    fleet = f"n{uuid.uuid4().hex[:8]}"
    secure = topology.startswith("secure")
    cut_s = LONG_CUT_S if topology.endswith("past-lease") else CUT_S
    # Robot 1 drives from ~1 s (hold 1 s), is cut at once and reaches its goal ~3 s after it
    # rejoins (simulate: the formation is within 5 cm 2.9 s after its release). The run ends
    # when the tap sees it there, not on a fixed clock: a run of 1 + cut + 2 × 2.9 + 4 s ended
    # with robot 1 0.35 m short on a loaded CI machine (it rejoined 2.1 s after a cut past the
    # lease, and its release had come late). The mocap's own end is only the backstop.
    run_s = str(round(1.0 + cut_s + ARRIVE_S + 10.0))
    if secure:
        data = yaml.safe_load(CONFIG.read_text())
        data["security"] = {"credentials": str(tmp_path / "creds")}
        config = tmp_path / "secured.yaml"
        config.write_text(yaml.safe_dump(data))
        init_credentials(tmp_path / "creds", identities(load_config(config)))
        lab.scheme = "tls"
    if topology.endswith("past-lease"):
        data = yaml.safe_load(CONFIG.read_text())
        data.setdefault("runtime", {})["lease_ms"] = PAST_LEASE_MS
        config = tmp_path / "short_lease.yaml"
        config.write_text(yaml.safe_dump(data))
    cfg = load_config(config)
    py = [sys.executable, "-m", "fiedler.agent.cli"]
    common = ["--fleet", fleet, "--clock", "realtime", "--log-level", "info"]
    rec_ep, mocap_ep = lab.ep("base", 7447), lab.ep("base", 7448)
    if topology.endswith("router"):
        router_ep = lab.ep("base", 7446)
        lab.start("base", "router", [*py, "router", "--listen", router_ep,
                                     "--log-level", "warning",
                                     *(["--config", str(config), "--fleet", fleet]
                                       if secure else [])])
        rendezvous = [router_ep]
    else:
        rendezvous = [rec_ep, mocap_ep]

    def zargs(host: str, port: int) -> list[str]:
        own = lab.ep(host, port)  # a rendezvous dials those before it only, as in `fiedler run`
        dial = rendezvous_connects(rendezvous.index(own), rendezvous) if own in rendezvous \
            else rendezvous
        return ["--listen", own, *(["--rendezvous"] if own in rendezvous else []),
                *[a for ep in dial for a in ("--connect", ep)]]

    out = tmp_path / "run.mcap"
    lab.start("base", "recorder", [*py, "record", str(config), "--out", str(out), *common,
                                   *zargs("base", 7447)])
    lab.start("base", "mocap", [*py, "mocap", str(config), "--source", "sim",
                                "--wait-recorder", "--duration", run_s, *common,
                                *zargs("base", 7448)])
    where = {1: "r1", 2: "r2", 3: "r2"}
    for rid in cfg.robot_ids:
        lab.start(where[rid], f"bridge-{rid}", [
            *py, "bridge", str(config), "--id", str(rid), "--backend", "loopback",
            "--wait-recorder", *common, *zargs(where[rid], 7450 + 2 * rid)])
        lab.start(where[rid], f"agent-{rid}", [
            *py, "agent", str(config), "--id", str(rid), "--wait-recorder", *common,
            *zargs(where[rid], 7451 + 2 * rid)])
    tap_file = tmp_path / "tap1.txt"
    lab.start("r1", "tap", [sys.executable, str(REPO / "tests" / "tools" / "tap.py"),
                            lab.ep("r1", 7452), fleet, "1", str(tap_file),
                            *([str(config)] if secure else [])])
    if secure:  # the test watches as the operator
        c = zenoh_config(cfg.runtime, connect=rendezvous, security=session_security(
            cfg, config, "operator", wire.KeySpace(fleet)))
    else:
        c = plain_config(connect=rendezvous)
    session = zenoh.open(c)
    watch = StatusBoard()
    try:
        sub = session.declare_subscriber(wire.KeySpace(fleet).status("*"), watch.on_status)
        logs = partial(_logs, lab, tap_file)  # what a timeout reports
        wait_for(lambda: watch.status("mocap").get("state") == "running", 90,
                 "the mocap running on three hosts", logs)
        wait_for(lambda: tap_file.exists() and len(_tap_rows(tap_file))
                 and _tap_rows(tap_file)[-1, 1] > 0.05, 40, "robot 1 driving", logs)
        t_cut = time.monotonic()
        lab.link("r1", up=False)
        time.sleep(cut_s)  # the partition under test (nothing is waited on here)
        t_up = time.monotonic()
        frame_up = int(watch.status("mocap").get("frame") or 0)  # status at 4 Hz
        lab.link("r1", up=True)
        goal = next(r.goal for r in cfg.robots if r.id == 1)

        def arrived() -> bool:
            rows = _tap_rows(tap_file)
            return bool(len(rows)) and rows[-1, 0] > t_up and \
                float(np.hypot(rows[-1, 3] - goal[0], rows[-1, 4] - goal[1])) < ARRIVED_M
        wait_for(arrived, ARRIVE_S, "robot 1 at its goal after the link returned", logs)
        lab.stop(("agent",))
        lab.stop(("bridge",))
        lab.stop(("mocap", "tap"))
        lab.stop(("recorder",), timeout=30)
        lab.stop(("router",))
        sub.undeclare()
        mocap = watch.status("mocap")
    finally:
        session.close()
    codes = {n: p.returncode for n, p in lab.procs}
    assert all(rc == 0 for n, rc in codes.items()), (codes, _logs(lab))
    rows = _tap_rows(tap_file)
    during = rows[(rows[:, 0] > t_cut) & (rows[:, 0] < t_up)]
    zero = during[(during[:, 1] == 0.0) & (during[:, 2] == 0.0)]
    assert len(zero), "robot 1 never stopped while cut off"
    stop_s = zero[0, 0] - t_cut
    held = during[during[:, 0] >= zero[0, 0]]
    assert np.all(held[:, 1] == 0.0) and np.all(held[:, 2] == 0.0), "moved while cut off"
    after = rows[rows[:, 0] > t_up]
    moving_again = after[np.abs(after[:, 1]) > 1e-3]
    resume_s = moving_again[0, 0] - t_up if len(moving_again) else float("nan")
    print(f"\n{topology}: robot 1 stopped {1e3 * stop_s:.0f} ms after the cut "
          f"(bound {1e3 * PARTITION_STOP_BOUND_S:.0f} ms), drove again "
          f"{1e3 * resume_s:.0f} ms after the link returned; mocap {mocap.get('frames')} frames")
    assert stop_s < PARTITION_STOP_BOUND_S
    if topology.endswith("past-lease"):  # the cut outlasted the lease: robot 1 was dropped
        seen = (lab.log_dir / "agent-2.log").read_text()
        assert "agent 2: peer 1 left" in seen, _logs(lab)
    assert len(moving_again), "robot 1 never drove again after the link returned"
    log = read_log(out)
    assert not log.truncated
    assert np.all(log.fleet.lambda2 > 0.0), f"min true λ2 {np.nanmin(log.fleet.lambda2)}"
    assert np.nanmin(log.fleet.d_min) > cfg.control.r
    # Rejoined safely: robot 1 moved only while its estimate was trusted, before the cut and
    # after it (on its return, TCP delivers part of the backlog of frames and states, so the
    # cut is no clean gap in the log). A health change is published at once (not at
    # diag_hz), so the latest diagnostic at or before a command's frame is the health that
    # command was computed with.
    r1 = log.robots[1]
    trusted = r1.diagnostics["trusted"].astype(bool)
    half = 0.5 / cfg.rate_hz
    moved = r1.command.t[np.abs(r1.command.v) > 1e-3]
    at = np.searchsorted(r1.diagnostics_t, moved + half, side="right") - 1
    assert len(moved) and np.all(at >= 0)
    assert np.all(trusted[at]), \
        f"robot 1 moved on an untrusted estimate at t = {moved[~trusted[at]][:5]}"
    t_up_exp = frame_up / cfg.rate_hz  # the link's return on the experiment clock (± 0.3 s)
    assert (moved > t_up_exp).any(), "no motion of robot 1 logged after the link returned"
    for r in cfg.robots:  # the formation completes, robot 1 included (it rejoined)
        tp = log.robots[r.id].true_pose
        err = float(np.hypot(tp.x[-1] - r.goal[0], tp.y[-1] - r.goal[1]))
        assert err < 0.05, f"robot {r.id} ended {err:.3f} m from its goal"


def _logs(lab: Lab, tap_file: Path | None = None) -> str:
    """The tail of every process's log (and the tap's last row): what a failure shows."""
    tap = ""
    if tap_file is not None and tap_file.exists() and len(rows := _tap_rows(tap_file)):
        tap = f"tap's last row (t, v, ω, x, y): {rows[-1].tolist()}\n"
    return tap + "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}"
                           for p in sorted(lab.log_dir.glob("*.log")))

