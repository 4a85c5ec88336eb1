"""The ``mocapbench`` command. Each command group lives in a module of its own beside this one
(``*_commands.py``, found and imported at start). Every command pays for every module's
imports, so a module imports what is heavy (the walker, scipy, matplotlib, hardware
libraries) inside the command that needs it.

A user error (a ``MocapbenchError``) prints one clear line and exits with status 2; only a bug
shows a traceback.
"""

from __future__ import annotations

import importlib
import logging
import pkgutil
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from mocapbench.daemon.settings import LogLevel, Settings, load_settings
from mocapbench.motion import SOFTWARE_VERSION, MocapbenchError

app = typer.Typer(
    name="mocapbench",
    help="Quality scores for motion-capture systems (Manns, Otto & Mauer 2016), live and offline.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
err_console = Console(stderr=True, soft_wrap=True)  # one error, one line

#: ``--time-scale K`` of every ``emulate`` command (one wording for all vendors)
TimeScaleOption = Annotated[
    float,
    typer.Option(
        "--time-scale",
        metavar="K",
        help="Send K times faster than real time; frames keep the nominal rate and times.",
    ),
]

# Command groups that several modules add to (one module per vendor or concern).
emulate_app = typer.Typer(help="Run an emulated vendor server speaking the real protocol.")
app.add_typer(emulate_app, name="emulate")


class AppState:
    """What the top-level options decided, for the commands to read."""

    settings: Settings | None = None


state = AppState()


def current_settings() -> Settings:
    if state.settings is None:
        state.settings = load_settings()
    return state.settings


def _version(value: bool) -> None:
    if value:
        typer.echo(f"mocapbench {SOFTWARE_VERSION}")
        raise typer.Exit()


@app.callback()
def main_options(
    config: Annotated[
        Path | None, typer.Option("--config", help="Lab profile (TOML) over the defaults.")
    ] = None,
    log_level: Annotated[
        LogLevel | None, typer.Option("--log-level", help="Logging level.", case_sensitive=False)
    ] = None,
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Show version.")
    ] = False,
) -> None:
    """Options shared by every command."""
    settings = load_settings(config, log_level=log_level.upper() if log_level else None)
    state.settings = settings
    logging.basicConfig(
        level=settings.log_level,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def _register_commands() -> None:
    """Import every ``*_commands`` module beside this one; each adds its commands to ``app``."""
    for module in pkgutil.iter_modules(__path__):
        if module.name.endswith("_commands"):
            importlib.import_module(f"{__name__}.{module.name}")


def main() -> None:
    """Console-script entry point."""
    _register_commands()
    try:
        app()
    except MocapbenchError as exc:
        err_console.print(f"[bold red]error:[/] {exc}", highlight=False)
        raise SystemExit(2) from None
