"""`fiedler run`: the whole fleet as separate OS processes on a peer-to-peer Zenoh mesh.

Processes: the recorder, the mocap adapter, N bridges, N agents (started in that order),
each `python -m fiedler.agent.cli <role> CONFIG ...`, all in one new process group so that nothing
outlives the run (a final `killpg(SIGKILL)` catches stragglers). Zenoh: every process listens
on its own tcp/127.0.0.1 port and connects to two rendezvous endpoints (the recorder's and the
mocap's); multicast scouting is off and gossip on, so peers learn of each other and connect
directly (docs/libraries.md §1.1). The orchestrator has its own session, used only to watch
status records and liveliness: it takes no part in the control loop.

Hardware path on one machine: `--backend virtual-create` adds one `fiedler virtual-create
--config --id K --link <tmp>/create<K>` per robot (the byte-exact OI emulator on a pty, which
publishes the true pose) and starts each bridge as `--backend create --port <link> --model
<robot.model>` only once its link exists; `--mocap vicon-udp` adds `fiedler vicon-emulator`
(real Tracker datagrams from the true poses, to a free UDP port on 127.0.0.1, timed from the
mocap adapter's start) and runs the adapter as `--source vicon-udp --port <that port>`. Both
are real time only: lockstep needs the loopback world.

The run ends on its own clock: in real time when the mocap adapter reports `done` (its frame
budget spent) and the orchestrator's own wall clock agrees (≥ duration − 0.5 s since the first
frame, or 80 % of the duration for long runs; a forged early "done" is ignored), or at
duration + 2 s at the latest; in lockstep when
`done` comes with the whole frame budget seen. Then, in order:
agents (SIGTERM → each publishes a zero command), bridges (→ wheels stopped; a Create
backend sends zero wheels, Passive and Stop), then together the virtual Creates (they read
those bytes first), the mocap adapter and the Vicon emulator, last the recorder (→ MCAP
finalized). Ctrl-C/SIGTERM/SIGHUP (terminal closed) on `fiedler run` does
the same with short deadlines (every child gone within 3 s). No orphans however the
orchestrator dies: every child is armed with PR_SET_PDEATHSIG = SIGTERM before exec, so a
SIGKILLed `fiedler run` still makes each child stop its robot and exit. Afterwards the
report is written (agent.report) and the exit code is 0 only if no process died, every
process stopped cleanly and the verdict is clean (agent/report/verdict.py: connectivity, collisions,
releases and a complete log, stream by stream).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
import zenoh
from fiedler.agent.config import ConfigError, ExperimentConfig
from fiedler.agent.log.live import check_serveable, live_url
from fiedler.agent.net import wire
from fiedler.agent.net.estop import EstopSender
from fiedler.agent.net.plain_json import json_clean
from fiedler.agent.net.transport import close_session, free_tcp_ports, tcp_endpoint, zenoh_config
from fiedler.agent.runtime import forking
from fiedler.agent.runtime.after_run import print_summary, report_after_run
from fiedler.agent.runtime.forking import die_with_parent
from fiedler.agent.runtime.signals import DUMP_SIGNAL, signal_event
from fiedler.agent.runtime.status_view import status_table
from rich.console import Console
from rich.live import Live
from rich.markup import escape

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_FAILED = 1  # a process died, a stop was unclean or a safety check failed
EXIT_INTERRUPTED = 130

BACKENDS = ("loopback", "virtual-create")
MOCAPS = ("sim", "vicon-udp")
VITAL_ROLES = ("mocap", "recorder", "emulator")  # the run cannot go on without these
DUMP_WAIT_S = 0.3  # [s] for a stuck child to write its stacks before the SIGKILL
# stop order; roles in one tuple are stopped together
STOP_ORDER: tuple[tuple[str, ...], ...] = (
    ("agent",), ("bridge",), ("vcreate", "mocap", "emulator"), ("recorder",))
END_SLACK_S = 0.5  # [s] the mocap's first frame reaches us up to a status period (0.25 s) late
# ... and a hardware source counts received frames, so a backlog of datagrams read at start
# makes its "done" early (~1 s measured with the Vicon emulator): a forged "done" can shorten
# a run by at most this fraction (with security on it cannot be forged at all)
END_SLACK_FRACTION = 0.2
END_GRACE_S = 2.0  # [s] real time: the run ends this long after its duration, done or not
LINK_TIMEOUT_S = 30.0  # [s] for a virtual Create's pty link to appear (imports + session)


def fork_children(opts: RunOptions) -> bool:
    """Fork preloaded children (agent/runtime/forking.py) unless another interpreter was asked
    for or FIEDLER_CHILDREN=exec: then each child is a fresh `python -m fiedler.agent.cli`."""
    return (hasattr(os, "fork") and opts.python == sys.executable
            and os.environ.get("FIEDLER_CHILDREN", "fork") != "exec")


class StartError(RuntimeError):
    """A child could not be started (e.g. a virtual Create never made its pty)."""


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
    faults: dict[str, float] | None = None  # runtime.faults overrides (--net-delay, ...)
    live: str | None = None  # [HOST:]PORT: the recorder serves a Foxglove live view


@dataclass
class Child:
    name: str  # agent-3, bridge-3, vcreate-3, mocap, emulator, recorder
    role: str
    argv: list[str]
    log_path: Path
    needs: Path | None = None  # start only once this path exists (a virtual Create's pty link)
    port: Path | None = None  # a bridge's serial port: the watchdog stops the wheels there
    model: str = "create1"  # the robot's OI model (what the stop sequence looks like)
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
    # processes whose status went silent (frozen, SIGSTOPped, starved): reported live
    silent_since: dict[str, float] = field(default_factory=dict)
    stalls: list[dict[str, Any]] = field(default_factory=list)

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


def default_out(cfg: ExperimentConfig) -> Path:
    """Where a run's MCAP goes without --out: out/<name>.mcap, as `fiedler simulate`."""
    return Path("out") / f"{cfg.name}.mcap"


