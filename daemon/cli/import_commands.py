"""``mocapbench import SESSION FILE...``: the vendor's post-processed exports of a session."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from mocapbench.daemon.cli import app, current_settings

console = Console()


@app.command("import")
def import_command(
    session: Annotated[int, typer.Argument(help="Session id.")],
    files: Annotated[list[Path], typer.Argument(help="Exported BVH (or C3D) files.")],
    post_processing: Annotated[
        list[str] | None,
        typer.Option(
            "--post-processing",
            help='What was done to the data, e.g. "gap fill, Butterworth 6 Hz" (repeatable; '
            "stored with the recordings, as the measuring principle asks).",
        ),
    ] = None,
    software: Annotated[
        str, typer.Option("--software", help="The post-processing software and version.")
    ] = "",
    url: Annotated[
        str | None, typer.Option("--url", help="Database URL (default: storage.url).")
    ] = None,
) -> None:
    """Attach exported files to a session as post-processed recordings, matched to its stages
    by take name (<session>_<stage>) or by time, and score them like the live stream."""
    from mocapbench.daemon.cli.db_commands import side_by_side_table
    from mocapbench.daemon.cli.session_commands import open_database
    from mocapbench.daemon.post_processed import import_exports
    from mocapbench.daemon.results import side_by_side

    settings = current_settings()
    db = open_database(settings, url)
    result = import_exports(
        db,
        session,
        files,
        post_processing=post_processing or [],
        software=software,
        units=settings.bvh.units,
        up=settings.bvh.up,
    )
    table = Table(title=f"session {session}: post-processed exports")
    for heading in ("file", "stage", "matched by", "frames"):
        table.add_column(heading)
    for match in result.matches:
        how = match.by if match.offset_s is None else f"time (at {match.offset_s:.1f} s)"
        table.add_row(str(match.path), match.stage.name, how, str(match.take.n_frames))
    console.print(table)
    actions = [a["text"] for a in result.post_processing["actions"]]
    console.print(
        f"post-processing: {', '.join(actions) or 'none given'}; score set {result.score_set} "
        "(origin post-processed)",
        highlight=False,
    )
    entries = db.results(session_id=session)
    rows = side_by_side(entries[0]["score_sets"]) if entries else []
    if rows:
        console.print(side_by_side_table(entries[0], rows))
