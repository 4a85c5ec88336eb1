"""``mocapbench session run`` (the terminal-guided session), ``rescore``, ``salvage``, ``report``.

``session run`` is for a lab without the web page: it checks the stream and the belt, asks the
operator to confirm that the subject is on the belt and secured, shows live progress per stage
and, on Ctrl-C, aborts with a safe stop of the belt.
"""

from __future__ import annotations

import asyncio
import getpass
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.live import Live
from rich.table import Table

from mocapbench.daemon.cli import app, current_settings, err_console
from mocapbench.daemon.settings import Settings, load_settings
from mocapbench.motion import MocapbenchError

if TYPE_CHECKING:
    from mocapbench.daemon.runner import SessionReport
    from mocapbench.daemon.storage import Database
    from mocapbench.protocol.engine import SessionEngine

session_app = typer.Typer(help="Run a measuring session on this station.")
app.add_typer(session_app, name="session")
console = Console()

ConfigOpt = Annotated[
    Path | None, typer.Option("--config", help="Lab profile (TOML); overrides the global one.")
]
UrlOpt = Annotated[
    str | None, typer.Option("--url", help="Database URL (default: storage.url of the settings).")
]


def _settings(config: Path | None) -> Settings:
    return load_settings(config) if config is not None else current_settings()


def open_database(settings: Settings, url: str | None = None) -> Database:
    from mocapbench.daemon.storage import Database

    db = Database.from_url(url or settings.storage.url)
    db.upgrade()
    return db


@session_app.command("run")
def session_run(
    config: ConfigOpt = None,
    system: Annotated[
        str | None, typer.Option("--system", help="Name of the mocap system (default: profile).")
    ] = None,
    subject: Annotated[
        str | None, typer.Option("--subject", help="Pseudonymous subject code.")
    ] = None,
    operator: Annotated[
        str | None, typer.Option("--operator", help="Operator name (default: login name).")
    ] = None,
    protocol: Annotated[
        str | None, typer.Option("--protocol", help="Protocol name or TOML (default: profile).")
    ] = None,
    yes: Annotated[
        bool,
        typer.Option(
            "--yes", help="Confirm 'subject on the belt and secured' without asking (scripts)."
        ),
    ] = False,
) -> None:
    """Run the measuring protocol: checks, confirmation, stages, scores; Ctrl-C aborts safely."""
    from mocapbench.daemon.runner import SessionRequest, SessionRunner

    settings = _settings(config)
    if subject is None:
        if not sys.stdin.isatty():
            raise MocapbenchError("give --subject (a pseudonymous code such as S01)")
        subject = typer.prompt("Subject code (pseudonymous)")
    request = SessionRequest(
        subject=subject,
        operator=operator or getpass.getuser(),
        system=settings.system.model_copy(update={"name": system} if system else {}),
        protocol=protocol or settings.session.protocol,
    )
    db = open_database(settings)
    runner = SessionRunner(settings, request, db)
    ui = TerminalSession(auto_confirm=yes)
    report = asyncio.run(ui.run(runner))
    _print_report(report)
    if report.state != "done" or report.storage_error:
        raise typer.Exit(1)