class Emergency:
    """A dead bridge is an emergency, not a log line (issue 10).

    The watchdog thread of a bridge calls `on_bridge_death` as soon as waitpid returns. Then:
    (1) below the dead bridge, its robot's serial port gets zero wheels + Passive (+ Stop on a
    Create 2), the Create having no command timeout of its own; (2) the fleet is estopped (the
    orchestrator is the operator); (3) the run ends with outcome "emergency" (exit code 1).
    Bound (docs/runtime.md "Watchdogs"): waitpid wakes at once, the port opens and the 7
    bytes go out in milliseconds, the Create applies them at its next 15 ms cycle.
    """

    def __init__(self) -> None:
        from fiedler.bridge.create_backend import emergency_stop_port

        self._stop_port = emergency_stop_port  # imported now, not in the emergency
        self.lock = threading.Lock()
        self.events: list[dict[str, Any]] = []
        self.estop_results: list[str] = []
        self.flag = threading.Event()
        self.estop: Callable[[str], None] | None = None  # arg: the dead bridge's name

    def on_bridge_death(self, c: Child, t_died: float) -> None:
        reason = None
        if c.port is not None:
            reason = self._stop_port(str(c.port), c.model)  # type: ignore[arg-type]
        t_wheels = time.monotonic()
        if self.estop is not None:
            try:
                self.estop(c.name)
            except Exception as err:  # the port stop above must stand whatever happens here
                log.error("emergency estop not sent: %s", err)
        event = {"process": c.name, "rc": c.rc, "port": None if c.port is None else str(c.port),
                 "wheels_stopped": c.port is not None and reason is None, "reason": reason,
                 "port_stop_ms": 1e3 * (t_wheels - t_died), "estop": self.estop is not None}
        log.error("EMERGENCY: %s died (exit code %s); %s; fleet estopped", c.name, c.rc,
                  f"wheels zeroed on {c.port}" if event["wheels_stopped"] else
                  (reason or "no serial port below it (loopback: the robot went with it)"))
        with self.lock:
            self.events.append(event)
        self.flag.set()


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def n_zenoh_ports(cfg: ExperimentConfig, opts: RunOptions) -> int:
    """Zenoh listen ports plan_children needs (rendezvous 2, orchestrator, one per child)."""
    n = len(cfg.robot_ids)
    return 2 * n + 3 + (n if opts.backend == "virtual-create" else 0) + \
        (1 if opts.mocap == "vicon-udp" else 0)


