"""Helpers shared by the end-to-end tests (tests/test_e2e_*.py): start `fiedler run` on a
unique fleet, watch its status records on a test-owned Zenoh session, find its processes in
/proc, and wait on conditions with deadlines (never blind sleeps)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from fiedler.agent.net import wire
from fiedler.agent.net.transport import free_tcp_ports
from fiedler.agent.runtime.forking import child_role

CONFIGS = Path(__file__).parent / "configs"
REPO = Path(__file__).resolve().parents[1]


def wait_for(pred: Callable[[], bool], timeout: float, what: str,
             detail: Callable[[], str] | None = None) -> None:
    """Poll pred until true; on timeout fail with `what` and, if given, detail() (the logs)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.02)
    more = f"\n{detail()}" if detail is not None else ""
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}{more}")


def fleet_pids(fleet: str) -> dict[str, int]:
    """Live child processes of a fleet's run: name ("agent-3", "record", "mocap") → pid. A
    child is found by its command line (exec'd) or its /proc comm name (forked from `fiedler
    run`, whose command line it shares), and the fleet's name on that command line."""
    out: dict[str, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                argv = f.read().split(b"\0")
            with open(f"/proc/{entry}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] == "Z":
                    continue
        except OSError:
            continue
        if fleet.encode() not in argv:
            continue
        found = child_role(entry)
        if found is None:
            continue  # the orchestrator itself, or not fiedler
        role, rid = found
        out[f"{role}-{rid}" if rid else role] = int(entry)
    return out


def kill_fleet(fleet: str, proc: subprocess.Popen[bytes] | None = None) -> dict[str, int]:
    """SIGKILL a run's orchestrator (when given) and every child of its fleet still alive:
    the clean-up after a test that failed half-way. Returns the children it killed."""
    if proc is not None:
        proc.kill()
    left = fleet_pids(fleet)
    for pid in left.values():
        os.kill(pid, signal.SIGKILL)
    return left


def plain_config(mode: str = "peer", *, listen: list[str] | None = None,
                 connect: list[str] | None = None) -> zenoh.Config:
    """A Zenoh config that meets only the endpoints it is given (no multicast scouting); an
    endpoint list left None keeps Zenoh's default."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        c.insert_json5("listen/endpoints", json.dumps(listen))
    if connect is not None:
        c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("scouting/multicast/enabled", "false")
    return c


@dataclass
class StatusBoard:
    """The latest status record of each process, from a test's subscriber on
    `<ns>/status/*` (callback `on_status`)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    statuses: dict[str, dict[str, Any]] = field(default_factory=dict)

    def on_status(self, sample: zenoh.Sample) -> None:
        proc = str(sample.key_expr).rsplit("/", 1)[-1]
        rec, _ = wire.decode(sample.payload.to_bytes(), wire.MsgType.STATUS, proc)
        if isinstance(rec, wire.Status):
            with self.lock:
                self.statuses[proc] = rec.body

    def status(self, proc: str) -> dict[str, Any]:
        with self.lock:
            return dict(self.statuses.get(proc, {}))

    def driving(self, rid: int, v_min: float) -> bool:
        """Agent `rid` is released and commands a speed |v| > v_min (its latest status)."""
        st = self.status(f"agent-{rid}")
        return st.get("state") == "released" and abs(st.get("v", 0.0)) > v_min


@dataclass(kw_only=True)
class Monitor(StatusBoard):
    """A test-owned Zenoh session that the whole fleet connects to (--connect), and the
    latest status of each of its processes."""

    session: zenoh.Session
    keys: wire.KeySpace
    endpoint: str


@dataclass
class RecordTap:
    """Every record of one type that a test's subscriber hears on `.../<robot id>` keys, or
    on agent Output keys `.../agent/<robot id>/out|cmd` (their part of that type), or in the
    fleet's MocapFrames on `.../mocap` (every robot's pose), through the callback `on_sample`,
    stamped with this process's monotonic clock on arrival."""

    expected: wire.MsgType
    lock: threading.Lock = field(default_factory=threading.Lock)
    rows: dict[int, list[tuple[float, Any]]] = field(default_factory=dict)

    def on_sample(self, sample: zenoh.Sample) -> None:
        t = time.monotonic()
        key, data = str(sample.key_expr), sample.payload.to_bytes()
        if key.endswith("/mocap"):
            poses = wire.mocap_frame_poses(data)
            with self.lock:
                for p in poses:
                    self.rows.setdefault(p.robot_id, []).append((t, p))
            return
        if key.endswith("/out") or key.endswith("/cmd"):
            rid = int(key.rsplit("/", 2)[-2])
            data = wire.output_part(data, self.expected) or b""
        else:
            rid = int(key.rsplit("/", 1)[-1])
        rec, _ = wire.decode(data, self.expected, rid)
        if rec is not None:
            with self.lock:
                self.rows.setdefault(rid, []).append((t, rec))

    def since(self, rid: int, t0: float = -math.inf) -> list[tuple[float, Any]]:
        """Robot `rid`'s records that arrived at t0 or later: (arrival, record), in order."""
        with self.lock:
            return [r for r in self.rows.get(rid, []) if r[0] >= t0]


@dataclass
class TruthTap(RecordTap):
    """The true poses (`<ns>/sim/truth/*`) as they arrive: what the wheels applied and where
    the body is."""

    expected: wire.MsgType = wire.MsgType.TRUE_POSE

    def of(self, rid: int, t0: float = -math.inf) -> np.ndarray:
        """Robot `rid`'s true poses that arrived at t0 or later, a row each: t, v, ω, x, y."""
        return np.array([(t, p.v, p.omega, p.x, p.y)
                         for t, p in self.since(rid, t0)]).reshape(-1, 5)


@dataclass
class Run:
    proc: subprocess.Popen[bytes]
    out: Path
    fleet: str

    @property
    def report_dir(self) -> Path:
        return self.out.with_name(self.out.stem + "_report")

    def summary(self) -> dict[str, Any]:
        return json.loads((self.report_dir / "run.json").read_text())

    def output(self) -> str:
        assert self.proc.stdout is not None
        return self.proc.stdout.read().decode(errors="replace")


def start_run(tmp: Path, config: Path, *args: str, connect: str | None = None) -> Run:
    fleet = f"t{uuid.uuid4().hex[:10]}"
    out = tmp / "run.mcap"
    argv = [sys.executable, "-m", "fiedler.agent.cli", "run", str(config), "--out", str(out),
            "--fleet", fleet, "--no-status", *args]
    if connect:
        argv += ["--connect", connect]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    return Run(proc, out, fleet)


def finish(run: Run, timeout: float) -> int:
    try:
        return run.proc.wait(timeout)
    except subprocess.TimeoutExpired:
        kill_fleet(run.fleet, run.proc)
        raise AssertionError(f"fiedler run did not end within {timeout} s") from None


def true_xy(log: Any, rid: int) -> tuple[np.ndarray, np.ndarray]:
    tp = log.robots[rid].true_pose
    return tp.t, np.column_stack([tp.x, tp.y])


def monitor_for_run(tmp: Path, config: Path, *args: str) -> Iterator[tuple[Monitor, Run]]:
    """Generator fixture: a monitor session, and a run whose processes connect to it."""
    fleet_run: Run | None = None
    port = free_tcp_ports(1)[0]
    endpoint = f"tcp/127.0.0.1:{port}"
    session = zenoh.open(plain_config(listen=[endpoint]))
    try:
        fleet_run = start_run(tmp, config, *args, connect=endpoint)
        mon = Monitor(session=session, keys=wire.KeySpace(fleet_run.fleet), endpoint=endpoint)
        sub = session.declare_subscriber(mon.keys.status("*"), mon.on_status)
        try:
            yield mon, fleet_run
        finally:
            sub.undeclare()
    finally:
        session.close()
        if fleet_run is not None and fleet_run.proc.poll() is None:
            kill_fleet(fleet_run.fleet, fleet_run.proc)


class Deviation(float):
    """A lockstep deviation that names where it is largest, so a failed `assert dev < 1e-9`
    says which robot, quantity and frame differed (a bare float told only its size)."""

    where: str = ""

    def __repr__(self) -> str:
        return f"{float(self)!r} ({self.where})" if self.where else repr(float(self))


def lockstep_deviation(log: Any, cfg: Any) -> Deviation:
    """Largest difference between a lockstep run's MCAP and `simulate(cfg, "per-agent")`:
    true poses at every integration step and commands at every frame (≥ 98 % of each must be
    in the log; the recorder's copies are compared at their own frame)."""
    from fiedler.agent.sim.simulator import simulate

    sim = simulate(cfg, engine="per-agent")
    sim_pose = np.concatenate([sim.pose, sim.final_pose[None]], axis=0)  # steps 0..n
    dt = 1.0 / cfg.rate_hz
    worst, where = 0.0, ""

    def note(diff: np.ndarray, what: str, rid: int, steps: np.ndarray, logged: np.ndarray,
             simulated: np.ndarray) -> None:
        nonlocal worst, where
        if diff.size and float(diff.max()) > worst:
            i = int(diff.argmax())
            worst = float(diff.max())
            where = (f"robot {rid} {what} at step {int(steps[i])}: log {float(logged[i]):.6g}, "
                     f"simulate {float(simulated[i]):.6g}")

    for k, rid in enumerate(sim.ids):
        tp = log.robots[rid].true_pose
        step = np.rint(tp.t / dt).astype(int)
        assert len(np.unique(step)) >= 0.98 * (cfg.n_ticks + 1)
        assert step.max() <= cfg.n_ticks
        for what, got, col in (("x", tp.x, 0), ("y", tp.y, 1)):
            want = sim_pose[step, k, col]
            note(np.abs(got - want), what, rid, step, got, want)
        want = sim_pose[step, k, 2]
        note(np.abs(np.angle(np.exp(1j * (tp.theta - want)))), "theta", rid, step, tp.theta,
             want)
        cmd = log.robots[rid].command
        frame = np.rint(cmd.t / dt).astype(int)
        real = frame < cfg.n_ticks  # the exit zero is stamped with the frame after the last
        assert len(np.unique(frame[real])) >= 0.98 * cfg.n_ticks
        for what, got, col in (("v", cmd.v, 0), ("omega", cmd.omega, 1)):
            want = sim.command[frame[real], k, col]
            note(np.abs(got[real] - want), what, rid, frame[real], got[real], want)
    dev = Deviation(worst)
    dev.where = where
    return dev
