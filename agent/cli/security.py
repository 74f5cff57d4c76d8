"""`fiedler keys`: fleet credentials for secured runs (agent.security; docs/security.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from fiedler.agent.cli.common import load_experiment, setup_logging
from fiedler.agent.cli.common import log_level as effective_level
from fiedler.agent.cli.options import QuietOpt, VerboseOpt

keys_app = typer.Typer(help="Fleet credentials: a CA and one certificate per process identity.",
                       no_args_is_help=True)


@keys_app.command("init")
def keys_init(
    directory: Annotated[Path, typer.Argument(help="Where the CA and certificates go "
                                              "(created 0700; every file 0600).")],
    config: Annotated[str, typer.Option(
        "--config", metavar="CONFIG",
        help="Experiment YAML (or a shipped config's name): one certificate per robot for "
        "agent-K, bridge-K, vcreate-K, plus mocap, emulator, recorder, operator, router.")],
    days: Annotated[float, typer.Option(min=0.001, help="Validity in days.")] = 365.0,
    host: Annotated[list[str] | None, typer.Option(
        "--host", help="Extra DNS name or IP for the certificates' subjectAltName "
        "(repeatable; names are not verified between peers, the common name is).")] = None,
    force: Annotated[bool, typer.Option(
        "--force", help="Replace an existing CA (every old certificate stops working).")]
    = False,
    verbose: VerboseOpt = 0,
    quiet: QuietOpt = False,
) -> None:
    """Make the fleet CA and every certificate the config's fleet needs, with `cryptography`.

    Then add `security: {credentials: DIR}` to the YAML (a relative DIR is taken from the
    YAML's folder): every command of that config uses TLS with mutual authentication and the
    fleet's access-control rules, and refuses to start without a valid certificate.
    """
    from fiedler.agent.net.security import identities, init_credentials

    setup_logging(effective_level(None, verbose, quiet), quiet)
    _path, cfg = load_experiment(config)
    names = identities(cfg)
    written = init_credentials(directory, names, days=days, hosts=host or (), force=force)
    if quiet:
        return
    typer.echo(f"wrote {len(written)} files to {directory}: fleet CA + {len(names)} "
               f"certificates ({', '.join(names)}), valid {days:g} days")
    typer.echo(f"now add to {config}:  security: {{credentials: {directory}}}")


def register(app: typer.Typer) -> None:
    app.add_typer(keys_app, name="keys")
