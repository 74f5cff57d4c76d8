"""Children of `fiedler run` forked from the orchestrator, which has already imported them.

A fresh `python -m fiedler.agent.cli agent …` spends about 1.1 s of CPU before its first tick
(interpreter, numpy, pydantic, zenoh, numba, loading the compiled tick from numba's cache); a
bridge about 0.6 s. Fifteen of them starting at once on two cores took 8–10 s to the first
command, and forty (20 robots) never all met. A forked child inherits every module and the
compiled tick already in memory (copy-on-write), so it only opens its Zenoh session
(docs/decisions.md §26).

The child runs the very CLI command it would have been exec'd with (`Child.argv` after
`-m fiedler.agent.cli`), so its options, logging, signals and exit codes are those of a
stand-alone process. Fork safety: the orchestrator forks before it opens its own Zenoh session
(Zenoh's runtime threads start with the first session), the child resets the signal handlers
and wake-up pipe it inherited, closes every inherited descriptor, and leaves with `os._exit`,
so it never returns into the orchestrator's code. `/proc/<pid>/comm` names the child
(`agent-3`), since its command line is the orchestrator's.
"""

from __future__ import annotations

import contextlib
import gc
import importlib
import os
import runpy
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

PR_SET_NAME = 15  # prctl(2): the calling thread's name, /proc/<pid>/comm (16 bytes with NUL)
CLI_MODULE = "fiedler.agent.cli"
INHERITED_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGCHLD,
                     signal.SIGPIPE, signal.SIGUSR1)


PRELOAD = ("fiedler.agent.cli.main", "fiedler.agent.runtime.processes", "fiedler.bridge.service",
           "fiedler.mocap.service", "fiedler.agent.runtime.recorder")
"""What every child runs, imported once before any is forked. Bridges, mocap and the recorder
are forked first, before the agents' numba is loaded (PRELOAD_AGENTS), so they stay lean."""
PRELOAD_AGENTS = ("fiedler.agent.runtime.agent_loop",)
"""The agents' part: the tick and its kernels (numba)."""


def preload(modules: tuple[str, ...] = PRELOAD) -> None:
    for name in modules:
        importlib.import_module(name)


