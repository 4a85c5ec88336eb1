"""Plain-array exports of global joint positions that other tools (and people) read."""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray


def write_positions_csv(
    path: str | os.PathLike[str],
    names: Sequence[str],
    frame: NDArray[np.int64],
    time: NDArray[np.float64],
    positions: NDArray[np.float64],
) -> None:
    """CSV with columns ``frame,time,<joint>_x,<joint>_y,<joint>_z,...`` (metres, seconds)."""
    header = ["frame", "time"] + [f"{n}_{axis}" for n in names for axis in "xyz"]
    flat = positions.reshape(len(time), -1)
    target = Path(path)
    tmp = target.with_name(f".{target.name}.partial")
    with tmp.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        for t in range(len(time)):
            writer.writerow([int(frame[t]), f"{time[t]:.6f}", *(f"{v:.6f}" for v in flat[t])])
    tmp.replace(target)


def write_positions_npz(
    path: str | os.PathLike[str],
    names: Sequence[str],
    time: NDArray[np.float64],
    positions: NDArray[np.float64],
) -> None:
    """NPZ with ``time (T,)``, ``names (J,)`` and ``positions (T, J, 3)``."""
    target = Path(path)
    tmp = target.with_name(f".{target.name}.partial.npz")
    np.savez(tmp, time=time, names=np.array(list(names)), positions=positions)
    tmp.replace(target)