class TerminalSession:
    """Live progress on the terminal, the operator's confirmation, Ctrl-C as abort."""

    def __init__(self, *, auto_confirm: bool = False) -> None:
        self.auto_confirm = auto_confirm
        self.engine: SessionEngine | None = None
        self.runner: Any = None
        self._asked = False

    def attach(self, engine: SessionEngine) -> None:
        self.engine = engine

    async def run(self, runner: Any) -> SessionReport:
        self.runner = runner
        loop = asyncio.get_running_loop()
        task = asyncio.ensure_future(runner.run(on_engine=self.attach))
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self._abort, "operator: Ctrl-C")
        try:
            with Live(self._table(), console=err_console, refresh_per_second=4) as live:
                while not task.done():
                    await asyncio.wait({task}, timeout=0.25)
                    live.update(self._table())
                    if self._ready() and not self._asked:
                        self._asked = True
                        live.stop()
                        await self._confirm()
                        live.start()
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
        report: SessionReport = task.result()
        return report

    def _abort(self, reason: str) -> None:
        if self.engine is not None:
            self.engine.abort(reason)

    def _ready(self) -> bool:
        return self.engine is not None and self.engine.machine.state.value == "ready"

    async def _confirm(self) -> None:
        assert self.engine is not None
        prompt = getattr(self.runner, "take_prompt", "")
        if prompt:
            err_console.print(prompt, highlight=False)
        if self.auto_confirm:
            err_console.print("subject on the belt and secured: confirmed by --yes")
            self.engine.confirm()
            return
        loop = asyncio.get_running_loop()
        answer = await loop.run_in_executor(
            None,
            lambda: typer.confirm(
                "Checks passed. Is the subject on the belt and secured (harness, e-stop in "
                "reach)? The belt will start",
                default=False,
            ),
        )
        if answer:
            self.engine.confirm()
        else:
            self.engine.abort("operator: subject not confirmed")

    def _table(self) -> Table:
        table = Table(title="mocapbench session", show_header=False, expand=False)
        table.add_column("what", style="bold")
        table.add_column("value")
        if self.engine is None:
            table.add_row("state", "opening the hardware")
            return table
        for key, value in progress_rows(self.engine.progress()):
            table.add_row(key, value)
        return table


def _quality_text(quality: dict[str, Any] | None) -> str:
    if not quality:
        return "after the first steps of a stage"
    pca = quality.get("pca_efficiency", {})
    entropy = quality.get("entropy_bits", {})
    return ", ".join(
        f"{side} PCA {100 * pca[side]:.1f} % / H {entropy.get(side, float('nan')):.2f} bits"
        for side in ("left", "right")
        if side in pca
    )


def progress_summary(progress: dict[str, Any]) -> tuple[str, str, str, str, str]:
    """(state, stage, steps, belt, stream) of the engine's live view, as short texts."""
    stage = progress.get("stage")
    stage_text = (
        f"{stage + 1}/{progress.get('stages')} {progress.get('stage_name')}"
        + (f" (attempt {progress['attempt']})" if (progress.get("attempt") or 1) > 1 else "")
        if stage is not None
        else "-"
    )
    steps = progress.get("steps") or {}
    target = progress.get("steps_target")
    steps_text = (
        f"{steps.get('left', 0)}/{steps.get('right', 0)}  "
        f"{progress.get('steps_counted', 0)} of {target if target is not None else '-'}"
    )
    belt = progress.get("belt") or {}
    actual, wanted = belt.get("actual_kmh"), belt.get("target_kmh")
    belt_text = (
        f"{actual if actual is not None else float('nan'):.2f} "
        f"(target {wanted if wanted is not None else 0.0:.2f}) {belt.get('state') or ''}"
    )
    health = progress.get("health") or {}
    stream_text = (
        f"{health.get('rate_hz', 0.0):.1f} Hz, {health.get('dropped', 0)} dropped "
        f"({100 * health.get('drop_fraction', 0.0):.2f} %)"
    )
    return str(progress.get("state")), stage_text, steps_text, belt_text, stream_text


def progress_rows(progress: dict[str, Any]) -> list[tuple[str, str]]:
    """The engine's live view as label/value lines for the terminal."""
    state, stage, steps, belt, stream = progress_summary(progress)
    return [
        ("state", state),
        ("stage", stage),
        ("steps left/right, counted", steps),
        ("belt km/h", belt),
        ("stream", stream),
        ("running quality", _quality_text(progress.get("quality"))),
        *((topic, text) for topic, text in (progress.get("notices") or {}).items()),
    ]


def _print_report(report: SessionReport) -> None:
    console.print(
        f"session {report.session_id}: [bold]{report.state}[/] ({report.reason}); "
        f"recordings in {report.folder}"
    )
    if report.score is not None:
        print_table({report.score.system: report.score}, None)
    if report.score_error:
        err_console.print(f"not scored: {report.score_error}")
    if report.timing is not None:
        from mocapbench.daemon.timing import timing_text

        console.print(timing_text(report.timing), highlight=False, markup=False)
    if report.vendor_takes:
        console.print(f"vendor takes: {', '.join(report.vendor_takes)}")
    for error in report.take_errors:
        err_console.print(f"vendor take: {error}", highlight=False)
    if report.storage_error:
        err_console.print(f"database: {report.storage_error}", highlight=False)


