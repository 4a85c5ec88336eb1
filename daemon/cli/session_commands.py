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
    if report.vendor_takes:
        console.print(f"vendor takes: {', '.join(report.vendor_takes)}")
    for error in report.take_errors:
        err_console.print(f"vendor take: {error}", highlight=False)
    if report.storage_error:
        err_console.print(f"database: {report.storage_error}", highlight=False)


@app.command()
def rescore(
    session: Annotated[int, typer.Argument(help="Session id.")],
    param: Annotated[
        list[str] | None,
        typer.Option("--param", help="Scoring parameter override, key=value (repeatable)."),
    ] = None,
    url: UrlOpt = None,
) -> None:
    """Score a session again from its raw recording; adds a score set (never overwrites)."""
    from mocapbench.daemon.salvage import rescore_session
    from mocapbench.daemon.score_overrides import parse_overrides

    db = open_database(current_settings(), url)
    params = parse_overrides(param or [])
    set_id, score = rescore_session(db, session, params)
    console.print(f"session {session}: score set {set_id} added (origin rescore)")
    print_table({score.system: score}, None)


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
            help="Score (and compare) the live recording or the imported post-processed "
            "exports: live or post-processed.",
        ),
    ] = "live",
    url: UrlOpt = None,
) -> None:
    """An HTML report (figures like the paper's) of a session, or a comparison of sessions;
    live and post-processed measures side by side where exports were imported."""
    from mocapbench.daemon.post_processed import score_post_processed
    from mocapbench.daemon.report import render_report
    from mocapbench.daemon.results import score_document, side_by_side
    from mocapbench.daemon.salvage import latest_parameters, score_session
    from mocapbench.scoring.pipeline import SystemScore, compare_systems

    if origin not in ("live", "post-processed"):
        raise MocapbenchError(f"--origin must be live or post-processed, not {origin!r}")
    scorer = score_session if origin == "live" else score_post_processed
    db = open_database(current_settings(), url)
    systems: dict[str, SystemScore] = {}
    pairs: dict[str, list[dict[str, Any]]] = {}
    for session_id in [session, *(compare or [])]:
        params = latest_parameters(db.session_detail(session_id))
        detail, _, pooled, _ = scorer(db, session_id, params)
        label = str(detail["system"])
        if label in systems:  # two sessions of one system: both shown, told apart
            label = f"{label} (session {session_id})"
        systems[label] = pooled
        rows = side_by_side(detail["score_sets"])
        if rows:
            pairs[f"{label}, session {session_id}"] = rows
    comparison = compare_systems(systems) if len(systems) > 1 else None
    document = score_document(systems, comparison)
    document["origin"] = origin
    document["live_vs_post_processed"] = pairs
    output.write_text(render_report(document, systems), encoding="utf-8")
    if comparison is not None:
        print_table(systems, comparison)
    console.print(f"report of {len(systems)} session(s) written to {output}")


def print_table(systems: Any, comparison: Any) -> None:
    from mocapbench.daemon.cli.score_commands import print_table as table

    table(systems, comparison)
