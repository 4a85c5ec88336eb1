"""``mocapbench import SESSION FILE...``: the vendor's post-processed exports of a session;
``mocapbench import RECORDING.xdf``: the MoCap streams of an XDF recording, scored."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from mocapbench.daemon.cli import app, current_settings
from mocapbench.motion import MocapbenchError, Take

console = Console()


@app.command("import")
def import_command(
    session: Annotated[str, typer.Argument(help="Session id, or an XDF recording to score.")],
    files: Annotated[
        list[Path] | None, typer.Argument(help="Exported BVH (or C3D) files of the session.")
    ] = None,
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
    system: Annotated[
        str | None,
        typer.Option("--system", help="XDF: one system name for every MoCap stream."),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="XDF: one JSON document.")] = False,
    report: Annotated[
        Path | None, typer.Option("--report", help="XDF: an HTML report here.")
    ] = None,
) -> None:
    """Attach exported files to a session as post-processed recordings, matched to its stages
    by take name (<session>_<stage>) or by time, and score them like the live stream. Given an
    XDF recording instead, score each of its MoCap streams (on the file's synchronised clock)
    as one system."""
    if session.lower().endswith(".xdf"):
        if files:
            raise MocapbenchError("an XDF recording is imported on its own: no further files")
        _import_xdf(Path(session), system, as_json, report)
        return
    if not session.isdigit():
        raise MocapbenchError(f"{session!r}: give a session id and its files, or an .xdf file")
    if not files:
        raise MocapbenchError(f"session {session}: give at least one exported file")
    from mocapbench.daemon.cli.db_commands import side_by_side_table
    from mocapbench.daemon.cli.session_commands import open_database
    from mocapbench.daemon.post_processed import import_exports
    from mocapbench.daemon.results import side_by_side

    settings = current_settings()
    db = open_database(settings, url)
    session_id = int(session)
    result = import_exports(
        db,
        session_id,
        files,
        post_processing=post_processing or [],
        software=software,
        units=settings.bvh.units,
        up=settings.bvh.up,
    )
    table = Table(title=f"session {session_id}: post-processed exports")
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
    entries = db.results(session_id=session_id)
    rows = side_by_side(entries[0]["score_sets"]) if entries else []
    if rows:
        console.print(side_by_side_table(entries[0], rows))


def _import_xdf(path: Path, system: str | None, as_json: bool, report: Path | None) -> None:
    from mocapbench.adapters.lsl.xdf import read_xdf_mocap
    from mocapbench.daemon.cli.score_commands import emit, score_loaded
    from mocapbench.scoring.params import ScoringParameters

    streams = read_xdf_mocap(path, system)
    takes: dict[str, list[tuple[str, Take]]] = {}
    for stream in streams:
        takes.setdefault(stream.take.meta.system, []).append((stream.take.meta.source, stream.take))
    if not as_json:
        for stream in streams:
            take = stream.take
            console.print(
                f"{path.name}: MoCap stream {stream.name!r}: {take.n_frames} frames at "
                f"{take.rate_hz:g} Hz, {take.skeleton.n_joints} joints, "
                f"{take.time[-1] - take.time[0]:.1f} s on the recorder's clock",
                highlight=False,
            )
    emit(score_loaded(takes, ScoringParameters(), quiet=as_json), None, as_json, report)
