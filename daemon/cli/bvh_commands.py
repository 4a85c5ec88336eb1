"""``mocapbench export``: BVH to global joint positions (metres, canonical frame) as CSV or NPZ."""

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
    bvh_file: Annotated[Path, typer.Argument(help="BVH file to read.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="OUT.csv or OUT.npz")],
    units: Annotated[
        str | None, typer.Option(help="Units of the BVH file: auto, m, cm, mm.")
    ] = None,
    up: Annotated[str | None, typer.Option(help="Up axis of the BVH file: auto, y, z.")] = None,
) -> None:
    """Write the global joint positions of every frame (metres, right-handed, Z up).

    CSV columns: frame, time, then <joint>_x, <joint>_y, <joint>_z in skeleton order.
    NPZ arrays: time (T,), names (J,), positions (T, J, 3).
    """
    suffix = output.suffix.lower()
    if suffix not in (".csv", ".npz"):
        raise MocapbenchError(f"output must end in .csv or .npz, not {output.name!r}")
    settings = current_settings()
    file_units = _choice(units or settings.bvh.units, ("auto", "m", "cm", "mm"), "--units")
    file_up = _choice(up or settings.bvh.up, ("auto", "y", "z"), "--up")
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


def _choice(value: str, allowed: tuple[str, ...], flag: str) -> str:
    if value not in allowed:
        raise MocapbenchError(f"{flag} must be one of {', '.join(allowed)}, not {value!r}")
    return value
