"""What every `fiedler` command shares at its edge: -v/-q and the log level, configs by path or
shipped name, output paths checked before any work starts, and the flags that are not config
fields. The options themselves are declared once in agent/cli/options.py; the lab lines (what
a process prints when something appears or goes silent) are agent/runtime/lab_lines.py.

Every check here raises ConfigError with one line that names the flag (or file), the value and
the rule; `fiedler.agent.cli.main.main` turns it into `error: ...` and exit code 2.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
from importlib import resources
from pathlib import Path
from typing import Any

from fiedler.agent.config import ConfigError, ExperimentConfig, load_config
from fiedler.agent.runtime.lab_lines import EVENTS
from fiedler.agent.runtime.lab_lines import SilenceWatch as SilenceWatch  # its old home


# --------------------------------------------------------------------------- logging
def log_level(level: str | None, verbose: int = 0, quiet: bool = False,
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


def start_logging(level: str, quiet: bool = False) -> str:
    """setup_logging for a process with a Zenoh session: Zenoh's own log at error, unless
    RUST_LOG says otherwise."""
    import zenoh

    setup_logging(level, quiet)
    zenoh.init_log_from_env_or("error")
    return level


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
    from fiedler.agent.params import check_gains

    try:
        check_gains(cfg)
    except EstimatorGainError as err:
        msg = str(err).replace(":\n  - ", ": ").replace("\n  - ", "; ")
        raise ConfigError(f"{source}: estimator: {msg}") from None


def warn_if_too_short(cfg: ExperimentConfig) -> None:
    """Say before a run starts that it ends before the release hold: nobody will move, and the
    verdict's `released` check will fail (issue 18)."""
    movers = cfg.mover_ids
    if movers and cfg.duration_s < cfg.hold_s:
        print(f"note: the experiment ends at {cfg.duration_s:g} s, before release.hold_s = "
              f"{cfg.hold_s:g} s: no robot will be released, and the verdict will "
              "fail `released`", file=sys.stderr)


def overrides(cfg: ExperimentConfig, source: str | Path, flags: dict[str, object],
              **sections: object) -> ExperimentConfig:
    """cfg with command-line overrides, validated like the file; errors name the flags."""
    if not sections:
        return cfg
    given = " ".join(f"{k} {v}" for k, v in flags.items() if v is not None)
    return cfg.with_overrides(f"{source} with {given}" if given else str(source), **sections)



def check_duration(value: float | None, flag: str = "--duration") -> float | None:
    """A duration flag that is not a config field: in (0, 86400] s, finite."""
    if value is not None and not (math.isfinite(value) and 0.0 < value <= 86_400.0):
        raise ConfigError(f"{flag} {value}: must be a number of seconds in (0, 86400]")
    return value


def robot_of(cfg: ExperimentConfig, robot_id: int, source: str | Path) -> None:
    """--id must name a robot of the config."""
    if robot_id not in cfg.robot_ids:
        raise ConfigError(f"--id {robot_id}: no such robot in {source}; ids are "
                          f"{cfg.robot_ids}")


def clock_of(cfg: ExperimentConfig, clock: str | None) -> str:
    """--clock, else runtime.clock."""
    return str(clock or cfg.runtime.clock)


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


def simulate_logged(cfg: ExperimentConfig, log: Any, progress: Any = None) -> Any:
    """`fiedler simulate`'s run into an open LogWriter: the start event, the simulation, then
    `/events` of each robot's release and the end (Foxglove's Log panel). The sweep's runs
    are made by this too, so their logs are simulate's."""
    import numpy as np
    from fiedler.agent.sim.simulator import simulate

    log.event(0.0, "start", f"simulate {cfg.name}: {len(cfg.robots)} robots, "
              f"{cfg.duration_s:g} s")
    result = simulate(cfg, log=log, progress=progress)
    t = result.t
    for k, rid in enumerate(result.ids):
        rel = result.released[:, k]
        if rel.any():
            log.event(float(t[int(np.argmax(rel))]), "release", f"robot {rid} released",
                      robot_id=rid)
    if len(t):
        log.event(float(t[-1]), "stop", "simulation finished")
    return result