def rendezvous_connects(i: int, rendezvous: list[str]) -> list[str]:
    """The rendezvous child i dials: those before it. The second rendezvous dials the first,
    not both each other: two peers that dial each other share a transport of two links, which
    a partition past the lease can split for good (zenoh#2806; docs/decisions.md §45)."""
    return rendezvous[:i]


def plan_children(cfg: ExperimentConfig, opts: RunOptions, out: Path, log_dir: Path,
                  ports: list[int], *, link_dir: Path | None = None,
                  udp_port: int | None = None) -> tuple[list[Child], list[str]]:
    """The child processes with their argv; ports[0], ports[1] are the rendezvous.

    link_dir: where the virtual Creates' pty links go (--backend virtual-create);
    udp_port: where the Vicon emulator sends and the mocap adapter listens (--mocap vicon-udp).
    """
    base = [opts.python, "-m", "fiedler.agent.cli"]
    common = ["--fleet", opts.fleet, "--clock", opts.clock, "--log-level", opts.log_level]
    no_clock = ["--fleet", opts.fleet, "--log-level", opts.log_level]
    tls = cfg.security.credentials is not None  # security on: every endpoint is tls/
    rendezvous = [tcp_endpoint(ports[0], tls=tls), tcp_endpoint(ports[1], tls=tls)]

    def zargs(i: int) -> list[str]:
        args = ["--listen", tcp_endpoint(ports[i], tls=tls)]
        if i < len(rendezvous):  # every other child dials it (decisions §48)
            args.append("--rendezvous")
        for ep in rendezvous_connects(i, rendezvous):
            args += ["--connect", ep]
        for ep in opts.connect:
            args += ["--connect", ep]
        return args

    cfg_path = str(opts.config_path)
    children = [
        Child("recorder", "recorder",
              [*base, "record", cfg_path, "--out", str(out), *common, *zargs(0),
               *(["--duration", repr(opts.duration_s)] if opts.duration_s is not None else []),
               *(["--live", opts.live] if opts.live else [])],
              log_dir / "recorder.log"),
    ]
    mocap_args = [*base, "mocap", cfg_path, "--source", opts.mocap, "--wait-recorder", *common,
                  *zargs(1)]
    if opts.mocap == "vicon-udp":
        if udp_port is None:
            raise ValueError("--mocap vicon-udp needs a UDP port")
        mocap_args += ["--host", "127.0.0.1", "--port", str(udp_port),
                       # a hardware source has no frame budget of its own
                       "--duration", repr(opts.duration_s or cfg.duration_s)]
    elif opts.duration_s is not None:
        mocap_args += ["--duration", repr(opts.duration_s)]
    children.append(Child("mocap", "mocap", mocap_args, log_dir / "mocap.log"))
    i = 3  # ports[2] is the orchestrator's own
    if opts.mocap == "vicon-udp":
        children.append(Child(
            "emulator", "emulator",
            [*base, "vicon-emulator", cfg_path, "--host", "127.0.0.1", "--port", str(udp_port),
             "--wait-mocap", *no_clock, *zargs(i)], log_dir / "vicon-emulator.log"))
        i += 1
    links: dict[int, Path] = {}
    if opts.backend == "virtual-create":
        if link_dir is None:
            raise ValueError("--backend virtual-create needs a directory for the pty links")
        for rid in cfg.robot_ids:
            links[rid] = link_dir / f"create{rid}"
            children.append(Child(
                f"vcreate-{rid}", "vcreate",
                [*base, "virtual-create", cfg_path, "--id", str(rid),
                 "--link", str(links[rid]), *no_clock, *zargs(i)],
                log_dir / f"vcreate-{rid}.log"))
            i += 1
    for rid in cfg.robot_ids:
        if opts.backend == "virtual-create":
            backend = ["--backend", "create", "--port", str(links[rid]),
                       "--model", cfg.robot(rid).model]
        else:
            backend = ["--backend", opts.backend]
        children.append(Child(
            f"bridge-{rid}", "bridge",
            [*base, "bridge", cfg_path, "--id", str(rid), "--wait-recorder", *backend, *common,
             *zargs(i)],
            log_dir / f"bridge-{rid}.log", needs=links.get(rid), port=links.get(rid),
            model=cfg.robot(rid).model))
        i += 1
    for rid in cfg.robot_ids:
        children.append(Child(
            f"agent-{rid}", "agent",
            [*base, "agent", cfg_path, "--id", str(rid), "--wait-recorder", *common, *zargs(i)],
            log_dir / f"agent-{rid}.log"))
        i += 1
    return children, rendezvous


