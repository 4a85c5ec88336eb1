"""``mocapbench score`` and ``mocapbench compare``: the paper's measures on BVH files."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn
from rich.table import Table

from mocapbench.daemon.cli import app, current_settings
from mocapbench.daemon.results import expand_inputs, load_takes, score_document
from mocapbench.daemon.score_overrides import parse_overrides
from mocapbench.motion import MocapbenchError, Take
from mocapbench.scoring.params import JointNames, ScoringParameters
from mocapbench.scoring.pipeline import Comparison, SystemScore, compare_systems, score_system

console = Console()
err_console = Console(stderr=True)

JOINT_KEYS = ("pelvis", "left_foot", "right_foot", "left_toe", "right_toe")

JsonFlag = Annotated[bool, typer.Option("--json", help="Print one JSON document to stdout.")]
ReportOption = Annotated[
    Path | None, typer.Option("--report", help="Write a self-contained HTML report here.")
]
JointOption = Annotated[
    list[str] | None,
    typer.Option("--joint", help="Name a gait joint, e.g. --joint left_foot=LAnkle (repeatable)."),
]
EventOption = Annotated[
    str, typer.Option("--events", help="Toe-off detection: zeni (default) or oconnor.")
]
EntropyOption = Annotated[
    str | None,
    typer.Option(
        "--entropy",
        help="Entropy reading: pooled-joint-mm (default), per-dimension, fixed-width-mm, "
        "paper-concatenated (the default of --method paper).",
    ),
]
MethodOption = Annotated[
    str,
    typer.Option(
        "--method",
        help="ours (default) or paper: the paper's method read literally (docs/scoring.md).",
    ),
]
ENTROPY_READINGS = ("pooled-joint-mm", "per-dimension", "fixed-width-mm", "paper-concatenated")


ParamOption = Annotated[
    list[str] | None,
    typer.Option(
        "--param",
        help="Scoring parameter override, KEY=VALUE (repeatable; as for rescore). "
        "Wins over --joint, --events and --entropy.",
    ),
]


def build_parameters(
    joints: list[str] | None,
    events: str,
    entropy: str | None,
    overrides: list[str] | None = None,
    method: str = "ours",
) -> ScoringParameters:
    """The named options first, then every ``--param`` (one parser for score, compare and
    rescore: ``score_overrides.parse_overrides``)."""
    names: dict[str, str] = {}
    for item in joints or []:
        key, sep, value = item.partition("=")
        if not sep or key not in JOINT_KEYS or not value:
            raise MocapbenchError(
                f"--joint {item!r}: expected KEY=NAME with KEY one of {', '.join(JOINT_KEYS)}"
            )
        names[key] = value
    if events not in ("zeni", "oconnor"):
        raise MocapbenchError(f"--events must be zeni or oconnor, not {events!r}")
    if entropy is not None and entropy not in ENTROPY_READINGS:
        raise MocapbenchError(f"--entropy: unknown reading {entropy!r}")
    if method not in ("ours", "paper"):
        raise MocapbenchError(f"--method must be ours or paper, not {method!r}")
    named = ScoringParameters.paper() if method == "paper" else ScoringParameters()
    named = dataclasses.replace(
        named,
        joints=JointNames(**names),
        event_method=events,  # type: ignore[arg-type]
        entropy_reading=entropy or named.entropy_reading,  # type: ignore[arg-type]
    )
    return parse_overrides(overrides or [], base=named)


def load_systems(groups: dict[str, list[str]], quiet: bool) -> dict[str, list[tuple[str, Take]]]:
    """Every system's takes, read from its files, with a progress bar on stderr."""
    settings = current_settings()
    files = {name: expand_inputs(patterns) for name, patterns in groups.items()}
    total = sum(len(f) for f in files.values())
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn())
    with Progress(*columns, console=err_console, transient=True, disable=quiet) as bar:
        reading = bar.add_task("reading", total=total)
        return {
            name: load_takes(
                paths,
                name,
                settings.bvh.units,
                settings.bvh.up,
                progress=lambda _: bar.advance(reading),
            )
            for name, paths in files.items()
        }


def score_loaded(
    takes: dict[str, list[tuple[str, Take]]], params: ScoringParameters, quiet: bool
) -> dict[str, SystemScore]:
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn())
    total = sum(len(t) for t in takes.values())
    with Progress(*columns, console=err_console, transient=True, disable=quiet) as bar:
        scoring = bar.add_task("cutting steps", total=total)
        return {
            name: score_system(name, system, params, progress=lambda _: bar.advance(scoring))
            for name, system in takes.items()
        }


def score_systems(
    groups: dict[str, list[str]], params: ScoringParameters, quiet: bool
) -> dict[str, SystemScore]:
    """Read and score every system's files, with progress bars on stderr."""
    return score_loaded(load_systems(groups, quiet), params, quiet)


def _with_interval(
    value: float | None, interval: list[float | None] | None, scale: float, digits: int
) -> str:
    """A value of a score document (None: not finite) with its interval where there is one."""
    if value is None:
        return "—"
    text = f"{scale * value:.{digits}f}"
    bounds = [float("nan") if v is None else v for v in interval or ()]
    if bounds and all(np.isfinite(bounds)):
        text += f" [{scale * bounds[0]:.{digits}f}, {scale * bounds[1]:.{digits}f}]"
    return text


