"""Spatial alignment of steps: canonical heading, start at the origin, one rigid vertical-axis
rotation plus floor translation per step, and quaternion hemisphere (sign) alignment.

What a step holds (``StepData``): the global positions of the scored joints and, per frame,
the pelvis's global rotation followed by the local rotations of the other scored joints. The
scored joints are all joints except the pelvis's ancestors (a ``joint_Root`` at the origin
above ``Hips`` carries nothing about the subject); for the usual skeleton whose root is the
pelvis that is every joint, and the rotations are the paper's "native skeleton" quaternions.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from mocapbench.motion import Take
from mocapbench.motion.rotations import make_continuous, quat_apply, quat_multiply

from .gait import Side, StepCut

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class StepData:
    """The arrays of one step in the aligned frame (metres; quaternions scalar-last)."""

    side: Side
    positions: FloatArray  # (n, J', 3) global positions of the scored joints
    rotations: FloatArray  # (n, J', 4) pelvis global, then local rotations
    time: FloatArray  # (n,) seconds from the step's start
    rate_hz: float
    swing_foot: int  # index among the scored joints of the foot that swings in this step
    belt_speed_kmh: float | None
    source: str  # "<take>:<start>-<stop>"

    @property
    def n_frames(self) -> int:
        return len(self.time)


def scored_joints(take: Take, pelvis: int) -> list[int]:
    """Joint indices that enter the measures, pelvis first: all but the pelvis's ancestors."""
    ancestors = set(take.skeleton.chain(pelvis))
    return [pelvis] + [j for j in range(take.skeleton.n_joints) if j not in ancestors]


def heading_quaternion(angle: float) -> FloatArray:
    """Rotation by ``angle`` radians about the vertical (Z) axis."""
    return np.array([0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)])


def floor_height(positions: FloatArray, cut: StepCut) -> float:
    """The take's floor level: the median over frames of the lowest foot or toe joint (one
    foot stands on the floor most of the time), so a take's height offset does not count."""
    feet = [cut.joints.foot[s] for s in ("left", "right")]
    feet += [cut.joints.toe[s] for s in ("left", "right") if not cut.joints.toe_is_end[s]]
    return float(np.nanmedian(np.nanmin(positions[:, feet, 2], axis=1)))


def extract_steps(take: Take, cut: StepCut, label: str) -> list[StepData]:
    """The cut steps of ``take`` turned so that walking is +X, each starting at the origin."""
    positions, orientations = take.global_poses()
    joints = scored_joints(take, cut.joints.pelvis)
    pelvis = cut.joints.pelvis
    # rotations: pelvis global, then the others' local rotations (the pelvis's is skipped)
    rotation_source = take.rotation.copy()
    rotation_source[:, pelvis] = orientations[:, pelvis]
    turn = heading_quaternion(-float(np.arctan2(cut.progression_axis[1], cut.progression_axis[0])))
    floor = floor_height(positions, cut)
    steps = []
    for step in cut.steps:
        frames = slice(step.start, step.stop + 1)
        pos = quat_apply(turn, positions[frames][:, joints])
        rot = rotation_source[frames][:, joints].copy()
        rot[:, 0] = quat_multiply(turn, rot[:, 0])
        start = pos[0, 0].copy()
        start[2] = floor  # to the origin of the floor; heights above the floor are kept
        swing = cut.joints.foot["left" if step.side == "right" else "right"]
        steps.append(
            StepData(
                side=step.side,
                positions=pos - start,
                rotations=rot,
                time=take.time[frames] - take.time[step.start],
                rate_hz=take.rate_hz,
                swing_foot=joints.index(swing),
                belt_speed_kmh=step.belt_speed_kmh,
                source=f"{label}:{step.start}-{step.stop}",
            )
        )
    return steps


# -- rigid alignment in the floor plane ---------------------------------------------------------


def rigid_floor_alignment(
    source: FloatArray, target: FloatArray, weights: FloatArray | None = None
) -> tuple[float, FloatArray]:
    """The rotation about Z (angle) and floor translation (2,) that move ``source`` points
    onto ``target`` points (both (N, 3), corresponding) with least squares.

    Closed form (Kovar, Gleicher & Pighin 2002, written with atan2 so every angle in (-pi, pi]
    is found, not only |angle| < pi/2): centre both clouds, then
    angle = atan2(sum(x' y - y' x), sum(x' x + y' y)) over source (x', y') and target (x, y).
    """
    w = np.ones(len(source)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    src, dst = source[:, :2], target[:, :2]
    src_mean, dst_mean = w @ src, w @ dst
    s, d = src - src_mean, dst - dst_mean
    angle = float(
        np.arctan2(
            w @ (s[:, 0] * d[:, 1] - s[:, 1] * d[:, 0]), w @ (s[:, 0] * d[:, 0] + s[:, 1] * d[:, 1])
        )
    )
    c, sn = np.cos(angle), np.sin(angle)
    rotated_mean = np.array(
        [c * src_mean[0] - sn * src_mean[1], sn * src_mean[0] + c * src_mean[1]]
    )
    return angle, dst_mean - rotated_mean


def apply_floor_transform(step: StepData, angle: float, shift: FloatArray) -> StepData:
    """``step`` rotated by ``angle`` about Z and shifted by ``shift`` in the floor plane."""
    turn = heading_quaternion(angle)
    positions = quat_apply(turn, step.positions)
    positions[..., :2] += shift
    rotations = step.rotations.copy()
    rotations[:, 0] = quat_multiply(turn, rotations[:, 0])
    return replace(step, positions=positions, rotations=rotations)


# -- quaternion hemispheres ---------------------------------------------------------------------


def mean_quaternion(quats: FloatArray) -> FloatArray:
    """Sign-invariant mean rotation: principal eigenvector of sum(q q^T) (Markley et al. 2007)."""
    matrix = quats.T @ quats
    _, vectors = np.linalg.eigh(matrix)
    return np.asarray(vectors[:, -1], dtype=np.float64)


def align_quaternion_signs(steps: list[StepData], iterations: int = 3) -> list[StepData]:
    """Put every joint's quaternions of every step in one hemisphere.

    Within a step each joint's sequence is made continuous (no sign jump between frames); then
    each step's sequence is flipped as a whole when it lies on the far side of the joint's
    mean over all steps, which is recomputed and re-applied ``iterations`` times.
    """
    rots = [make_continuous(s.rotations) for s in steps]
    n_joints = rots[0].shape[1]
    for joint in range(n_joints):
        for _ in range(iterations):
            mean = mean_quaternion(np.vstack([r[:, joint] for r in rots]))
            flipped = False
            for r in rots:
                if float(np.sum(r[:, joint] @ mean)) < 0:
                    r[:, joint] *= -1.0
                    flipped = True
            if not flipped:
                break
    return [replace(s, rotations=r) for s, r in zip(steps, rots, strict=True)]


__all__ = [
    "StepData",
    "align_quaternion_signs",
    "apply_floor_transform",
    "extract_steps",
    "heading_quaternion",
    "mean_quaternion",
    "rigid_floor_alignment",
    "scored_joints",
]
