"""`fiedler run`: the whole fleet as separate OS processes on a peer-to-peer Zenoh mesh.

Processes: the recorder, the mocap adapter, N bridges, N agents (started in that order),
each `python -m agent.cli <role> CONFIG ...`, all in one new process group so that nothing
outlives the run (a final `killpg(SIGKILL)` catches stragglers). Zenoh: every process listens
on its own tcp/127.0.0.1 port and connects to two rendezvous endpoints (the recorder's and the
mocap's); multicast scouting is off and gossip on, so peers learn of each other and connect
directly (protocols.md §3). The orchestrator has its own session, used only to watch
status records and liveliness: it takes no part in the control loop.

The run ends when the mocap adapter reports `done` (its frame budget spent). Then, in order:
agents (SIGTERM → each publishes a zero command), bridges (→ wheels stopped), mocap, recorder
(→ MCAP finalized). Ctrl-C/SIGTERM on `fiedler run` does the same with short deadlines (every
child gone within 3 s). Afterwards the report is written (agent.report) and the exit code is
0 only if no process died, every process stopped cleanly and the safety checks passed.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh
from rich.console import Console
from rich.live import Live

from agent import wire
from agent.config import ExperimentConfig
from agent.status_view import status_table
from agent.transport import close_session, free_tcp_ports, tcp_endpoint, zenoh_config

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_FAILED = 1  # a process died, a stop was unclean or a safety check failed
EXIT_INTERRUPTED = 130


@dataclass(frozen=True)
class RunOptions:
    config_path: Path
    duration_s: float | None = None
    out: Path | None = None
    clock: str = "realtime"
    backend: str = "loopback"
    mocap: str = "sim"
    fleet: str = "fleet"
    report_dir: Path | None = None
    report: bool = True
    status: bool = True
    log_level: str = "warning"
    python: str = sys.executable
    connect: tuple[str, ...] = ()  # extra endpoints every process connects to (tools, tests)


@dataclass
class Child:
    name: str  # agent-3, bridge-3, mocap, recorder
    role: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen[bytes] | None = None
    died: bool = False  # exited before the orchestrator asked it to
    stopped_by_us: bool = False
    killed: bool = False  # needed SIGKILL at the end

    @property
    def rc(self) -> int | None:
        return None if self.proc is None else self.proc.poll()


@dataclass
class Watch:
    """Status records and liveliness seen by the orchestrator's own session."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    statuses: dict[str, dict[str, Any]] = field(default_factory=dict)
    stamps: dict[str, float] = field(default_factory=dict)
    left: list[tuple[float, str]] = field(default_factory=list)

    def on_status(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        proc = str(sample.key_expr).rsplit("/", 1)[-1]
        rec, _ = wire.decode(data, wire.MsgType.STATUS, proc)
        if isinstance(rec, wire.Status):
            with self.lock:
                self.statuses[rec.process] = rec.body
                self.stamps[rec.process] = time.monotonic()

    def on_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            with self.lock:
                self.left.append((time.monotonic(), str(sample.key_expr)))

    def snapshot(self) -> tuple[dict[str, dict[str, Any]], dict[str, float]]:
        now = time.monotonic()
        with self.lock:
            return dict(self.statuses), {k: now - v for k, v in self.stamps.items()}


def _default_out(cfg: ExperimentConfig) -> Path:
    return Path("runs") / f"{cfg.name}-{time.strftime('%Y%m%d-%H%M%S')}.mcap"


def plan_children(cfg: ExperimentConfig, opts: RunOptions, out: Path, log_dir: Path,
                  ports: list[int]) -> tuple[list[Child], list[str]]:
    """The child processes with their argv; ports[0], ports[1] are the rendezvous."""
    base = [opts.python, "-m", "agent.cli"]
    common = ["--fleet", opts.fleet, "--clock", opts.clock, "--log-level", opts.log_level]
    rendezvous = [tcp_endpoint(ports[0]), tcp_endpoint(ports[1])]

    def zargs(i: int) -> list[str]:
        args = ["--listen", tcp_endpoint(ports[i])]
        for j, ep in enumerate(rendezvous):
            if j != i:
                args += ["--connect", ep]
        for ep in opts.connect:
            args += ["--connect", ep]
        return args

    cfg_path = str(opts.config_path)
    children = [
        Child("recorder", "recorder",
              [*base, "record", cfg_path, "--out", str(out), *common, *zargs(0)],
              log_dir / "recorder.log"),
    ]
    mocap_args = [*base, "mocap", cfg_path, "--source", opts.mocap, "--wait-recorder", *common,
                  *zargs(1)]
    if opts.duration_s is not None:
        mocap_args += ["--duration", repr(opts.duration_s)]
    children.append(Child("mocap", "mocap", mocap_args, log_dir / "mocap.log"))
    i = 3  # ports[2] is the orchestrator's own
    for rid in cfg.robot_ids:
        children.append(Child(
            f"bridge-{rid}", "bridge",
            [*base, "bridge", cfg_path, "--id", str(rid), "--backend", opts.backend, *common,
             *zargs(i)], log_dir / f"bridge-{rid}.log"))
        i += 1
    for rid in cfg.robot_ids:
        children.append(Child(
            f"agent-{rid}", "agent",
            [*base, "agent", cfg_path, "--id", str(rid), *common, *zargs(i)],
            log_dir / f"agent-{rid}.log"))
        i += 1
    return children, rendezvous


class Fleet:
    """The running children: start, watch, stop in order."""

    def __init__(self, children: list[Child]) -> None:
        self.children = children
        self.pgid: int | None = None

    def start(self) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        for c in self.children:
            c.log_path.parent.mkdir(parents=True, exist_ok=True)
            with c.log_path.open("wb") as logf:
                c.proc = subprocess.Popen(
                    c.argv, stdin=subprocess.DEVNULL, stdout=logf, stderr=subprocess.STDOUT,
                    env=env, process_group=0 if self.pgid is None else self.pgid,
                )
            if self.pgid is None:
                self.pgid = c.proc.pid
            log.info("started %s (pid %d)", c.name, c.proc.pid)

    def check(self) -> list[Child]:
        """Children that died since the last check (exited without being asked)."""
        newly = []
        for c in self.children:
            if not c.died and not c.stopped_by_us and c.rc is not None:
                c.died = True
                newly.append(c)
        return newly

    def stop_role(self, role: str, timeout: float) -> None:
        group = [c for c in self.children if c.role == role and c.rc is None]
        for c in group:
            c.stopped_by_us = True
            try:
                assert c.proc is not None
                c.proc.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
        for c in self.children:
            if c.role == role:
                c.stopped_by_us = True
        deadline = time.monotonic() + timeout
        for c in group:
            assert c.proc is not None
            try:
                c.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop within %.1f s: SIGKILL", c.name, timeout)
                c.killed = True
                c.proc.kill()
                c.proc.wait(1.0)

    def stop_all(self, fast: bool) -> None:
        t = {"agent": 0.8, "bridge": 0.6, "mocap": 0.4, "recorder": 1.0} if fast else \
            {"agent": 5.0, "bridge": 5.0, "mocap": 5.0, "recorder": 20.0}
        for role in ("agent", "bridge", "mocap", "recorder"):
            self.stop_role(role, t[role])
        self.kill_group()

    def kill_group(self) -> None:
        """Nothing of the run survives: SIGKILL whatever is left in the process group."""
        if self.pgid is None:
            return
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.pgid, signal.SIGKILL)
        for c in self.children:
            if c.proc is not None and c.proc.poll() is None:
                c.proc.wait(1.0)


