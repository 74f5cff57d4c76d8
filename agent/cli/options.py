"""The options `fiedler` commands share, each declared once: choices as enums (so `--help` lists
them), typer `Annotated` aliases, and groups of options a command takes as one parameter.

A group (Net, Logs) is a dataclass of aliases; `grouped` spreads it into its options where the
command names it, so every command's flags, order, defaults and help read as if written out.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import typing
from collections.abc import Callable
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from fiedler.agent.cli.common import log_level as effective_level
from fiedler.agent.cli.common import setup_logging, start_logging
from fiedler.agent.runtime.process_shell import Endpoints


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


# --------------------------------------------------------------------------- single options
ConfigArg = Annotated[str, typer.Argument(
    help="Experiment YAML file, or the name of a shipped config (`fiedler config list`).",
    show_default=False, metavar="CONFIG")]
RobotIdOpt = Annotated[int, typer.Option("--id", help="Robot id (as in the config).")]
FleetOpt = Annotated[
    str | None,
    typer.Option(help="Fleet namespace (key chunk); default runtime.fleet or the config name."),
]
ListenOpt = Annotated[
    list[str] | None,
    typer.Option("--listen", help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7450 "
                 "(repeatable; default runtime.listen)."),
]
ConnectOpt = Annotated[
    list[str] | None,
    typer.Option("--connect", help="Zenoh endpoint to connect to (repeatable; default "
                 "runtime.connect)."),
]
RendezvousOpt = Annotated[
    bool,
    typer.Option("--rendezvous", help="Every other process dials this one (--connect): it then "
                 "dials nobody it hears of, so no pair is dialed from both sides "
                 "(docs/decisions.md §48)."),
]
ZenohCfgOpt = Annotated[
    Path | None,
    typer.Option("--zenoh-config", help="Zenoh json5 file used as the base config.",
                 exists=True, dir_okay=False),
]
ClockOpt = Annotated[
    Clock | None,
    typer.Option("--clock", help="realtime (hardware) or lockstep (deterministic loopback "
                 "world) [default: runtime.clock]."),
]
LiveOpt = Annotated[str | None, typer.Option(
    "--live", metavar="[HOST:]PORT", help="Serve the log's channels live over the Foxglove "
    "WebSocket protocol (off by default; HOST defaults to 127.0.0.1, loopback only).")]
LogLevelOpt = Annotated[LogLevel | None, typer.Option(
    "--log-level", case_sensitive=False,
    help="Python log level (overrides -v/-q) [default: warning].")]
VerboseOpt = Annotated[int, typer.Option(
    "--verbose", "-v", count=True, help="More output: -v info, -vv debug.")]
QuietOpt = Annotated[bool, typer.Option(
    "--quiet", "-q", help="Only warnings and errors: no progress, events or summaries.")]


# --------------------------------------------------------------------------- groups
class OptionGroup:
    """Base of a dataclass of options that a command takes as one parameter (see `grouped`)."""


@dataclasses.dataclass(frozen=True)
class Net(OptionGroup):
    """Where a process's Zenoh session goes: --fleet, --listen, --connect, --rendezvous,
    --zenoh-config."""

    fleet: FleetOpt = None
    listen: ListenOpt = None
    connect: ConnectOpt = None
    rendezvous: RendezvousOpt = False
    zenoh_cfg: ZenohCfgOpt = None

    def endpoints(self) -> Endpoints:
        return Endpoints(self.fleet, tuple(self.listen or ()), tuple(self.connect or ()),
                         self.zenoh_cfg, self.rendezvous)


@dataclasses.dataclass(frozen=True)
class Logs(OptionGroup):
    """How much a command says: --log-level, -v/--verbose, -q/--quiet."""

    log_level: LogLevelOpt = None
    verbose: VerboseOpt = 0
    quiet: QuietOpt = False

    def level(self, default: str = "warning") -> str:
        """--log-level, else -q (error), -v (info), -vv (debug), else default."""
        return effective_level(self.log_level, self.verbose, self.quiet, default)

    def setup(self) -> None:
        """Logging of a command without a Zenoh session (common.setup_logging)."""
        setup_logging(self.level(), self.quiet)

    def start(self, default: str = "warning") -> str:
        """Logging of a process with a Zenoh session (common.start_logging); its level."""
        return start_logging(self.level(default), self.quiet)


F = TypeVar("F", bound=Callable[..., Any])


def grouped(command: F) -> F:
    """`command` with every OptionGroup parameter spread, in place, into the group's options.

    typer reads the spread signature; the call gathers the options back into the group.
    """
    hints = typing.get_type_hints(command, include_extras=True)
    params: list[inspect.Parameter] = []
    groups: dict[str, tuple[type, list[str]]] = {}
    for p in inspect.signature(command).parameters.values():
        kind = hints[p.name]
        if isinstance(kind, type) and issubclass(kind, OptionGroup):
            fields = dataclasses.fields(kind)  # type: ignore[arg-type]
            types = typing.get_type_hints(kind, include_extras=True)
            groups[p.name] = (kind, [f.name for f in fields])
            params += [inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY,
                                         default=f.default, annotation=types[f.name])
                       for f in fields]
        else:
            params.append(p.replace(kind=inspect.Parameter.KEYWORD_ONLY, annotation=kind))
    names = [p.name for p in params]
    if len(set(names)) != len(names):
        raise TypeError(f"{command.__name__}: a group's option repeats a parameter: {names}")

    @functools.wraps(command)
    def call(**kw: Any) -> Any:
        for name, (kind, fields) in groups.items():
            kw[name] = kind(**{f: kw.pop(f) for f in fields})
        return command(**kw)

    call.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    call.__annotations__ = {p.name: p.annotation for p in params}
    return call  # type: ignore[return-value]
