"""``mocapbench synth``: a synthetic treadmill walk written as BVH (or NPZ)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from mocapbench.daemon.cli import app
from mocapbench.motion import MocapbenchError, Take
from mocapbench.motion.bvh import write_bvh
from mocapbench.motion.degrade import profile_names
from mocapbench.motion.skeletons import skeleton_names


@app.command("synth")
def synth(
    output: Annotated[Path, typer.Option("-o", "--output", help="OUT.bvh or OUT.npz")],
    speed: Annotated[float, typer.Option(help="Belt speed of the first stage, km/h.")] = 4.0,
    then: Annotated[
        list[float] | None, typer.Option("--then", help="Speed of a further stage, km/h.")
    ] = None,
    steps: Annotated[
        list[int] | None, typer.Option("--steps", help="Steps of each stage, in order.")
    ] = None,
    skeleton: Annotated[
        str, typer.Option(help=f"Skeleton template: {', '.join(skeleton_names())}.")
    ] = "optitrack",
    profile: Annotated[
        str, typer.Option(help=f"Degradation profile: {', '.join(profile_names())}.")
    ] = "ideal",
    rate: Annotated[
        float | None, typer.Option(help="Frame rate, Hz (default: the profile's system rate).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Random seed (same seed, same walk).")] = 0,
    acceleration: Annotated[
        float, typer.Option(help="Belt acceleration between stages, m/s^2.")
    ] = 0.2,
    gap_fill: Annotated[
        bool,
        typer.Option(
            "--gap-fill/--no-gap-fill",
            help="Fill occlusion gaps as the profile does, or leave them NaN (NPZ only).",
        ),
    ] = True,
    units: Annotated[str, typer.Option(help="BVH units: m, cm or mm.")] = "cm",
    up: Annotated[str, typer.Option(help="BVH up axis: y or z.")] = "y",
) -> None:
    """Walk a belt-speed schedule, e.g. ``--speed 4 --steps 100 --then 6 --steps 100``.

    Steps are counted toe-off to contralateral toe-off once the belt is at speed; the belt
    ramps between stages. NPZ holds the take's arrays plus the ground truth (stages, toe-off
    and heel-strike times) as JSON in ``meta``.
    """
    from mocapbench.motion.walker import BeltSchedule, Stage, degradation_profile, synthesize

    suffix = output.suffix.lower()
    if suffix not in (".bvh", ".npz"):
        raise MocapbenchError(f"output must end in .bvh or .npz, not {output.name!r}")
    speeds = [speed, *(then or [])]
    counts = steps or [100]
    if len(counts) != len(speeds):
        raise MocapbenchError(
            f"{len(speeds)} stage speed(s) but {len(counts)} --steps; give one --steps per stage"
        )
    schedule = BeltSchedule(
        tuple(Stage(v, n) for v, n in zip(speeds, counts, strict=True)), acceleration
    )
    chosen = degradation_profile(profile)
    if not gap_fill:
        if suffix == ".bvh":
            raise MocapbenchError("--no-gap-fill leaves gaps, which BVH cannot carry; use .npz")
        chosen = chosen.with_changes(gap_fill="none")
    take = synthesize(
        schedule,
        skeleton=skeleton,
        rate_hz=rate if rate is not None else chosen.rate_hz,
        seed=seed,
        profile=chosen,
    )
    if suffix == ".bvh":
        write_bvh(take, output, units=units, up=up)
    else:
        write_take_npz(take, output)
    stages = ", ".join(
        f"{s['steps']} steps at {s['speed_kmh']:g} km/h ({s['cadence_spm']:.1f} steps/min)"
        for s in take.meta.extra["stages"]
    )
    typer.echo(
        f"{take.n_frames} frames at {take.rate_hz:g} Hz ({take.time[-1]:.1f} s), "
        f"{skeleton} skeleton, {chosen.name} profile, seed {seed}: {stages} -> {output}",
        err=True,
    )


def write_take_npz(take: Take, path: Path) -> None:
    """The take's arrays, skeleton and metadata (JSON) in one NPZ."""
    extra = dict(take.meta.extra)
    arrays: dict[str, Any] = {
        "time": take.time,
        "frame": take.frame,
        "root_position": take.root_position,
        "rotation": take.rotation,
        "valid": take.valid,
        "names": np.array(take.skeleton.names),
        "parents": np.array(take.skeleton.parents),
        "offsets": take.skeleton.offsets,
        "belt_speed_kmh": np.asarray(extra.pop("belt_speed_kmh")),
    }
    if take.local_translation is not None:
        arrays["local_translation"] = take.local_translation
    meta = {"system": take.meta.system, "source": take.meta.source, "rate_hz": take.rate_hz}
    arrays["meta"] = np.array(json.dumps({**meta, **extra}))
    tmp = path.with_name(f".{path.name}.partial.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)