def run_fleet(cfg: ExperimentConfig, opts: RunOptions) -> int:
    """Run the experiment; returns the process exit code."""
    console = Console(stderr=True)
    if opts.backend != "loopback":
        console.print(f"[red]error:[/] --backend {opts.backend} is not supported by `fiedler "
                      "run` yet; use --backend loopback")
        return 2
    if opts.mocap != "sim":
        console.print(f"[red]error:[/] --mocap {opts.mocap} is not supported by `fiedler run` "
                      "yet; use --mocap sim")
        return 2
    out = opts.out or _default_out(cfg)
    out.parent.mkdir(parents=True, exist_ok=True)
    report_dir = opts.report_dir or out.with_name(out.stem + "_report")
    log_dir = report_dir / "logs"
    n = len(cfg.robot_ids)
    ports = free_tcp_ports(2 * n + 3)
    children, rendezvous = plan_children(cfg, opts, out, log_dir, ports)
    fleet = Fleet(children)
    interrupted = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        interrupted.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    watch = Watch()
    zc = zenoh_config(cfg.runtime, listen=[tcp_endpoint(ports[2])],
                      connect=[*rendezvous, *opts.connect])
    session = zenoh.open(zc)
    keys = wire.KeySpace(opts.fleet)
    ents = [
        session.declare_subscriber(f"{keys.ns}/status/*", watch.on_status),
        session.liveliness().declare_subscriber(f"{keys.ns}/alive/**", watch.on_alive),
    ]
    deaths: list[dict[str, Any]] = []
    outcome = "incomplete"
    t_start = time.monotonic()
    try:
        fleet.start()
        outcome = _supervise(cfg, opts, fleet, watch, interrupted, deaths, console)
    finally:
        fleet.stop_all(fast=interrupted.is_set() or outcome != "done")
        for e in ents:
            e.undeclare()
        close_session(session)
        for s, h in old.items():
            signal.signal(s, h)
    wall = time.monotonic() - t_start
    statuses, _ = watch.snapshot()
    unclean = [c.name for c in children if c.killed
               or (c.stopped_by_us and not c.died and c.rc not in (0, None))]
    summary: dict[str, Any] = {
        "outcome": outcome, "wall_s": wall, "mcap": str(out), "clock": opts.clock,
        "died": deaths, "unclean_stop": unclean,
        "exit_codes": {c.name: c.rc for c in children},
        "final_status": statuses,
    }
    metrics = None
    if opts.report and out.exists():
        try:
            from agent.report import write_report

            metrics = write_report(out, report_dir)
        except Exception as err:  # a broken report must not hide the run's outcome
            log.error("report failed: %s", err)
            summary["report_error"] = str(err)
    checks = (metrics or {}).get("checks", {})
    summary["checks"] = checks
    safety_failed = [k for k in ("lambda2_positive", "no_collision") if checks.get(k) is False]
    summary["safety_failed"] = safety_failed
    report_dir.mkdir(parents=True, exist_ok=True)
    (report_dir / "run.json").write_text(json.dumps(wire.json_clean(summary), indent=2) + "\n")
    _print_summary(console, summary, report_dir)
    if interrupted.is_set():
        return EXIT_INTERRUPTED
    if deaths or unclean or safety_failed or outcome != "done":
        return EXIT_FAILED
    return EXIT_OK


