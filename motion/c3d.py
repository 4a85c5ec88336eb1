"""C3D writing: a take's joint centres as points, its segment poses as rotations, and events.

C3D (c3d.org) is what biomechanics tools exchange. The file is Z up like our canonical frame,
so only the units change: points and rotation translations are written in millimetres
(``POINT:UNITS = "mm"``), the unit almost every C3D reader expects.

C3D samples on a uniform clock, so frames are placed by their source frame number: file frame
``k`` (from 0) is source frame ``take.frame[0] + k`` at ``k / rate`` seconds. A dropped source
frame stays a gap (no value, residual -1, as an occluded joint), never an interpolated value;
event times are on the same clock (seconds from the first frame, the C3D convention with
``first_frame`` 1).

Beside the points, the ROTATION group (C3D's segment-pose extension, as written by Vicon and
Qualisys) holds each joint's global 4x4 transform, so the file can be read back as a take of the
same skeleton (``mocapbench import`` reads it).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from ._version import SOFTWARE_VERSION
from .errors import MocapbenchError
from .take import Take

MM_PER_M = 1000.0
EventContext = Literal["Left", "Right", "General"]


class C3DWriteError(MocapbenchError):
    """A C3D file that cannot be written (the message names the path and why)."""


@dataclass(frozen=True)
class C3DEvent:
    """One C3D event: ``time_s`` from the file's first frame; ``context`` as Vicon Nexus and
    most gait tools use it (``Left``/``Right`` for a foot's event, ``General`` otherwise)."""

    label: str
    context: EventContext
    time_s: float
    description: str = ""


def uniform_frames(take: Take) -> NDArray[np.int64]:
    """For each file frame (source frames first..last), the take's frame index or -1 (dropped)."""
    numbers = np.asarray(take.frame, dtype=np.int64)
    slots = np.full(int(numbers[-1] - numbers[0]) + 1, -1, dtype=np.int64)
    slots[numbers - numbers[0]] = np.arange(len(numbers))
    return slots


def file_time(take: Take, index: int) -> float:
    """Seconds from the file's first frame of the take's frame ``index`` (C3D clock)."""
    return float(take.frame[index] - take.frame[0]) / take.rate_hz


def _pose_arrays(take: Take) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Points ``(4, J, F)`` in mm and rotations ``(4, 4, J, F)``, gaps as NaN, and the
    ``(J, F)`` mask of values present."""
    slots = uniform_frames(take)
    present = slots >= 0
    positions, orientations = take.global_poses()
    n_files, n_joints = len(slots), take.skeleton.n_joints
    valid = np.zeros((n_files, n_joints), dtype=bool)
    valid[present] = take.valid[slots[present]] & np.isfinite(positions[slots[present]]).all(-1)
    points = np.full((n_files, n_joints, 3), np.nan)
    points[present] = positions[slots[present]] * MM_PER_M
    matrices = np.full((n_files, n_joints, 4, 4), np.nan)
    quats = orientations[slots[present]].reshape(-1, 4)
    finite = np.isfinite(quats).all(axis=1)
    rotation = np.full((len(quats), 3, 3), np.nan)
    rotation[finite] = Rotation.from_quat(quats[finite]).as_matrix()
    matrices[present, :, :3, :3] = rotation.reshape(-1, n_joints, 3, 3)
    matrices[present, :, :3, 3] = points[present]
    matrices[present, :, 3, :] = (0.0, 0.0, 0.0, 1.0)
    points[~valid] = np.nan
    matrices[~valid] = np.nan
    homogeneous = np.concatenate([points, np.ones((n_files, n_joints, 1))], axis=2)
    return (
        np.moveaxis(homogeneous, (0, 1, 2), (2, 1, 0)),
        np.moveaxis(matrices, (0, 1), (3, 2)),
        valid.T,
    )


def _event_parameters(events: Sequence[C3DEvent]) -> dict[str, Any]:
    ordered = sorted(events, key=lambda e: e.time_s)
    seconds = np.array([e.time_s for e in ordered], dtype=np.float64)
    minutes = np.floor(seconds / 60.0)
    return {
        "USED": len(ordered),
        "TIMES": np.array([minutes, seconds - 60.0 * minutes]),
        "CONTEXTS": [e.context for e in ordered],
        "LABELS": [e.label for e in ordered],
        "DESCRIPTIONS": [e.description for e in ordered],
        "SUBJECTS": ["" for _ in ordered],
        "ICON_IDS": np.zeros(len(ordered)),
        "GENERIC_FLAGS": np.zeros(len(ordered)),
    }


def build_c3d(take: Take, events: Sequence[C3DEvent] = ()) -> Any:
    """The ezc3d object of ``take`` and ``events`` (see the module docstring)."""
    import ezc3d

    if take.n_frames < 1 or not take.rate_hz > 0:
        raise C3DWriteError("a C3D file needs at least one frame and a frame rate")
    points, rotations, valid = _pose_arrays(take)
    c3d = ezc3d.c3d()
    names = list(take.skeleton.names)
    c3d["parameters"]["POINT"]["RATE"]["value"] = [take.rate_hz]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = names
    c3d["parameters"]["POINT"]["DESCRIPTIONS"]["value"] = ["joint centre"] * len(names)
    c3d.add_parameter("POINT", "UNITS", "mm")
    c3d["data"]["points"] = points
    c3d["data"]["meta_points"] = {
        "residuals": np.where(valid, 0.0, -1.0)[np.newaxis],
        "camera_masks": np.zeros((7, *valid.shape), dtype=bool),
    }
    c3d["data"]["rotations"] = rotations
    c3d.add_parameter("ROTATION", "LABELS", names)
    c3d.add_parameter("ROTATION", "RATE", [take.rate_hz])
    c3d.add_parameter("MANUFACTURER", "COMPANY", "mocapbench")
    c3d.add_parameter("MANUFACTURER", "SOFTWARE", f"mocapbench {SOFTWARE_VERSION}")
    if events:
        for name, value in _event_parameters(events).items():
            c3d.add_parameter("EVENT", name, value)
    return c3d


def write_c3d(path: str | os.PathLike[str], take: Take, events: Sequence[C3DEvent] = ()) -> None:
    """Write ``take`` and ``events`` to ``path`` (whole or not at all: a partial file is
    written beside it and renamed)."""
    target = Path(path)
    if not target.parent.is_dir():
        raise C3DWriteError(f"{target}: cannot write, no directory {target.parent}")
    if not os.access(target.parent, os.W_OK) or (
        target.exists() and not os.access(target, os.W_OK)
    ):
        raise C3DWriteError(f"{target}: cannot write there (permission denied)")
    c3d = build_c3d(take, events)
    partial = target.with_name(f".{target.name}.partial.c3d")
    try:
        c3d.write(str(partial))
        partial.replace(target)
    except (OSError, RuntimeError) as exc:
        partial.unlink(missing_ok=True)
        raise C3DWriteError(f"{target}: cannot write ({exc})") from None
