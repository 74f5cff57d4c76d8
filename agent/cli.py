"""The `fiedler` command: the composition root that joins agent, bridge and mocap commands."""

from __future__ import annotations

import json
import sys

import typer

from agent.config import ConfigError, config_json_schema

app = typer.Typer(
    name="fiedler",
    help="Decentralized connectivity-preserving formation control for iRobot Creates "
    "(Poonawala, Satici, Eckert, Spong) over Zenoh peer-to-peer.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
config_app = typer.Typer(help="Inspect experiment configuration files.", no_args_is_help=True)
app.add_typer(config_app, name="config")


@config_app.command("schema")
def config_schema() -> None:
    """Print the JSON Schema of an experiment YAML file."""
    typer.echo(json.dumps(config_json_schema(), indent=2))


# --- command registration -------------------------------------------------------------------
# Each area defines its commands in its own module and registers them here, one line each.
# (keep this block sorted; one `register(app)` call per module)
from bridge.cli import register as _reg_bridge_hw; _reg_bridge_hw(app)  # noqa: E402, E702, I001
# --- end of command registration ------------------------------------------------------------


def main() -> None:
    """Console-script entry point: config errors end in a clear message, not a traceback."""
    try:
        app()
    except ConfigError as err:
        typer.secho(f"error: {err}", fg=typer.colors.RED, err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