class ForkedChild:
    """The subprocess.Popen surface the orchestrator uses (pid, poll, wait, send_signal, kill,
    returncode), for a child made by os.fork. Reaping is guarded like Popen's: one thread may
    block in waitpid while others poll."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.returncode: int | None = None
        self._lock = threading.Lock()

    def _reap(self, flags: int) -> int | None:
        if self.returncode is not None:
            return self.returncode
        if not self._lock.acquire(blocking=flags == 0):
            return None  # another thread is blocked in waitpid: it sets returncode
        try:
            if self.returncode is not None:
                return self.returncode
            try:
                pid, status = os.waitpid(self.pid, flags)
            except ChildProcessError:
                self.returncode = 255  # reaped elsewhere: the code is lost
                return self.returncode
            if pid == self.pid:
                self.returncode = os.waitstatus_to_exitcode(status)
            return self.returncode
        finally:
            self._lock.release()

    def poll(self) -> int | None:
        return self._reap(os.WNOHANG)

    def wait(self, timeout: float | None = None) -> int:
        if timeout is None:
            while True:
                rc = self._reap(0)
                if rc is not None:
                    return rc
                time.sleep(0.005)  # another thread holds the blocking waitpid
        deadline = time.monotonic() + timeout
        delay = 0.0005
        while True:
            rc = self._reap(os.WNOHANG)
            if rc is not None:
                return rc
            left = deadline - time.monotonic()
            if left <= 0:
                raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout)
            delay = min(delay * 2, left, 0.05)
            time.sleep(delay)

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:
            os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def fork_child(argv: list[str], name: str, log_path: Path, *, pgid: int | None,
               arm: Callable[[], None], env: dict[str, str]) -> ForkedChild:
    """Fork one child that runs the CLI command of `argv` ([python, -m, fiedler.agent.cli,
    command, …]) with stdin from /dev/null and stdout and stderr into `log_path`."""
    cli_args = argv[argv.index(CLI_MODULE) + 1:]
    log_fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    null_fd = os.open(os.devnull, os.O_RDONLY)
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()  # nothing of the parent's buffers is written twice
    # Everything the parent holds goes to the permanent generation, in the parent and in the
    # child, and stays there: the collector never walks it again, so no child pays a full
    # collection over numba's and numpy's objects at its first gen-2 pass (a pause in every
    # agent at once, which overran the mocap) nor copies those pages by writing GC headers.
    gc.freeze()
    pid = os.fork()
    if pid == 0:  # the child: never returns
        _child(cli_args, name, log_fd, null_fd, pgid, arm, env)
    os.close(log_fd)
    os.close(null_fd)
    if pgid is None:
        with contextlib.suppress(OSError):
            os.setpgid(pid, pid)  # as the child does: no race on who runs first
    else:
        with contextlib.suppress(OSError):
            os.setpgid(pid, pgid)
    return ForkedChild(pid)


def reset_signals() -> None:
    """The signal dispositions of a fresh interpreter, in a forked child: the parent's handlers
    and wake-up fd gone, SIGPIPE ignored. CPython ignores SIGPIPE at start-up, so a write to a
    socket whose peer has left raises EPIPE; reset to the default it killed the process (a
    forked agent died of SIGPIPE when a TLS peer left at the end of a secured run)."""
    signal.set_wakeup_fd(-1)
    for s in INHERITED_SIGNALS:
        signal.signal(s, signal.SIG_DFL)
    signal.signal(signal.SIGPIPE, signal.SIG_IGN)


def _child(cli_args: list[str], name: str, log_fd: int, null_fd: int, pgid: int | None,
           arm: Callable[[], None], env: dict[str, str]) -> None:
    code = 1
    try:
        os.setpgid(0, 0 if pgid is None else pgid)
        reset_signals()
        arm()
        os.dup2(null_fd, 0)
        os.dup2(log_fd, 1)
        os.dup2(log_fd, 2)
        os.closerange(3, _max_fd())
        sys.stdin = open(0, closefd=False)  # noqa: SIM115 - the process's own standard streams
        sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
        sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
        os.environ.clear()
        os.environ.update(env)
        _set_name(name)
        sys.argv = ["fiedler", *cli_args]
        try:
            # what `python -m fiedler.agent.cli …` runs, by name as exec would: the CLI is a
            # layer above this one (docs/architecture.md)
            runpy.run_module(CLI_MODULE, run_name="__main__", alter_sys=True)
            code = 0
        except SystemExit as ex:
            code = ex.code if isinstance(ex.code, int) else (0 if ex.code is None else 1)
    except BaseException:  # whatever happens, never return into the parent
        with contextlib.suppress(Exception):
            traceback.print_exc()
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)


def _max_fd() -> int:
    try:
        return max(int(fd) for fd in os.listdir("/proc/self/fd")) + 1
    except (OSError, ValueError):
        return os.sysconf("SC_OPEN_MAX")


def _set_name(name: str) -> None:
    """/proc/<pid>/comm: what `ps -o comm`, `top` and the benchmarks show for this child."""
    import ctypes

    if _PRCTL is not None:
        buf = ctypes.create_string_buffer(name.encode()[:15])
        _PRCTL(PR_SET_NAME, ctypes.addressof(buf), 0, 0, 0)


# Linux prctl(2): deliver this signal to the child when the parent (thread) that forked it dies.
PR_SET_PDEATHSIG = 1
ORPHAN_SIGNAL = signal.SIGTERM  # a child's own SIGTERM handler zeroes its robot, then exits


def _libc_prctl() -> Any:
    """prctl from libc, resolved once in the parent (the forked child must not import)."""
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.prctl
    except (OSError, AttributeError):  # not Linux: the final killpg is all there is
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    fn.restype = ctypes.c_int
    return fn


_PRCTL = _libc_prctl()


def die_with_parent(parent_pid: int) -> Any:
    """A Popen preexec_fn: the child gets ORPHAN_SIGNAL when `fiedler run` dies, however it
    dies (SIGKILL, OOM, a crash). Checks the parent after arming, for the race where it died
    between fork and prctl. PR_SET_PDEATHSIG survives exec (cleared only for set-uid files)."""
    prctl, signum = _PRCTL, int(ORPHAN_SIGNAL)

    def arm() -> None:
        if prctl is not None:
            prctl(PR_SET_PDEATHSIG, signum, 0, 0, 0)
        if os.getppid() != parent_pid:
            os._exit(1)

    return arm


def child_role(pid: int | str) -> tuple[str, str] | None:
    """(role, robot id or "") of a fiedler child from /proc: its command line when it was
    exec'd, else its name when it was forked (`agent-3`, `recorder`). None otherwise."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        comm = Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return None
    args = [a.decode(errors="replace") for a in argv]
    if CLI_MODULE not in args:
        return None
    role = args[args.index(CLI_MODULE) + 1] if args.index(CLI_MODULE) + 1 < len(args) else ""
    if role != "run":
        rid = args[args.index("--id") + 1] if "--id" in args else ""
        return role, rid
    head, _, rid = comm.partition("-")
    if head in {"agent", "bridge", "vcreate", "mocap", "recorder", "emulator"}:
        return ("record" if head == "recorder" else head), rid
    return None