class Fleet:
    """The running children: start, watch, stop in order."""

    def __init__(self, children: list[Child],
                 on_bridge_death: Callable[[Child, float], None] | None = None,
                 fork: bool = False) -> None:
        self.children = children
        self.fork = fork  # fork preloaded children (agent/runtime/forking.py), else exec
        self.pgid: int | None = None
        self.on_bridge_death = on_bridge_death
        self.watchdogs: list[threading.Thread] = []

    def start(self, stop: threading.Event | None = None,
              before_agents: Callable[[], None] | None = None) -> None:
        """Start every child in order; a child with `needs` waits for that path first, and
        `before_agents()` runs once before the first agent (while the others import).

        Raises StartError when the path does not appear within LINK_TIMEOUT_S or its
        producer died (the message names the log to read).
        """
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        if self.fork:
            forking.preload()
        for c in self.children:
            if c.role == "agent" and before_agents is not None:
                before_agents()
                before_agents = None
                if self.fork:
                    forking.preload(forking.PRELOAD_AGENTS)
            if c.needs is not None:
                self._wait_path(c.needs, stop)
            c.log_path.parent.mkdir(parents=True, exist_ok=True)
            if self.fork:
                c.proc = forking.fork_child(  # type: ignore[assignment]
                    c.argv, c.name, c.log_path, pgid=self.pgid,
                    arm=die_with_parent(os.getpid()), env=env)
            else:
                with c.log_path.open("wb") as logf:
                    c.proc = subprocess.Popen(
                        c.argv, stdin=subprocess.DEVNULL, stdout=logf,
                        stderr=subprocess.STDOUT, env=env,
                        process_group=0 if self.pgid is None else self.pgid,
                        preexec_fn=die_with_parent(os.getpid()),
                    )
            if self.pgid is None:
                self.pgid = c.proc.pid
            log.info("started %s (pid %d)", c.name, c.proc.pid)
            if c.role == "bridge" and self.on_bridge_death is not None:
                t = threading.Thread(target=self._watch_bridge, args=(c,), daemon=True,
                                     name=f"watchdog-{c.name}")
                t.start()
                self.watchdogs.append(t)
        self._write_roster()

    def _write_roster(self) -> None:
        """logs/children.json: each child's name, pid and command line, the way to tell the
        processes apart when they were forked (their /proc cmdline is the orchestrator's)."""
        rows = [{"name": c.name, "role": c.role, "pid": c.proc.pid, "argv": c.argv}
                for c in self.children if c.proc is not None]
        if rows:
            path = self.children[0].log_path.parent / "children.json"
            with contextlib.suppress(OSError):
                path.write_text(json.dumps(rows, indent=1))

    def _watch_bridge(self, c: Child) -> None:
        """The watchdog below a bridge: blocks in waitpid, so a death is seen at once."""
        assert c.proc is not None and self.on_bridge_death is not None
        c.proc.wait()
        if not c.stopped_by_us:
            self.on_bridge_death(c, time.monotonic())

    def _wait_path(self, path: Path, stop: threading.Event | None) -> None:
        deadline = time.monotonic() + LINK_TIMEOUT_S
        while not path.exists():
            for c in self.children:
                if c.proc is not None and c.rc is not None and str(path) in c.argv:
                    raise StartError(f"{c.name} exited (code {c.rc}) before creating {path}; "
                                     f"log: {c.log_path}")
            if time.monotonic() > deadline:
                raise StartError(f"{path} did not appear within {LINK_TIMEOUT_S:.0f} s")
            if stop is not None and stop.is_set():
                raise StartError("interrupted while starting")
            time.sleep(0.01)

    def check(self) -> list[Child]:
        """Children that died since the last check (exited without being asked)."""
        newly = []
        for c in self.children:
            if not c.died and not c.stopped_by_us and c.rc is not None:
                c.died = True
                newly.append(c)
        return newly

    def stop_role(self, role: str | tuple[str, ...], timeout: float) -> None:
        roles = (role,) if isinstance(role, str) else role
        group = [c for c in self.children
                 if c.role in roles and c.proc is not None and c.rc is None]
        for c in group:
            c.stopped_by_us = True
            try:
                assert c.proc is not None
                c.proc.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
        for c in self.children:
            if c.role in roles:
                c.stopped_by_us = True
        deadline = time.monotonic() + timeout
        late = []
        for c in group:
            assert c.proc is not None
            try:
                c.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                late.append(c)
        # The late ones together: one dump wait and one kill for the group. One after another
        # (dump, 0.3 s, kill, up to 1 s each), 40 agents starved on two cores took a minute
        # past their deadline, then the bridges another, and a 40-robot run never ended.
        for c in late:
            log.warning("%s did not stop within %.1f s: stacks in its log, then SIGKILL",
                        c.name, timeout)
            with contextlib.suppress(ProcessLookupError):
                c.proc.send_signal(DUMP_SIGNAL)  # faulthandler: where it hangs
        if late:
            dump_end = time.monotonic() + DUMP_WAIT_S
            for c in late:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    c.proc.wait(max(0.0, dump_end - time.monotonic()))
        for c in late:
            c.killed = True
            with contextlib.suppress(ProcessLookupError):
                c.proc.kill()
        reaped = time.monotonic() + 1.0
        for c in late:
            with contextlib.suppress(subprocess.TimeoutExpired):
                c.proc.wait(max(0.0, reaped - time.monotonic()))

    def stop_all(self, fast: bool) -> None:
        """Stop in STOP_ORDER (fast: Ctrl-C deadlines, 3 s in all), then SIGKILL the rest."""
        t = {"agent": 0.7, "bridge": 0.6, "vcreate": 0.6, "recorder": 1.0} if fast else \
            {"agent": 5.0, "bridge": 5.0, "vcreate": 5.0, "recorder": 20.0}
        for roles in STOP_ORDER:  # keyed by the group's first role
            self.stop_role(roles, t[roles[0]])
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


