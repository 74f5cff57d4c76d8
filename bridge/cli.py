"""`fiedler virtual-create`: an emulated iRobot Create on a pseudo-terminal.

Registered by agent/cli.py (`register(app)`). The command prints the pty slave path (and makes
`--link PATH` point at it), then runs the emulator until SIGINT or SIGTERM. Point a
CreateBackend (or any OI client at the model's baud) at the printed path or the link.
"""

from __future__ import annotations

import logging
import math
import signal
import threading
from pathlib import Path
from typing import Annotated, Literal

import typer

from agent.state import Pose2D
from bridge.virtual_create import VirtualCreate, VirtualCreateShell

log = logging.getLogger(__name__)


def virtual_create(
    model: Annotated[str, typer.Option(help="create1 (57600 baud) or create2 (115200).")] = (
        "create1"
    ),
    link: Annotated[
        Path | None, typer.Option(help="Also make this path a symlink to the pty slave.")
    ] = None,
    start_x: Annotated[float, typer.Option(help="Start x, metres.")] = 0.0,
    start_y: Annotated[float, typer.Option(help="Start y, metres.")] = 0.0,
    start_theta_deg: Annotated[float, typer.Option(help="Start heading, deg CCW.")] = 0.0,
    rate_hz: Annotated[float, typer.Option(help="Physics and output loop rate, Hz (>= 100).")] = (
        200.0
    ),
    inject_corrupt_every: Annotated[
        int, typer.Option(min=0, help="Corrupt the checksum of every N-th frame (0: never).")
    ] = 0,
    inject_garbage_every: Annotated[
        int, typer.Option(min=0, help="Send 7 noise bytes before every N-th frame (0: never).")
    ] = 0,
    wrong_baud: Annotated[
        bool, typer.Option(help="Send only noise, as a host at the wrong baud would see.")
    ] = False,
) -> None:
    """Run a byte-exact iRobot Create OI emulator on a pseudo-terminal until SIGINT/SIGTERM."""
    if model not in ("create1", "create2"):
        typer.secho(f"error: --model must be create1 or create2, got {model!r}", err=True)
        raise typer.Exit(2)
    if not (math.isfinite(start_x) and math.isfinite(start_y) and math.isfinite(start_theta_deg)):
        typer.secho("error: the start pose must be finite", err=True)
        raise typer.Exit(2)
    if not rate_hz >= 100.0:
        typer.secho(f"error: --rate-hz must be >= 100, got {rate_hz}", err=True)
        raise typer.Exit(2)
    m: Literal["create1", "create2"] = "create1" if model == "create1" else "create2"
    core = VirtualCreate(
        m,
        pose=Pose2D(start_x, start_y, math.radians(start_theta_deg)),
        corrupt_every=inject_corrupt_every,
        garbage_every=inject_garbage_every,
    )
    core.garbage_only = wrong_baud
    stop = threading.Event()

    def _on_signal(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping the virtual create", signum)
        stop.set()

    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with VirtualCreateShell(core, link=link, rate_hz=rate_hz) as shell:
            where = f" (link {link})" if link is not None else ""
            typer.echo(f"virtual {m} on {shell.slave_path}{where}", color=False)
            # The line above is what scripts wait for; make sure it leaves the pipe now.
            typer.get_text_stream("stdout").flush()
            shell.run(stop)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    typer.echo("virtual create stopped")


def register(app: typer.Typer) -> None:
    """Add `virtual-create` to the `fiedler` command."""
    app.command("virtual-create")(virtual_create)
