"""The static half of Table 1: spatial jitter and creep of a subject standing still.

Pure numpy/scipy on the global joint poses of the frames of a static phase (the subject on
the stopped belt before the first stage). docs/timing.md ("Static phase") gives the choices.

A standing subject sways (a slow inverted pendulum, mostly below 1 Hz), so the spread about
the mean pose is sway plus measurement noise. They are told apart by smoothness: sway moves
a joint little from one frame to the next, noise is new in every frame. For white noise of
RMS sigma per axis, the second difference ``x[t+1] - 2 x[t] + x[t-1]`` has RMS sqrt(6) sigma,
while sway at f Hz enters it scaled by (2 pi f / rate)^2 (at 0.5 Hz and 100 Hz: 1e-3), so
``noise = RMS(second differences) / sqrt(6)``; ``sway = sqrt(total^2 - noise^2)``. Noise that
is itself smooth (a vendor's filter, correlated noise) is counted as sway by this: the noise
figure is then a lower bound, and the table says which assumption it rests on.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: a subject any of whose joints moves faster than this (mean speed over the phase) is not
#: standing still (treadmill walking in place moves the feet, not the root)
STILL_SPEED_MPS = 0.05
MIN_FRAMES = 30
BLOCK_S = 0.2  # at 100 Hz, means of 20 frames: noise of 3 mm moves them ~0.7 mm


@dataclass(frozen=True)
class JointStatic:
    """One joint over the static phase (positions in mm, angles in degrees)."""

    name: str
    frames: int
    total_mm: float  # RMS 3-D distance from the mean position (noise + sway + creep)
    noise_mm: float  # RMS 3-D, from second differences (white-noise assumption)
    sway_mm: float  # sqrt(total^2 - noise^2)
    creep_mm_per_min: float  # speed of the least-squares line through the positions
    creep_se_mm_per_min: float  # its standard error, white residuals assumed
    total_deg: float  # RMS angle from the mean orientation
    noise_deg: float


@dataclass(frozen=True)
class StaticTable:
    frames: int
    duration_s: float
    still: bool
    fastest_joint: str  # the joint that moved most over the phase
    fastest_joint_speed_mps: float  # its mean speed (path through 0.2 s means / time)
    joints: list[JointStatic]
    median_noise_mm: float
    median_noise_deg: float
    median_sway_mm: float
    median_creep_mm_per_min: float
    note: str

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _mean_speed(t: FloatArray, root: FloatArray) -> float:
    """Mean speed of a joint, from the path through its means over short blocks (so that
    noise, which the means average out, does not count as motion)."""
    ok = np.isfinite(root).all(axis=1)
    if ok.sum() < 2:
        return 0.0
    t, root = t[ok], root[ok]
    blocks = np.floor((t - t[0]) / BLOCK_S).astype(np.int64)
    keys = np.unique(blocks)
    means = np.array([root[blocks == b].mean(axis=0) for b in keys])
    times = np.array([t[blocks == b].mean() for b in keys])
    span = float(times[-1] - times[0]) if len(times) > 1 else 0.0
    if span <= 0:
        return 0.0
    return float(np.linalg.norm(np.diff(means, axis=0), axis=1).sum() / span)


def static_table(
    names: list[str],
    time_s: FloatArray,
    position: FloatArray,
    orientation: FloatArray,
    valid: BoolArray,
) -> StaticTable:
    """Spatial jitter and creep per joint over frames ``time_s`` (T,), ``position``
    (T, J, 3) metres, ``orientation`` (T, J, 4) scalar-last, ``valid`` (T, J).

    The noise estimate needs consecutive frames: a joint's occluded frames are left out of
    its mean and spread, and second differences across a gap are not taken."""
    t = np.asarray(time_s, dtype=np.float64)
    if len(t) < MIN_FRAMES:
        raise ValueError(f"{len(t)} frames: too few for a static phase ({MIN_FRAMES} or more)")
    duration = float(t[-1] - t[0])
    if duration <= 0:
        raise ValueError("the static phase has no duration")
    speeds = [
        _mean_speed(t, np.asarray(position[:, j, :], dtype=np.float64)) for j in range(len(names))
    ]
    fastest = int(np.argmax(speeds))
    top_speed = float(speeds[fastest])
    joints = []
    for j, name in enumerate(names):
        ok = np.asarray(valid[:, j], dtype=bool) & np.isfinite(position[:, j]).all(axis=1)
        if ok.sum() < MIN_FRAMES:
            continue
        p = position[ok, j] * 1e3
        tj = t[ok]
        centred = p - p.mean(axis=0)
        total = float(np.sqrt(np.mean(np.sum(centred**2, axis=1))))
        run = np.flatnonzero(ok)
        consecutive = np.diff(run) == 1
        both = consecutive[1:] & consecutive[:-1]  # a frame with both neighbours present
        second = (p[2:] - 2 * p[1:-1] + p[:-2])[both]
        noise = float(np.sqrt(np.mean(np.sum(second**2, axis=1)) / 6.0)) if len(second) else 0.0
        slope, intercept = np.polyfit(tj - tj[0], p, 1)  # mm/s per axis
        creep = float(np.linalg.norm(slope) * 60.0)
        # its standard error from white residuals (sway makes them correlated: then larger)
        residual = p - (intercept + np.outer(tj - tj[0], slope))
        spread = np.sqrt(np.sum((tj - tj.mean()) ** 2))
        creep_se = float(
            60.0 * np.sqrt(np.sum(np.sum(residual**2, axis=0) / (len(tj) - 2))) / spread
        )
        rotation = Rotation.from_quat(orientation[ok, j])
        relative = (rotation.mean().inv() * rotation).as_rotvec()
        total_deg = float(np.degrees(np.sqrt(np.mean(np.sum(relative**2, axis=1)))))
        rsecond = (relative[2:] - 2 * relative[1:-1] + relative[:-2])[both]
        noise_deg = (
            float(np.degrees(np.sqrt(np.mean(np.sum(rsecond**2, axis=1)) / 6.0)))
            if len(rsecond)
            else 0.0
        )
        joints.append(
            JointStatic(
                name=name,
                frames=int(ok.sum()),
                total_mm=total,
                noise_mm=noise,
                sway_mm=float(np.sqrt(max(total**2 - noise**2, 0.0))),
                creep_mm_per_min=creep,
                creep_se_mm_per_min=creep_se,
                total_deg=total_deg,
                noise_deg=noise_deg,
            )
        )
    if not joints:
        raise ValueError("no joint was tracked through enough of the static phase")
    still = top_speed <= STILL_SPEED_MPS
    note = (
        "noise from second differences (white noise assumed; smooth noise counts as sway); "
        "creep over a short phase includes the slowest sway"
    )
    if not still:
        note = (
            f"not standing still: {names[fastest]} moved {top_speed * 100:.1f} cm/s on average "
            f"(still: <= {STILL_SPEED_MPS * 100:.0f} cm/s); these numbers describe motion, "
            "not the system's spatial jitter. " + note
        )
    return StaticTable(
        frames=len(t),
        duration_s=duration,
        still=still,
        fastest_joint=names[fastest],
        fastest_joint_speed_mps=top_speed,
        joints=joints,
        median_noise_mm=float(np.median([j.noise_mm for j in joints])),
        median_noise_deg=float(np.median([j.noise_deg for j in joints])),
        median_sway_mm=float(np.median([j.sway_mm for j in joints])),
        median_creep_mm_per_min=float(np.median([j.creep_mm_per_min for j in joints])),
        note=note,
    )
