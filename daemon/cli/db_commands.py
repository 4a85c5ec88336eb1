"""``mocapbench db upgrade|status`` and ``mocapbench results``: the station database."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from mocapbench.daemon.cli import app, current_settings
from mocapbench.motion import MocapbenchError
from mocapbench.motion.jsonable import json_default

if TYPE_CHECKING:
    from mocapbench.daemon.storage import Database

console = Console()

db_app = typer.Typer(help="The station database: SQLite file by default, PostgreSQL by URL.")
app.add_typer(db_app, name="db")

UrlOption = Annotated[
    str | None,
    typer.Option("--url", help="Database URL (default: the settings' storage.url)."),
]
JsonFlag = Annotated[bool, typer.Option("--json", help="Print one JSON document to stdout.")]

# Measures shown first in the results table, in this order; any others follow by name.
MEASURE_ORDER = (
    "steps",
    "pca_efficiency",
    "entropy_bits",
    "entropy_log2_n",
    "entropy_bins",
    "sparc",
    "ldlj",
    "rejected_steps",
)
SIDE_ORDER = {"left": 0, "right": 1, "mean": 2, None: 3}


def open_database(url: str | None) -> Database:
    from mocapbench.daemon.storage import Database

    return Database.from_url(url or current_settings().storage.url)


def _dump(document: Any) -> None:
    typer.echo(json.dumps(document, indent=2, default=json_default, allow_nan=False))


@db_app.command("upgrade")
def db_upgrade(url: UrlOption = None) -> None:
    """Create the schema or migrate it to this software's revision (safe to repeat)."""
    with open_database(url) as db:
        before = db.current_revision()
        db.upgrade()
        head = db.head_revision()
        if before == head:
            console.print(f"{db.url}: already at revision {head}", highlight=False)
        else:
            console.print(
                f"{db.url}: migrated from {before or 'an empty database'} to revision {head}",
                highlight=False,
            )


@db_app.command("status")
def db_status(url: UrlOption = None, as_json: JsonFlag = False) -> None:
    """Schema revision (current and this software's head) and the rows per table."""
    with open_database(url) as db:
        status = db.status()
    if as_json:
        _dump(status)
        return
    console.print(f"database  {status['url']} ({status['dialect']})", highlight=False)
    current = status["current_revision"] or "none (empty: run `mocapbench db upgrade`)"
    console.print(f"revision  {current}; this software: {status['head_revision']}", highlight=False)
    if status["newer_than_software"]:
        console.print("[yellow]the database is newer than this software: upgrade mocapbench[/]")
    elif not status["up_to_date"]:
        console.print("[yellow]out of date: run `mocapbench db upgrade`[/]")
    if status["counts"]:
        table = Table("table", "rows")
        for name, count in status["counts"].items():
            table.add_row(name, str(count))
        console.print(table)


def _fmt(value: float | None) -> str:
    return "—" if value is None else f"{value:.4g}"


def _cell(score: dict[str, Any]) -> str:
    """A stored measure, with its interval over steps where it has one: ``0.8 [0.79, 0.81]``."""
    low, high = score.get("low"), score.get("high")
    interval = f" [{low:.4g}, {high:.4g}]" if low is not None and high is not None else ""
    return _fmt(score["value"]) + interval


