"""What every `fiedler` command shares at its edge: choices as enums (so `--help` lists them),
-v/-q and the log level, configs by path or shipped name, output paths checked before any work
starts, and the one line that a lab command prints when something appears or goes silent.

Every check here raises ConfigError with one line that names the flag (or file), the value and
the rule; `fiedler.agent.cli.main.main` turns it into `error: ...` and exit code 2.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import threading
import time
from enum import StrEnum
from importlib import resources
from pathlib import Path
from typing import Annotated

import typer
from fiedler.agent.config import ConfigError, ExperimentConfig, load_config

EVENTS = "fiedler.events"  # the logger of the lab lines (shown unless -q)
events = logging.getLogger(EVENTS)


# --------------------------------------------------------------------------- choices
class Clock(StrEnum):
    realtime = "realtime"
    lockstep = "lockstep"


class BridgeBackend(StrEnum):
    loopback = "loopback"
    create = "create"


class RunBackend(StrEnum):
    loopback = "loopback"
    virtual_create = "virtual-create"


class RunMocap(StrEnum):
    sim = "sim"
    vicon_udp = "vicon-udp"


class MocapSource(StrEnum):
    sim = "sim"
    vicon_udp = "vicon-udp"
    replay = "replay"
    datastream = "datastream"


class Model(StrEnum):
    create1 = "create1"
    create2 = "create2"


class OcclusionStyle(StrEnum):
    omit = "omit"
    zeros = "zeros"


class LogLevel(StrEnum):
    debug = "debug"
    info = "info"
    warning = "warning"
    error = "error"


LogLevelOpt = Annotated[LogLevel | None, typer.Option(
    "--log-level", case_sensitive=False,
    help="Python log level (overrides -v/-q) [default: warning].")]
VerboseOpt = Annotated[int, typer.Option(
    "--verbose", "-v", count=True, help="More output: -v info, -vv debug.")]
QuietOpt = Annotated[bool, typer.Option(
    "--quiet", "-q", help="Only warnings and errors: no progress, events or summaries.")]


def log_level(level: LogLevel | str | None, verbose: int = 0, quiet: bool = False,
              default: str = "warning") -> str:
    """The effective level: --log-level, else -q (error), -v (info), -vv (debug), else default."""
    if level is not None:
        return str(level)
    if quiet:
        return "error"
    if verbose >= 2:
        return "debug"
    if verbose == 1:
        return "info"
    return default


def setup_logging(level: str, quiet: bool = False) -> None:
    """Root logging at `level` on stderr; the event lines (fiedler.events) at info unless -q.

    Quiet by default once running: only what a person in the lab needs (waiting for, appeared,
    went silent) and warnings are printed.
    """
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.WARNING),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    ev = logging.getLogger(EVENTS)
    ev.propagate = False
    ev.handlers.clear()
    if quiet or level == "error":
        ev.setLevel(logging.ERROR)
        return
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(message)s", datefmt="%H:%M:%S"))
    ev.addHandler(handler)
    ev.setLevel(logging.INFO)


# --------------------------------------------------------------------------- configs
def shipped_configs() -> dict[str, Path]:
    """The example experiments that ship with the package (fiedler.configs), by name."""
    root = Path(str(resources.files("fiedler.configs")))
    return {p.stem: p for p in sorted(root.glob("*.yaml"))}


def resolve_config(arg: str | Path) -> Path:
    """A config argument: an existing file, else the name of a shipped config (`formation`)."""
    p = Path(arg)
    if p.exists():
        return p
    shipped = shipped_configs()
    name = p.name.removesuffix(".yaml")
    if str(p.parent) == "." and name in shipped:
        return shipped[name]
    if str(p.parent) == "configs" and name in shipped and not Path("configs").is_dir():
        return shipped[name]  # the README's `configs/formation.yaml`, outside the repo
    raise ConfigError(f"{arg}: no such file, and no shipped config of that name "
                      f"(shipped: {', '.join(shipped)}; see `fiedler config list`)")


def load_experiment(arg: str | Path) -> tuple[Path, ExperimentConfig]:
    path = resolve_config(arg)
    return path, load_config(path)


def preflight(cfg: ExperimentConfig, source: str | Path) -> None:
    """What every process of the experiment will check at start, checked now: the estimator
    gains (EstimatorGainError) of every robot."""
    from fiedler.agent.core.estimator import EstimatorGainError
    from fiedler.agent.params import fleet_params

    try:
        fleet_params(cfg)
    except EstimatorGainError as err:
        msg = str(err).replace(":\n  - ", ": ").replace("\n  - ", "; ")
        raise ConfigError(f"{source}: estimator: {msg}") from None


def overrides(cfg: ExperimentConfig, source: str | Path, flags: dict[str, object],
              **sections: object) -> ExperimentConfig:
    """cfg with command-line overrides, validated like the file; errors name the flags."""
    if not sections:
        return cfg
    given = " ".join(f"{k} {v}" for k, v in flags.items() if v is not None)
    return cfg.with_overrides(f"{source} with {given}" if given else str(source), **sections)


# --------------------------------------------------------------------------- output paths
def out_file(path: Path, flag: str = "--out") -> Path:
    """An output file: not a directory, its folder created, writable; checked before any work."""
    if path.is_dir():
        raise ConfigError(f"{flag} {path}: is a directory; give a file name, e.g. "
                          f"{path / 'run.mcap'}")
    if path.exists() and not path.is_file():
        raise ConfigError(f"{flag} {path}: not a regular file (a device or pipe cannot hold an "
                          "MCAP log that is read back)")
    _make_folder(path.parent, flag, path)
    existed = path.exists()
    try:
        with open(path, "ab"):
            pass
    except OSError as err:
        raise ConfigError(f"{flag} {path}: cannot write there ({err.strerror})") from None
    finally:
        if not existed:
            with contextlib.suppress(OSError):
                path.unlink()
    return path


def out_dir(path: Path, flag: str = "--out") -> Path:
    """An output directory: created if missing, refused if a file is in the way, writable."""
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{flag} {path}: exists and is not a directory")
    _make_folder(path, flag, path)
    probe = path / f".fiedler-write-test-{os.getpid()}"
    try:
        probe.touch()
        probe.unlink()
    except OSError as err:
        raise ConfigError(f"{flag} {path}: cannot write there ({err.strerror})") from None
    return path


def _make_folder(folder: Path, flag: str, path: Path) -> None:
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"{flag} {path}: {folder} is a file, not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"{flag} {path}: cannot create the folder {folder} "
                          f"({err.strerror})") from None


def link_path(path: Path, flag: str = "--link") -> Path:
    """A symlink to create: its folder must exist (a typo otherwise) and no directory in the way."""
    if path.is_dir() and not path.is_symlink():
        raise ConfigError(f"{flag} {path}: is a directory; give the path of the link to make, "
                          f"e.g. {path / 'create1'}")
    if not path.parent.is_dir():
        raise ConfigError(f"{flag} {path}: the folder {path.parent} does not exist")
    if not os.access(path.parent, os.W_OK):
        raise ConfigError(f"{flag} {path}: cannot write in {path.parent}")
    return path


# --------------------------------------------------------------------------- lab events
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