def print_table(systems: dict[str, SystemScore], comparison: Comparison | None) -> None:
    print_document(score_document(systems, comparison))


def print_document(document: dict[str, Any]) -> None:
    """The measures table of a score document (fresh or stored), and its ranking."""
    table = Table(title="mocapbench scores (Manns, Otto & Mauer 2016); [95 % interval over steps]")
    for column in (
        "system",
        "side",
        "steps",
        "PCA eff. (%)",
        "entropy (bits)",
        "log2 N",
        "SPARC",
        "LDLJ",
    ):
        table.add_column(column, justify="left" if column in ("system", "side") else "right")
    for name, system in document["systems"].items():
        for side in ("left", "right", "mean"):
            m, iv = system["measures"][side], system["intervals"].get(side, {})
            steps = str(system["steps"][side]) if side != "mean" else ""
            table.add_row(
                name,
                side,
                steps,
                _with_interval(m["pca_efficiency"], iv.get("pca_efficiency"), 100, 2),
                _with_interval(m["entropy_bits"], iv.get("entropy_bits"), 1, 2),
                _with_interval(m["entropy_log2_n"], None, 1, 2),
                _with_interval(m["sparc"], iv.get("sparc"), 1, 3),
                _with_interval(m["ldlj"], iv.get("ldlj"), 1, 2),
            )
    console.print(table)
    for measure, order in (document.get("ranking") or {}).items():
        console.print(f"[bold]{measure}[/]: {' > '.join(order)}")
    for name, row in (document.get("selectivity_paper") or {}).get("pca_efficiency", {}).items():
        verdict = "selective" if row["selective"] else "NOT selective"
        console.print(
            f"  PCA efficiency {name}: closest system {row['closest']} at "
            f"{_with_interval(row['ratio'], None, 1, 2)} x its own left/right difference "
            f"({verdict}; the paper: >= 3)"
        )


def print_sensitivity(sensitivity: dict[str, dict[str, dict[str, Any]]]) -> None:
    console.print("[bold]sensitivity[/]: the ranking with one choice changed")
    for choice, values in sensitivity.items():
        for value, result in values.items():
            if "error" in result:
                console.print(f"  {choice}={value}: not scored ({result['error']})")
                continue
            changed = [m for m, same in result["same"].items() if not same]
            verdict = f"changes {', '.join(changed)}" if changed else "no ranking changes"
            console.print(f"  {choice}={value}: {verdict}")


def emit(
    systems: dict[str, SystemScore],
    comparison: Comparison | None,
    as_json: bool,
    report: Path | None,
    extra: dict[str, Any] | None = None,
) -> None:
    document = score_document(systems, comparison)
    document.update(extra or {})
    if as_json:
        typer.echo(json.dumps(document, indent=2))
    else:
        print_document(document)
        if extra and "sensitivity" in extra:
            print_sensitivity(extra["sensitivity"])
    if report is not None:
        from mocapbench.daemon.report import render_report  # matplotlib only when reporting

        report.write_text(render_report(document), encoding="utf-8")
        err_console.print(f"report written to {report}")


@app.command("score")
def score(
    files: Annotated[list[str], typer.Argument(help="BVH files or globs of one system.")],
    system: Annotated[str, typer.Option("--system", help="Name of the system.")] = "system",
    as_json: JsonFlag = False,
    report: ReportOption = None,
    joint: JointOption = None,
    events: EventOption = "zeni",
    entropy: EntropyOption = None,
    param: ParamOption = None,
    method: MethodOption = "ours",
) -> None:
    """Score one system: PCA efficiency, entropy, SPARC and LDLJ per stance side."""
    params = build_parameters(joint, events, entropy, param, method)
    systems = score_systems({system: files}, params, quiet=as_json)
    emit(systems, None, as_json, report)


@app.command("compare")
def compare(
    system: Annotated[
        list[str], typer.Option("--system", help="NAME=GLOB, once per system (repeatable).")
    ],
    as_json: JsonFlag = False,
    report: ReportOption = None,
    joint: JointOption = None,
    events: EventOption = "zeni",
    entropy: EntropyOption = None,
    param: ParamOption = None,
    method: MethodOption = "ours",
    sensitivity: Annotated[
        bool,
        typer.Option(
            "--sensitivity",
            help="Score again with each named choice changed (docs/scoring.md) and say which "
            "rankings change; several times slower.",
        ),
    ] = False,
) -> None:
    """Score several systems and rank them, with the paper's selectivity and our pair statistic."""
    groups: dict[str, list[str]] = {}
    for item in system:
        name, sep, pattern = item.partition("=")
        if not sep or not name or not pattern:
            raise MocapbenchError(f"--system {item!r}: expected NAME=GLOB")
        groups.setdefault(name, []).append(pattern)
    if len(groups) < 2:
        raise MocapbenchError("compare needs at least two systems (--system A=... --system B=...)")
    params = build_parameters(joint, events, entropy, param, method)
    takes = load_systems(groups, quiet=as_json)
    systems = score_loaded(takes, params, quiet=as_json)
    comparison = compare_systems(systems)
    extra = None
    if sensitivity:
        from mocapbench.scoring.sensitivity import ranking_sensitivity

        extra = {"sensitivity": ranking_sensitivity(takes, params, comparison.ranking)}
    emit(systems, comparison, as_json, report, extra)
