"""``mocapbench doctor [SOURCE -o KEY=VALUE ...]``: why is nothing arriving? Every step from
the network card to the skeleton, green or red with the fix; exit 0 only when all are green."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from mocapbench.daemon.cli import app, current_settings, err_console, state
from mocapbench.daemon.settings import load_settings

from .adapter_commands import parse_options

if TYPE_CHECKING:
    from mocapbench.adapters.netcheck.model import Step

#: exit status when a step is red (2 stays a user error: a source or option that cannot be used)
EXIT_RED = 1


@app.command("doctor")
def doctor(
    source: Annotated[
        str | None,
        typer.Argument(help="Registered mocap source (default: the lab profile's [source])."),
    ] = None,
    option: Annotated[
        list[str] | None,
        typer.Option("--option", "-o", metavar="KEY=VALUE", help="A source option; repeatable."),
    ] = None,
    config: Annotated[
        Path | None, typer.Option("--config", help="Lab profile (TOML): [source], [sources.X].")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object for scripts.")] = False,
    timeout: Annotated[
        float, typer.Option("--timeout", min=0.1, help="Seconds to wait for each answer.")
    ] = 2.0,
    stream_seconds: Annotated[
        float, typer.Option("--stream-seconds", min=0.5, help="Seconds of frames to look at.")
    ] = 3.0,
    sanity: Annotated[
        bool,
        typer.Option("--sanity/--no-sanity", help="Check axes, units and anatomy of the frames."),
    ] = True,
) -> None:
    """Diagnose a mocap source step by step: interfaces, route, subnet, ports, firewall,
    multicast, the server's hello and protocol version, frame rate, skeleton, coordinates."""
    from mocapbench.adapters.mocap.source import source_factory
    from mocapbench.daemon.diagnosis import run_diagnosis

    if config is not None:
        state.settings = load_settings(config)
    settings = current_settings()
    name = source or settings.source.name
    options = dict(settings.sources.get(name, {}))
    if source is None:
        options.update(settings.source.options)
    options.update(parse_options(source_factory(name), option or []))
    report = asyncio.run(
        run_diagnosis(
            name,
            options,
            timeout_s=timeout,
            stream_s=stream_seconds,
            rate_tolerance=settings.session.rate_tolerance,
            sanity=sanity,
        )
    )
    if as_json:
        typer.echo(json.dumps(report.as_dict(), indent=2))
    else:
        _print_table(report.source, report.steps)
    if not report.ok:
        raise typer.Exit(EXIT_RED)


def _print_table(source: str, steps: list[Step]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"mocapbench doctor: {source}", show_lines=False, expand=False)
    table.add_column("", no_wrap=True)
    table.add_column("step")
    table.add_column("what the system says")
    table.add_column("fix")
    marks = {True: "[green]✔ ok[/]", False: "[red]✘ red[/]", None: "[dim]– skip[/]"}
    for step in steps:
        table.add_row(marks[step.ok], step.label, step.detail, step.fix)
    Console(soft_wrap=False).print(table)
    red = sum(1 for step in steps if step.ok is False)
    err_console.print(
        "all steps green" if red == 0 and all(s.ok for s in steps) else f"{red} red step(s)"
    )