def _supervise(cfg: ExperimentConfig, opts: RunOptions, fleet: Fleet, watch: Watch,
               interrupted: threading.Event, deaths: list[dict[str, Any]],
               console: Console) -> str:
    """Watch until the mocap is done, a vital process dies, progress stalls or Ctrl-C."""
    rt = cfg.runtime
    rate = cfg.mocap.rate_hz or cfg.rate_hz
    frames = round((opts.duration_s or cfg.duration_s) * rate)
    start_deadline = time.monotonic() + rt.start_timeout_s + 30.0
    stall_s = rt.lockstep_timeout_s * 2 if opts.clock == "lockstep" else 5.0
    last_frame, last_progress = -1, time.monotonic()
    live = None
    if opts.status and console.is_terminal:
        live = Live(console=console, refresh_per_second=4, transient=False)
        live.start()
    try:
        while not interrupted.is_set():
            for c in fleet.check():
                deaths.append({"process": c.name, "rc": c.rc, "mocap_frame": last_frame})
                console.print(f"[red]process {c.name} died (exit code {c.rc}); "
                              f"log: {c.log_path}[/]")
                if c.role in ("mocap", "recorder"):
                    return "vital-process-died"
            statuses, ages = watch.snapshot()
            m = statuses.get("mocap", {})
            frame = m.get("frame", -1)
            now = time.monotonic()
            if isinstance(frame, int) and frame > last_frame:
                last_frame, last_progress = frame, now
            if m.get("state") == "done":
                return "done"
            if last_frame < 0 and now > start_deadline:
                console.print("[red]the fleet did not start (mocap never published)[/]")
                return "start-timeout"
            if last_frame >= 0 and now - last_progress > stall_s:
                console.print(f"[red]no mocap progress for {stall_s:.0f} s at frame "
                              f"{last_frame}/{frames}[/]")
                return "stalled"
            if live is not None:
                dead = {d["process"] for d in deaths}
                live.update(status_table(cfg.robot_ids, statuses, ages, dead=dead,
                                         title=f"fiedler run {cfg.name} ({opts.clock})"))
            interrupted.wait(0.1)
        return "interrupted"
    finally:
        if live is not None:
            live.stop()


def _print_summary(console: Console, summary: dict[str, Any], report_dir: Path) -> None:
    console.print(f"run {summary['outcome']} in {summary['wall_s']:.1f} s; "
                  f"log {summary['mcap']}; report {report_dir}")
    for d in summary["died"]:
        console.print(f"[red]  died: {d['process']} (exit code {d['rc']})[/]")
    for name in summary["unclean_stop"]:
        console.print(f"[red]  did not stop cleanly: {name}[/]")
    for k in summary["safety_failed"]:
        console.print(f"[red]  safety check failed: {k}[/]")
    checks = summary.get("checks") or {}
    if checks:
        console.print("  checks: " + ", ".join(f"{k}={v}" for k, v in checks.items()))
