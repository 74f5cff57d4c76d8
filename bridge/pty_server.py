"""The pty side of `fiedler virtual-create`: an emulated iRobot Create on a pseudo-terminal.

The command itself is registered by agent/cli/hardware.py, the composition root, because with
`--config CONFIG --id K` it also opens a Zenoh session and publishes the robot's true pose on
`<ns>/sim/truth/<K>` (bridge/ may not import agent.transport). This module holds what needs no
network: argument checks (`build_virtual_create`), the serve loop (`serve_virtual_create`:
prints the pty slave path, makes `--link PATH` point at it, runs the emulator until the stop
flag is set) and the exit line (`describe_final`) that scripts and tests read.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from pathlib import Path

import typer
from fiedler.agent.core.state import Pose2D
from fiedler.bridge import open_interface as oi
from fiedler.bridge.virtual_create import VirtualCreate, VirtualCreateShell

log = logging.getLogger(__name__)

class VirtualCreateArgError(ValueError):
    """A bad `fiedler virtual-create` argument; the message says which and why."""


def build_virtual_create(
    model: str,
    start: Pose2D,
    *,
    rate_hz: float,
    corrupt_every: int = 0,
    garbage_every: int = 0,
    wrong_baud: bool = False,
) -> VirtualCreate:
    """A VirtualCreate from command-line values; VirtualCreateArgError on bad ones."""
    if model not in ("create1", "create2"):
        raise VirtualCreateArgError(f"--model must be create1 or create2, got {model!r}")
    if not (math.isfinite(start.x) and math.isfinite(start.y) and math.isfinite(start.theta)):
        raise VirtualCreateArgError("the start pose must be finite")
    if not rate_hz >= 100.0:
        raise VirtualCreateArgError(f"--rate-hz must be >= 100, got {rate_hz}")
    core = VirtualCreate(
        "create1" if model == "create1" else "create2",
        pose=start,
        corrupt_every=corrupt_every,
        garbage_every=garbage_every,
    )
    core.garbage_only = wrong_baud
    return core


def mode_name(core: VirtualCreate) -> str:
    return oi.mode_label(core.mode)


def describe_final(core: VirtualCreate, n_commands: int = 4) -> str:
    """One line on how the robot was left: OI mode, wheel set points, the last commands.

    e.g. `mode off, wheels 0/0 mm/s, last commands: 145 0 0 0 0 | 128 | 173`.
    """
    last = list(core.received)[-n_commands:]
    cmds = " | ".join(" ".join(str(b) for b in c) for c in last) or "none"
    return (f"mode {mode_name(core)}, wheels {core.right_mm_s}/{core.left_mm_s} mm/s, "
            f"last commands: {cmds}")


def serve_virtual_create(
    core: VirtualCreate,
    *,
    link: Path | None,
    rate_hz: float,
    stop: threading.Event,
    on_pose: Callable[[Pose2D], None] | None = None,
    every_s: float = 0.25,
    on_period: Callable[[VirtualCreateShell], None] | None = None,
) -> None:
    """Run the emulator on a new pty until `stop`: prints `virtual <model> on <pty>[ (link
    <link>)]` once the pty (and link) exist, calls on_period(shell) every `every_s` [s] from
    this thread, and on exit prints `virtual create stopped: <describe_final>` after the
    host's last bytes were read."""
    with VirtualCreateShell(core, link=link, rate_hz=rate_hz, on_pose=on_pose) as shell:
        where = f" (link {link})" if link is not None else ""
        typer.echo(f"virtual {core.model} on {shell.slave_path}{where}", color=False)
        # The line above is what scripts wait for; make sure it leaves the pipe now.
        typer.get_text_stream("stdout").flush()
        shell.start()
        try:
            while not stop.wait(every_s):
                if on_period is not None:
                    on_period(shell)
        finally:
            shell.close()  # stops the loop, drains the host's last bytes, removes the link
    typer.echo(f"virtual create stopped: {describe_final(core)}")
    typer.get_text_stream("stdout").flush()