@app.command()
def rescore(
    session: Annotated[
        int | None, typer.Argument(help="Session id (or choose sessions with --where).")
    ] = None,
    param: Annotated[
        list[str] | None,
        typer.Option("--param", help="Scoring parameter override, key=value (repeatable)."),
    ] = None,
    where: Annotated[
        str | None,
        typer.Option(
            "--where",
            help="Sessions to sweep: FIELD OP VALUE joined by 'and' (fields id, system, "
            "subject, station, state, operator), e.g. 'system=art and state=done'.",
        ),
    ] = None,
    sweep: Annotated[
        Path | None,
        typer.Option(
            "--sweep", help="Sweep file (TOML: one table of parameters per set, sets.NAME)."
        ),
    ] = None,
    executor: Annotated[
        str,
        typer.Option("--executor", help="Where sweep tasks run: local or dask://HOST:PORT."),
    ] = "local",
    workers: Annotated[
        int | None,
        typer.Option("--workers", min=1, help="Local executor's processes (default: CPUs)."),
    ] = None,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the sweep's summary as JSON.")
    ] = False,
    url: UrlOpt = None,
) -> None:
    """Score a session again from its raw recording; adds a score set (never overwrites).
    With --where and --sweep: every chosen session with every parameter set of the sweep file
    (each a score set of origin sweep, stored once), then the ranking's stability."""
    if where is not None or sweep is not None:
        if session is not None or param:
            raise MocapbenchError("give SESSION [--param ...] or --where and --sweep, not both")
        if where is None or sweep is None:
            raise MocapbenchError("a sweep needs both --where QUERY and --sweep FILE")
        _rescore_sweep(where, sweep, executor, workers, as_json, url)
        return
    if session is None:
        raise MocapbenchError("give a SESSION id, or --where QUERY --sweep FILE")
    from mocapbench.daemon.salvage import rescore_session
    from mocapbench.daemon.score_overrides import parse_overrides

    db = open_database(current_settings(), url)
    params = parse_overrides(param or [])
    set_id, score = rescore_session(db, session, params)
    console.print(f"session {session}: score set {set_id} added (origin rescore)")
    print_table({score.system: score}, None)


def _rescore_sweep(
    where: str, sweep_file: Path, executor: str, workers: int | None, as_json: bool, url: str | None
) -> None:
    import json
    import time

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from mocapbench.daemon import sweep as sweeping
    from mocapbench.daemon.results import json_ready
    from mocapbench.daemon.storage.selection import parse_selection

    conditions = parse_selection(where)  # both checked before the database is opened
    sweep_of = sweeping.load_sweep(sweep_file)
    if executor != "local" and not executor.startswith("dask://"):
        raise MocapbenchError(f"--executor {executor!r}: use local or dask://HOST:PORT")
    target = sweeping.worker_url(url or current_settings().storage.url)
    db = open_database(current_settings(), target)
    plan = sweeping.plan_sweep(db, target, conditions, sweep_of)
    if not plan.sessions:
        raise MocapbenchError(f"--where {where!r}: no session with a frames recording matches")
    skipped = len(plan.without_frames)
    err_console.print(
        f"{len(plan.sessions)} session(s) x {len(sweep_of.sets)} parameter set(s): "
        f"{plan.stored} stored already, {len(plan.tasks)} to score on {executor}"
        + (f"; {skipped} session(s) without frames skipped" if skipped else ""),
        highlight=False,
    )
    started = time.perf_counter()
    with Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=err_console,
        transient=False,
    ) as progress:
        bar = progress.add_task("scoring", total=len(plan.tasks))
        run = sweeping.execute(
            plan, executor, workers=workers, on_outcome=lambda _o: progress.advance(bar)
        )
    summary = sweeping.sweep_summary(db, run, time.perf_counter() - started)
    if as_json:
        print(json.dumps(json_ready(summary), indent=2))
    else:
        _print_sweep(summary)
    if run.failed:
        raise typer.Exit(1)


