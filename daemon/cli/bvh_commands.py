"""``mocapbench export``: BVH to global joint positions (metres, canonical frame) as CSV or NPZ;
a session, frames recording or BVH to C3D with its gait events."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from mocapbench.daemon.cli import app, current_settings
from mocapbench.motion import MocapbenchError
from mocapbench.motion.bvh import read_bvh_positions
from mocapbench.motion.export import write_positions_csv, write_positions_npz


@app.command("export")
def export_positions(
    source: Annotated[
        str,
        typer.Argument(
            help="BVH file to read; for a .c3d output also a frames recording or a session id."
        ),
    ],
    output: Annotated[Path, typer.Option("-o", "--output", help="OUT.csv, OUT.npz or OUT.c3d")],
    units: Annotated[
        str | None, typer.Option(help="Units of the BVH file: auto, m, cm, mm.")
    ] = None,
    up: Annotated[str | None, typer.Option(help="Up axis of the BVH file: auto, y, z.")] = None,
    url: Annotated[
        str | None, typer.Option("--url", help="Database URL for a session (default: storage.url).")
    ] = None,
) -> None:
    """Write the global joint positions of every frame (metres, right-handed, Z up).

    CSV columns: frame, time, then <joint>_x, <joint>_y, <joint>_z in skeleton order.
    NPZ arrays: time (T,), names (J,), positions (T, J, 3).
    C3D: joint centres as points (mm), segment poses as rotations, toe-offs and stages as
    events (README, "Lab formats").
    """
    suffix = output.suffix.lower()
    if suffix not in (".csv", ".npz", ".c3d"):
        raise MocapbenchError(
            f"output must end in .csv or .npz (positions) or .c3d (C3D), not {output.name!r}"
        )
    settings = current_settings()
    file_units = _choice(units or settings.bvh.units, ("auto", "m", "cm", "mm"), "--units")
    file_up = _choice(up or settings.bvh.up, ("auto", "y", "z"), "--up")
    if suffix == ".c3d":
        _export_c3d(source, output, file_units, file_up, url)
        return
    bvh_file = Path(source)
    take, positions = read_bvh_positions(bvh_file, units=file_units, up=file_up)  # type: ignore[arg-type]
    if suffix == ".csv":
        write_positions_csv(output, take.skeleton.names, take.frame, take.time, positions)
    else:
        write_positions_npz(output, take.skeleton.names, take.time, positions)
    typer.echo(
        f"{bvh_file.name}: {take.n_frames} frames at {take.rate_hz:g} Hz, "
        f"{take.skeleton.n_joints} joints (file in {take.meta.units}, {take.meta.up}-up) "
        f"-> {output}",
        err=True,
    )


def _export_c3d(source: str, output: Path, units: str, up: str, url: str | None) -> None:
    from mocapbench.daemon.c3d_export import export_c3d
    from mocapbench.daemon.cli.session_commands import open_database

    db = open_database(current_settings(), url) if source.isdigit() else None
    try:
        done = export_c3d(source, output, db=db, units=units, up=up)  # type: ignore[arg-type]
    finally:
        if db is not None:
            db.close()
    take = done.take
    typer.echo(
        f"{source}: {take.n_frames} frames at {take.rate_hz:g} Hz, {take.skeleton.n_joints} "
        f"joints, {done.toe_offs} toe-offs, {len(done.events) - done.toe_offs} stage events "
        f"-> {output}",
        err=True,
    )
    for part, why in done.not_detected.items():
        typer.echo(f"  {part}: no toe-off events ({why})", err=True)


def _choice(value: str, allowed: tuple[str, ...], flag: str) -> str:
    if value not in allowed:
        raise MocapbenchError(f"{flag} must be one of {', '.join(allowed)}, not {value!r}")
    return value
