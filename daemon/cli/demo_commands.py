"""``mocapbench demo``: the paper's protocol live, on four emulated systems, into SQLite
(``daemon/live_demo.py``); ``mocapbench demo --offline``: the same on exported BVH files.

Offline: the paper's protocol (100 steps at 4 km/h, then 100 at 6 km/h) is walked by the synthetic
subject as each of the four systems of Manns et al. would capture it (A.R.T., Vicon,
OptiTrack, The Captury: their frame rates and degradation profiles), exported to BVH as the
vendors' software would, and the BVH files are scored and compared exactly as a lab's own
exports would be.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

from mocapbench.daemon.cli import app, current_settings
from mocapbench.daemon.cli.score_commands import print_table
from mocapbench.daemon.results import load_takes, score_document
from mocapbench.motion import MocapbenchError
from mocapbench.motion.bvh import write_bvh
from mocapbench.scoring.params import ScoringParameters
from mocapbench.scoring.pipeline import SystemScore, compare_systems, score_system

SYSTEMS = ("art", "vicon", "optitrack", "captury")
console = Console()
err_console = Console(stderr=True)


@app.command("demo")
def demo(
    out: Annotated[
        Path, typer.Option("--out", help="Folder for the database, recordings and report.")
    ] = Path("demo-output"),
    offline: Annotated[
        bool, typer.Option("--offline", help="Score simulated BVH exports instead (no hardware).")
    ] = False,
    time_scale: Annotated[
        float, typer.Option("--time-scale", help="How much faster than real time (live demo).")
    ] = 6.0,
    protocol: Annotated[
        str, typer.Option("--protocol", help="Measuring protocol (live demo).")
    ] = "paper",
    steps: Annotated[int, typer.Option(help="Steps per speed stage, offline (paper: 100).")] = 100,
    seed: Annotated[int, typer.Option(help="Seed of the simulated subject.")] = 1,
) -> None:
    """The paper's protocol on four emulated systems, live into SQLite (or --offline on BVH)."""
    if offline:
        offline_demo(out, steps, seed)
    else:
        live_demo(out, time_scale, protocol, seed)


def offline_demo(out: Path, steps: int, seed: int) -> None:
    """Simulate the paper's protocol on four systems, score the BVH exports and compare."""
    # the walker pulls in scipy.signal: imported here so other commands start faster
    from mocapbench.motion.degrade import degradation_profile
    from mocapbench.motion.walker import BeltSchedule, Stage, synthesize

    out.mkdir(parents=True, exist_ok=True)
    schedule = BeltSchedule((Stage(4.0, steps), Stage(6.0, steps)))
    console.print(
        f"[bold]mocapbench demo[/]: one simulated subject walks {steps} steps at 4 km/h and "
        f"{steps} at 6 km/h on a treadmill, captured by four simulated systems "
        f"({', '.join(SYSTEMS)}); each capture is exported to BVH in {out}/ and scored as a "
        "lab's own export would be."
    )
    settings = current_settings()
    params = ScoringParameters()
    systems: dict[str, SystemScore] = {}
    columns = (TextColumn("{task.description:<28}"), BarColumn(), MofNCompleteColumn())
    with Progress(*columns, console=err_console, transient=True) as bar:
        task = bar.add_task("simulating and scoring", total=len(SYSTEMS) * 3)
        for name in SYSTEMS:
            profile = degradation_profile(name)
            bar.update(task, description=f"{name}: walking ({profile.rate_hz:g} Hz)")
            take = synthesize(
                schedule, skeleton=name, rate_hz=profile.rate_hz, seed=seed, profile=name
            )
            bar.advance(task)
            bar.update(task, description=f"{name}: writing BVH")
            path = out / f"{name}.bvh"
            write_bvh(take, path)
            bar.advance(task)
            bar.update(task, description=f"{name}: scoring")
            takes = load_takes([path], name, settings.bvh.units, settings.bvh.up)
            systems[name] = score_system(name, takes, params)
            bar.advance(task)
    comparison = compare_systems(systems)
    print_table(systems, comparison)
    document = score_document(systems, comparison)
    (out / "scores.json").write_text(json.dumps(document, indent=2), encoding="utf-8")
    from mocapbench.daemon.report import render_report  # matplotlib only when reporting

    (out / "report.html").write_text(render_report(document), encoding="utf-8")
    console.print(
        f"\nScores: {out / 'scores.json'}; report with figures: {out / 'report.html'}.\n"
        "Higher PCA efficiency and lower entropy mean more consistent steps, i.e. data better "
        "suited to data-driven motion synthesis. Re-score the BVH files yourself with\n"
        f"  mocapbench compare --system art={out}/art.bvh --system vicon={out}/vicon.bvh ..."
    )