def _print_sweep(summary: dict[str, Any]) -> None:
    stability = summary["stability"]
    console.print(
        f"{summary['ran']} task(s) run: {summary['added']} set(s) added, "
        f"{summary['found_stored']} found stored, {len(summary['failed'])} failed; "
        f"{summary['already_stored']} stored before this run",
        highlight=False,
    )
    for failure in summary["failed"]:
        err_console.print(
            f"session {failure['session']}, set {failure['set']}: not scored: {failure['error']}",
            highlight=False,
        )
    for measure in ("pca_efficiency", "entropy_bits"):
        better = "higher" if measure == "pca_efficiency" else "lower"
        table = Table(
            title=f"ranking of {stability['rank_by']}s by {measure} ({better} is better) "
            f"against set {stability['baseline']}"
        )
        for column in ("set", "sessions", "Kendall tau", "moved", "max shift", "ranking"):
            table.add_column(column)
        for entry in stability["sets"]:
            result = entry["measures"][measure]
            tau = result["kendall_tau"]
            table.add_row(
                entry["name"],
                str(entry["sessions_scored"]),
                "-" if tau is None else f"{tau:.3f}",
                f"{result['moved']} of {result['compared']}",
                str(result["max_shift"]),
                " > ".join(result["ranking"][:8]) + (" ..." if len(result["ranking"]) > 8 else ""),
            )
        console.print(table)


@app.command()
def salvage(
    path: Annotated[Path, typer.Argument(help="A session folder or its frames.mcf.")],
    url: UrlOpt = None,
) -> None:
    """Rebuild and score a session from the raw files a crash left behind."""
    from mocapbench.daemon.salvage import salvage_recording

    db = open_database(current_settings(), url)
    result = salvage_recording(db, path)
    console.print(
        f"session {result.session_id}: salvaged {result.stages} stage(s), {result.frames} frames"
        + (" (torn tail ignored)" if result.truncated else "")
        + (f"; score set {result.score_set}" if result.score_set is not None else "")
    )
    if result.not_scored:
        err_console.print(f"not scored: {result.not_scored}", highlight=False)


@app.command("report")
def report_command(
    session: Annotated[int, typer.Argument(help="Session id.")],
    compare: Annotated[
        list[int] | None,
        typer.Option("--compare", help="Another session to compare with (repeatable)."),
    ] = None,
    output: Annotated[Path, typer.Option("-o", "--output", help="HTML file to write.")] = Path(
        "report.html"
    ),
    origin: Annotated[
        str,
        typer.Option(
            "--origin",
            help="Report the newest score set of the live recording or of the imported "
            "post-processed exports: live or post-processed.",
        ),
    ] = "live",
    score_set: Annotated[
        list[int] | None,
        typer.Option(
            "--score-set",
            help="Report this score set instead of the session's newest (repeatable, one per "
            "session).",
        ),
    ] = None,
    verify: Annotated[
        bool,
        typer.Option(
            "--verify",
            help="Score the recording again with the set's parameters and say whether that "
            "reproduces the stored set.",
        ),
    ] = False,
    url: UrlOpt = None,
) -> None:
    """An HTML report (figures like the paper's) of a session, or a comparison of sessions,
    from their stored score sets; live and post-processed measures side by side where
    exports were imported."""
    from mocapbench.daemon.report import render_report
    from mocapbench.daemon.stored_scores import report_document

    db = open_database(current_settings(), url)
    document = report_document(
        db, [session, *(compare or [])], origin=origin, score_sets=score_set or (), verify=verify
    )
    output.write_text(render_report(document), encoding="utf-8")
    for label, source in document["score_sources"].items():
        console.print(f"{label}: {source}", highlight=False)
    if "ranking" in document:
        print_document(document)
    console.print(f"report of {len(document['systems'])} session(s) written to {output}")


def print_table(systems: Any, comparison: Any) -> None:
    from mocapbench.daemon.cli.score_commands import print_table as table

    table(systems, comparison)


def print_document(document: dict[str, Any]) -> None:
    from mocapbench.daemon.cli.score_commands import print_document as table

    table(document)