class OwnSession:
    """The orchestrator's own Zenoh session: it watches status and liveliness and sends the
    fleet estop when a bridge dies. Opened once every child is forked: a forked child must not
    inherit Zenoh's runtime threads, which a process's first session starts
    (agent/runtime/forking.py); liveliness with history, so tokens declared before are seen."""

    def __init__(self, zc: zenoh.Config, keys: wire.KeySpace, cfg: ExperimentConfig,
                 watch: Watch, emergency: Emergency) -> None:
        self.zc, self.keys, self.cfg, self.watch, self.emergency = zc, keys, cfg, watch, emergency
        self.session: zenoh.Session | None = None
        self.sender: EstopSender | None = None
        self.ents: list[Any] = []

    def open(self) -> None:
        s, ns = zenoh.open(self.zc), self.keys.ns
        self.session = s
        self.sender = EstopSender(s, self.keys, frozenset(self.cfg.robot_ids))
        self.ents = [
            s.declare_subscriber(f"{ns}/status/*", self.watch.on_status),
            s.liveliness().declare_subscriber(f"{ns}/alive/**", self.watch.on_alive,
                                              history=True),
        ]
        self.emergency.estop = self.estop

    def estop(self, dead: str) -> None:
        assert self.sender is not None
        alive = frozenset(r for r in self.cfg.robot_ids if f"bridge-{r}" != dead)
        result = self.sender.send(True, wait_for=alive)
        log.error("%s", result.describe())
        with self.emergency.lock:
            self.emergency.estop_results.append(result.describe())

    def close(self) -> None:
        if self.sender is not None:
            self.sender.close()
        for e in self.ents:
            e.undeclare()
        if self.session is not None:
            close_session(self.session)