def results_table(entries: list[dict[str, Any]]) -> Table:
    """Per session and latest score set per origin: one row per stage and side."""
    measures: set[str] = set()
    for entry in entries:
        for score_set in entry["score_sets"]:
            measures.update(score["measure"] for score in score_set["scores"])
    columns = [m for m in MEASURE_ORDER if m in measures] + sorted(measures - set(MEASURE_ORDER))
    table = Table(title="Results", show_lines=False)
    for heading in ("session", "system", "subject", "state", "origin", "set", "stage", "side"):
        table.add_column(heading)
    for measure in columns:
        table.add_column(measure, justify="right")
    for entry in entries:
        head = [str(entry["id"]), entry["system"], entry["subject"], entry["state"]]
        if not entry["score_sets"]:
            table.add_row(*head, "—", "—", "—", "—", *("" for _ in columns))
            continue
        for score_set in entry["score_sets"]:
            cells: dict[tuple[int, str, str | None], dict[str, str]] = {}
            for score in score_set["scores"]:
                stage_index = -1 if score["stage_index"] is None else score["stage_index"]
                key = (stage_index, score["stage"] or "session", score["side"])
                cells.setdefault(key, {})[score["measure"]] = _cell(score)
            for stage_index, stage, side in sorted(
                cells, key=lambda k: (k[0], k[1], SIDE_ORDER.get(k[2], 9), str(k[2]))
            ):
                values = cells[(stage_index, stage, side)]
                table.add_row(
                    *head,
                    score_set["origin"],
                    str(score_set["id"]),
                    stage,
                    side or "—",
                    *(values.get(m, "") for m in columns),
                )
                head = ["", "", "", ""]  # the session's columns once per session
    return table


def side_by_side_table(entry: dict[str, Any], rows: list[dict[str, Any]]) -> Table:
    """Live and post-processed measures of one session per stage and side, and the difference."""
    table = Table(
        title=f"session {entry['id']} ({entry['system']}): live and post-processed "
        f"(sets {rows[0]['live_set']} and {rows[0]['post_processed_set']})"
    )
    for heading in ("stage", "side", "measure", "live", "post-processed", "difference"):
        table.add_column(heading, justify="right" if heading in ("live", "difference") else "left")
    for row in rows:
        table.add_row(
            row["stage"],
            row["side"] or "—",
            row["measure"],
            _fmt(row["live"]),
            _fmt(row["post_processed"]),
            "—" if row["difference"] is None else f"{row['difference']:+.4g}",
        )
    return table


ORIGIN_CHOICES = ("live", "post-processed")


@app.command("results")
def results(
    session: Annotated[int | None, typer.Option("--session", help="One session by id.")] = None,
    system: Annotated[
        str | None, typer.Option("--system", help="Every session of this mocap system.")
    ] = None,
    origin: Annotated[
        str | None,
        typer.Option(
            "--origin",
            help="Only the scores of the live stream (live, rescore, salvage) or of the "
            "imported post-processed exports.",
        ),
    ] = None,
    as_json: JsonFlag = False,
    url: UrlOption = None,
) -> None:
    """Scores from the database: per session, per stage and side, the latest set per origin;
    live and post-processed side by side, with the difference, where both were scored."""
    from mocapbench.daemon.results import LIVE_ORIGINS, side_by_side
    from mocapbench.daemon.timing import session_timing, timing_text

    if origin is not None and origin not in ORIGIN_CHOICES:
        raise MocapbenchError(f"--origin must be live or post-processed, not {origin!r}")
    with open_database(url) as db:
        entries = db.results(session_id=session, system=system)
        for entry in entries:  # Table 1 (measured), as the frames recording's row keeps it
            entry["timing"] = session_timing(db.session_detail(int(entry["id"])))
    for entry in entries:
        entry["live_vs_post_processed"] = side_by_side(entry["score_sets"])
        if origin is not None:
            keep = LIVE_ORIGINS if origin == "live" else (origin,)
            entry["score_sets"] = [s for s in entry["score_sets"] if s["origin"] in keep]
    if as_json:
        _dump({"sessions": entries})
        return
    if not entries:
        what = f" for system {system!r}" if system else ""
        console.print(f"no sessions{what} in {db.url}", highlight=False)
        return
    # Piped or redirected: the table's natural width, not cut to 80 columns.
    out = console if console.is_terminal else Console(width=max(console.width, 300))
    out.print(results_table(entries))
    for entry in entries:
        if entry["live_vs_post_processed"] and origin is None:
            out.print(side_by_side_table(entry, entry["live_vs_post_processed"]))
    if session is not None and entries and entries[0]["timing"] is not None:
        out.print(f"session {session}: " + timing_text(entries[0]["timing"]), highlight=False)
