"""``mocapbench demo``: the offline benchmark of the paper on four simulated systems.

The paper's protocol (100 steps at 4 km/h, then 100 at 6 km/h) is walked by the synthetic
subject as each of the four systems of Manns et al. would capture it (A.R.T., Vicon,
OptiTrack, The Captury: their frame rates and degradation profiles), exported to BVH as the
vendors' software would, and the BVH files are scored and compared exactly as a lab's own
exports would be.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

from mocapbench.daemon.cli import app, current_settings
from mocapbench.daemon.cli.score_commands import print_table
from mocapbench.daemon.results import load_takes, score_document
from mocapbench.motion.bvh import write_bvh
from mocapbench.scoring.params import ScoringParameters
from mocapbench.scoring.pipeline import SystemScore, compare_systems, score_system

SYSTEMS = ("art", "vicon", "optitrack", "captury")
console = Console()
err_console = Console(stderr=True)


@app.command("demo")
def demo(
    out: Annotated[Path, typer.Option("--out", help="Folder for the BVH files and report.")] = Path(
        "demo-output"
    ),
    steps: Annotated[int, typer.Option(help="Steps per speed stage (paper: 100).")] = 100,
    seed: Annotated[int, typer.Option(help="Seed of the simulated subject.")] = 1,
) -> None:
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

    (out / "report.html").write_text(render_report(document, systems), encoding="utf-8")
    console.print(
        f"\nScores: {out / 'scores.json'}; report with figures: {out / 'report.html'}.\n"
        "Higher PCA efficiency and lower entropy mean more consistent steps, i.e. data better "
        "suited to data-driven motion synthesis. Re-score the BVH files yourself with\n"
        f"  mocapbench compare --system art={out}/art.bvh --system vicon={out}/vicon.bvh ..."
    )