def run_fleet(cfg: ExperimentConfig, opts: RunOptions) -> int:
    """Run the experiment; returns the process exit code."""
    console = Console(stderr=True)
    problem = check_options(opts)
    if problem:
        console.print(f"[red]error:[/] {escape(problem)}")
        return 2
    try:  # a taken port: one line now, not a recorder dying under a starting fleet
        live_at = check_serveable(opts.live) if opts.live else None
    except ConfigError as err:
        console.print(f"[red]error:[/] {escape(str(err))}")
        return 2
    security = _check_credentials(cfg, opts)  # SecurityError (one line) before anything starts
    tls = security is not None
    out = opts.out or default_out(cfg)
    out.parent.mkdir(parents=True, exist_ok=True)
    report_dir = opts.report_dir or out.with_name(out.stem + "_report")
    log_dir = report_dir / "logs"
    if opts.faults:
        # Every child must see the same injected faults, and the recorder writes them into
        # the MCAP metadata: the run's children read one effective config, kept with the logs.
        cfg = cfg.with_overrides(runtime={"faults": {**cfg.runtime.faults.model_dump(),
                                                     **opts.faults}})
        log_dir.mkdir(parents=True, exist_ok=True)
        effective = log_dir / "config.yaml"
        effective.write_text(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
        opts = dataclasses.replace(opts, config_path=effective)
    ports = free_tcp_ports(n_zenoh_ports(cfg, opts))
    link_dir = Path(tempfile.mkdtemp(prefix="fiedler-run-")) \
        if opts.backend == "virtual-create" else None
    udp_port = free_udp_port() if opts.mocap == "vicon-udp" else None
    children, rendezvous = plan_children(cfg, opts, out, log_dir, ports, link_dir=link_dir,
                                         udp_port=udp_port)
    # Compile the tick once here before any agent starts, unless the cache is known to hold
    # it already: agents that all compiled at once would race on numba's cache
    # (docs/runtime-facts.md §6); agents that only load it do not.
    from fiedler.agent.runtime import jit_cache

    def warm() -> None:
        # After the recorder, mocap and bridges are spawned (they import meanwhile), before
        # any agent: agents load what this compiled instead of compiling it all at once.
        key = hashlib.sha256(cfg.model_dump_json().encode()).hexdigest()
        if jit_cache.is_warm(key) and not fleet.fork:
            return  # exec'd agents load the cache themselves; forked ones share this warm-up
        from fiedler.agent.runtime.agent_loop import warm_up

        with jit_cache.said_if_slow(not jit_cache.is_warm(key), console.print,
                                    "compiling the tick for this checkout (once; ~10–20 s) …"):
            warm_s = warm_up(cfg)
        jit_cache.mark_warm(key)
        if warm_s > 2.0:
            console.print(f"compiled the tick in {warm_s:.1f} s (once; cached in "
                          f"{jit_cache.numba_cache_dir()})")

    emergency = Emergency()
    fleet = Fleet(children, on_bridge_death=emergency.on_bridge_death,
                  fork=fork_children(opts))
    # SIGHUP: the terminal of `fiedler run` closed; the children are in their own process
    # group (no SIGHUP for them), so the run stops them in order as for Ctrl-C.
    signals = signal_event((signal.SIGINT, signal.SIGTERM, signal.SIGHUP))
    interrupted = signals.__enter__()
    watch = Watch()
    keys = wire.KeySpace(opts.fleet)
    zc = zenoh_config(cfg.runtime, listen=[tcp_endpoint(ports[2], tls=tls)],
                      connect=[*rendezvous, *opts.connect], security=security)
    # Its connect endpoints are the children's, none of them listening yet: Zenoh would wait
    # scouting/delay (0.5 s) for them on the critical path. It connects when they come up
    # (retry, and gossip tells them of its own endpoint); it only watches until then.
    zc.insert_json5("scouting/delay", "0")
    own = OwnSession(zc, keys, cfg, watch, emergency)
    if not fleet.fork:
        own.open()
    deaths: list[dict[str, Any]] = []
    outcome = "incomplete"
    t_start = time.monotonic()
    try:
        try:
            fleet.start(interrupted, before_agents=warm)
        except StartError as err:
            console.print(f"[red]the fleet did not start: {escape(str(err))}[/]")
            outcome = "start-failed"
        else:
            if own.session is None:
                own.open()
            if live_at is not None:
                console.print(f"live view: {live_url(*live_at)} (Foxglove or Lichtblick: Open "
                              "connection → Foxglove WebSocket)", markup=False, highlight=False,
                              soft_wrap=True)
            outcome = _supervise(cfg, opts, fleet, watch, interrupted, deaths, console,
                                 emergency)
    finally:
        fleet.stop_all(fast=interrupted.is_set() or outcome != "done")
        emergency.estop = None  # the session closes next
        own.close()
        if link_dir is not None:
            shutil.rmtree(link_dir, ignore_errors=True)
    wall = time.monotonic() - t_start
    statuses, _ = watch.snapshot()
    unclean = [c.name for c in children if c.killed
               or (c.stopped_by_us and not c.died and c.rc not in (0, None))]
    summary: dict[str, Any] = {
        "outcome": outcome, "wall_s": wall, "mcap": str(out), "clock": opts.clock,
        "died": deaths, "unclean_stop": unclean, "emergencies": emergency.events,
        "emergency_estops": emergency.estop_results,
        "stalls": watch.stalls + [{"process": p, "silent_s": None, "unresolved": True}
                                  for p in watch.silent_since],
        "exit_codes": {c.name: c.rc for c in children},
        "final_status": statuses,
    }
    metrics, error = None, None
    try:  # the handlers stay: a Ctrl-C during the report hands it to the background
        if opts.report and out.exists():
            metrics, summary["report_note"], error = report_after_run(out, report_dir,
                                                                      interrupted)
    finally:
        signals.__exit__(None, None, None)
    if error:
        summary["report_error"] = error
    summary["interrupted"] = interrupted.is_set()
    checks = (metrics or {}).get("checks", {})
    summary["checks"] = checks
    # The verdict (agent/report/verdict.py): safety checks and log completeness; a check that could
    # not be computed fails it too. Without a report (--no-report) only the processes judge.
    safety_failed = list((metrics or {}).get("verdict", {}).get("failed", []))
    summary["verdict_reasons"] = dict((metrics or {}).get("verdict", {}).get("reasons", {}))
    if opts.report and metrics is None and not summary.get("report_note"):
        safety_failed.append("report")
    summary["safety_failed"] = safety_failed
    summary["completeness"] = (metrics or {}).get("completeness")
    report_dir.mkdir(parents=True, exist_ok=True)
    (report_dir / "run.json").write_text(json.dumps(json_clean(summary), indent=2) + "\n")
    if metrics is not None:  # the robots' table `fiedler simulate` and the report show
        from fiedler.agent.report.summary import print_summary as print_robots

        print_robots(console, metrics, f"{cfg.name}: {summary['wall_s']:.1f} s in real time",
                     completeness=False)
    print_summary(console, summary, report_dir)
    if interrupted.is_set():
        return EXIT_INTERRUPTED
    if deaths or unclean or safety_failed or emergency.events or outcome != "done":
        return EXIT_FAILED
    return EXIT_OK


def _check_credentials(cfg: ExperimentConfig, opts: RunOptions) -> Any:
    """Security on: every child's identity is checked here, so a missing or expired
    certificate stops the run in one line before any process starts; returns the
    orchestrator's own (operator) session security, or None when security is off."""
    from fiedler.agent.net.security import credentials_dir, load_identity, session_security

    d = credentials_dir(cfg, opts.config_path)
    if d is None:
        return None
    names = ["recorder", "mocap", *(f"{r}-{i}" for i in cfg.robot_ids for r in ("agent",
                                                                               "bridge"))]
    if opts.backend == "virtual-create":
        names += [f"vcreate-{i}" for i in cfg.robot_ids]
    if opts.mocap == "vicon-udp":
        names.append("emulator")
    for cn in names:
        load_identity(d, cn)
    return session_security(cfg, opts.config_path, "operator", wire.KeySpace(opts.fleet))


def check_options(opts: RunOptions) -> str | None:
    """Why these run options cannot work, or None."""
    if opts.backend not in BACKENDS:
        return f"--backend must be one of {', '.join(BACKENDS)}, got {opts.backend!r}"
    if opts.mocap not in MOCAPS:
        return f"--mocap must be one of {', '.join(MOCAPS)}, got {opts.mocap!r}"
    if opts.clock == "lockstep" and (opts.backend != "loopback" or opts.mocap != "sim"):
        return (f"--clock lockstep needs --backend loopback --mocap sim (got --backend "
                f"{opts.backend} --mocap {opts.mocap}): a serial Create and a Tracker stream "
                "run on their own clocks, as on hardware; use --clock realtime")
    return None


def _supervise(cfg: ExperimentConfig, opts: RunOptions, fleet: Fleet, watch: Watch,
               interrupted: threading.Event, deaths: list[dict[str, Any]],
               console: Console, emergency: Emergency | None = None) -> str:
    """Watch until the mocap is done, a vital process dies, progress stalls or Ctrl-C."""
    rt = cfg.runtime
    rate = cfg.mocap.rate_hz or cfg.rate_hz
    frames = round((opts.duration_s or cfg.duration_s) * rate)
    start_deadline = time.monotonic() + rt.start_timeout_s + 30.0
    # Lockstep: an agent gives up on a live peer after lockstep_timeout_s; past that and a
    # margin without progress the run cannot complete and says so (exit non-zero).
    stall_s = rt.lockstep_timeout_s + 10.0 if opts.clock == "lockstep" else 5.0
    last_frame, last_progress = -1, time.monotonic()
    duration = opts.duration_s or cfg.duration_s
    t_first: float | None = None
    early_done = False
    live = None
    if opts.status and console.is_terminal:
        live = Live(console=console, refresh_per_second=4, transient=False)
        live.start()
    try:
        while not interrupted.is_set():
            for c in fleet.check():
                deaths.append({"process": c.name, "rc": c.rc, "mocap_frame": last_frame})
                console.print(f"[red]process {c.name} died (exit code {c.rc}); "
                              f"log: {escape(str(c.log_path))}[/]")
                if c.role in VITAL_ROLES:
                    return "vital-process-died"
            if emergency is not None and emergency.flag.wait(0.0):
                for e in emergency.events:
                    wheels = f"zeroed on {e['port']}" if e["wheels_stopped"] else \
                        f"not reachable below it: {e['reason']}"
                    console.print(f"[red]EMERGENCY: {e['process']} died; wheels {wheels}; "
                                  "fleet estopped[/]")
                return "emergency"
            statuses, ages = watch.snapshot()
            m = statuses.get("mocap", {})
            frame = m.get("frame", -1)
            now = time.monotonic()
            if isinstance(frame, int) and frame > last_frame:
                if last_frame < 0:
                    t_first = now
                last_frame, last_progress = frame, now
            # The end comes from the run's own clock (real time: its wall clock since the
            # first frame; lockstep: the frame budget), never from a "done" record alone,
            # which anyone on the network can forge (issue 10); Ctrl-C is the operator's.
            elapsed = now - t_first if t_first is not None else 0.0
            if m.get("state") == "done":
                if opts.clock == "lockstep":
                    if last_frame >= frames - 1:
                        return "done"
                elif elapsed >= duration - max(END_SLACK_S, END_SLACK_FRACTION * duration):
                    return "done"
                if not early_done:
                    early_done = True
                    console.print(f"[yellow]ignored a 'done' from the mocap status at "
                                  f"{elapsed:.1f} s of {duration:.1f} s (frame {last_frame}/"
                                  f"{frames}): the run ends on its own clock[/]")
            if opts.clock != "lockstep" and t_first is not None \
                    and elapsed >= duration + END_GRACE_S:
                return "done"
            if last_frame < 0 and now > start_deadline:
                console.print("[red]the fleet did not start (mocap never published)[/]")
                return "start-timeout"
            if last_frame >= 0 and now - last_progress > stall_s:
                console.print(f"[red]no mocap progress for {stall_s:.0f} s at frame "
                              f"{last_frame}/{frames}[/]")
                return "stalled"
            _report_silent(watch, ages, {d["process"] for d in deaths},
                           max(1.0, 4.0 / rt.status_hz), console)
            if live is not None:
                dead = {d["process"] for d in deaths}
                live.update(status_table(cfg.robot_ids, statuses, ages, dead=dead,
                                         title=f"fiedler run {cfg.name} ({opts.clock})"))
            interrupted.wait(0.1)
        return "interrupted"
    finally:
        if live is not None:
            live.stop()


def _report_silent(watch: Watch, ages: dict[str, float], dead: set[str], limit_s: float,
                   console: Console) -> None:
    """Say at once when a process's status goes silent for limit_s (it publishes at
    status_hz: frozen, SIGSTOPped or starved), and when it is back (run.json "stalls")."""
    now = time.monotonic()
    for proc, age in ages.items():
        if proc in dead:
            continue
        since = watch.silent_since.get(proc)
        if age > limit_s and since is None:
            watch.silent_since[proc] = now - age
            console.print(f"[yellow]{proc} silent for {age:.1f} s: frozen or starved[/]")
        elif age <= limit_s and since is not None:
            del watch.silent_since[proc]
            gap = now - age - since
            watch.stalls.append({"process": proc, "silent_s": round(gap, 3)})
            console.print(f"[yellow]{proc} is back after {gap:.1f} s of silence[/]")