def live_demo(out: Path, time_scale: float, protocol: str, seed: int) -> None:
    """Each system in turn: emulated server + emulated Modbus belt -> session -> SQLite."""
    import asyncio
    import time

    from mocapbench.daemon.live_demo import DEMO_SYSTEMS, demo_settings, run_demo
    from mocapbench.daemon.report import render_report
    from mocapbench.protocol.definition import load_protocol

    if time_scale <= 0:
        raise MocapbenchError("--time-scale must be positive")
    chosen = load_protocol(protocol)
    if current_settings().log_level == "INFO":  # the board shows the states; INFO lines would
        for name in ("mocapbench", "pymodbus"):  # scroll it away (--log-level DEBUG keeps all)
            logging.getLogger(name).setLevel(logging.WARNING)
    out.mkdir(parents=True, exist_ok=True)
    settings = demo_settings(current_settings(), out.resolve(), time_scale, protocol)
    console.print(
        f"[bold]mocapbench demo[/]: the measuring protocol [bold]{chosen.name}[/] "
        f"({chosen.description}) on the paper's four systems in turn, live: an emulated vendor "
        "server and an emulated Modbus belt drive on loopback, the real clients, the safety "
        f"layer, the session engine, recordings and SQLite, {time_scale:g}x real time."
    )
    board = LiveBoard(DEMO_SYSTEMS)
    started = time.monotonic()
    with board.live(err_console):
        reports = asyncio.run(run_demo(settings, DEMO_SYSTEMS, seed=seed, on_engine=board.attach))
    elapsed = time.monotonic() - started
    systems = {r.score.system: r.score for r in reports.values() if r.score is not None}
    for key, report in reports.items():
        if report.state != "done" or report.score is None:
            err_console.print(
                f"{key}: session {report.session_id} ended {report.state}: {report.reason}"
                + (f"; not scored: {report.score_error}" if report.score_error else "")
            )
    if not systems:
        raise MocapbenchError("no session of the demo was scored")
    comparison = compare_systems(systems) if len(systems) > 1 else None
    print_table(systems, comparison)
    document = score_document(systems, comparison) if comparison else {}
    if comparison is not None:
        (out / "scores.json").write_text(json.dumps(document, indent=2), encoding="utf-8")
        (out / "report.html").write_text(render_report(document), encoding="utf-8")
    console.print(
        f"\n{len(systems)} sessions in {elapsed:.0f} s; results in {settings.storage.url} "
        f"(mocapbench results --url {settings.storage.url}), recordings in "
        f"{settings.data_dir}/sessions/, report: {out / 'report.html'}"
    )


class LiveBoard:
    """One line per system: state, stage, steps, belt speed, stream rate."""

    def __init__(self, keys: tuple[str, ...]) -> None:
        self.keys = keys
        self.engines: dict[str, Any] = {}

    def attach(self, key: str, engine: Any) -> None:
        self.engines[key] = engine

    def table(self) -> Any:
        from rich.table import Table

        from mocapbench.daemon.cli.session_commands import progress_summary

        table = Table(show_header=True, header_style="bold")
        for column in ("system", "state", "stage", "steps L/R", "belt km/h", "stream"):
            table.add_column(column)
        for key in self.keys:
            engine = self.engines.get(key)
            if engine is None:
                table.add_row(key, "waiting", "", "", "", "")
                continue
            table.add_row(key, *progress_summary(engine.progress()))
        return table

    def live(self, console: Any) -> Any:
        from rich.live import Live

        board = self

        class _Renderable:
            def __rich__(self) -> Any:
                return board.table()

        return Live(_Renderable(), console=console, refresh_per_second=4, transient=False)
