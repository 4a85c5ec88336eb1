"""Coordinate and anatomy sanity of the first seconds of a stream, before the belt moves.

A pure function of a skeleton and frames (canonical: metres, right-handed, Z up). Each check
is green or red, and a red one says what is wrong and which setting fixes it:

* **up axis** — gravity from the feet to the head must point along +Z;
* **units** — the head joint stands 0.9-2.5 m above the feet (a subject of 1-2.5 m);
* **handedness** and **left/right** — the left foot lies on the subject's left of its
  forward direction (foot to toe), left = up x forward in a right-handed frame. When it does
  not, the orientations tell the two causes apart: a stream whose axes are mirrored is still
  consistent with its own skeleton (each segment's orientation points at its child), while
  swapped labels put the right leg's data under the left leg's name and break that;
* **orientation and position frames consistent** — a segment's orientation applied to its
  child's rest offset points where the child is (positions converted to another axis
  convention but orientations not break this);
* **bone lengths constant** — each bone's measured length varies less than a tolerance.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from mocapbench.motion import Frame, Skeleton
from mocapbench.scoring.joints import GaitJoints, JointsNotFound, find_gait_joints, name_words

FloatArray = NDArray[np.float64]

_AXES = ("+X", "+Y", "+Z", "-X", "-Y", "-Z")


@dataclass(frozen=True)
class SanityLimits:
    """Tolerances of the coordinate checks (``[session]`` of the lab profile may set them)."""

    #: the feet-to-head direction may lean this much from +Z
    max_up_tilt_deg: float = 25.0
    #: the head joint's height above the feet, metres (a subject of about 1-2.5 m)
    min_height_m: float = 0.9
    max_height_m: float = 2.5
    #: a bone is consistent when its orientation points within this of its child (median)
    max_bone_angle_deg: float = 20.0
    #: share of bones that may disagree before the frames count as inconsistent
    max_inconsistent_share: float = 0.1
    #: a bone's length may vary by this share of its median length (5th to 95th percentile)
    bone_length_tolerance: float = 0.05
    #: ... but never less than this, metres (marker noise on short bones)
    bone_length_floor_m: float = 0.02


@dataclass(frozen=True)
class SanityItem:
    key: str
    label: str
    ok: bool | None  # None: could not be judged (the reason is in detail)
    detail: str
    fix: str = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def red_items(items: Sequence[SanityItem]) -> list[SanityItem]:
    return [item for item in items if item.ok is False]


@dataclass(frozen=True)
class _Poses:
    position: FloatArray  # (T, J, 3)
    rotation: list[Rotation]  # per joint, T rotations
    valid: NDArray[np.bool_]  # (T, J)


def _poses(frames: Sequence[Frame]) -> _Poses:
    position = np.stack([f.position for f in frames]).astype(np.float64)
    quats = np.stack([f.orientation for f in frames]).astype(np.float64)
    valid = np.stack([f.valid for f in frames]).astype(bool)
    valid &= np.isfinite(position).all(axis=2) & np.isfinite(quats).all(axis=2)
    norms = np.linalg.norm(quats, axis=2)
    valid &= norms > 1e-6
    quats = np.where(valid[..., None], quats, [0.0, 0.0, 0.0, 1.0])
    return _Poses(position, [Rotation.from_quat(quats[:, j]) for j in range(quats.shape[1])], valid)


def _head_joint(skeleton: Skeleton) -> int | None:
    heads = [j for j, name in enumerate(skeleton.names) if "head" in name_words(name)]
    return min(heads, key=lambda j: len(skeleton.names[j])) if heads else None


def _mean_over_valid(values: FloatArray, valid: NDArray[np.bool_]) -> FloatArray | None:
    if not valid.any():
        return None
    result: FloatArray = values[valid].mean(axis=0)
    return result


def check_coordinates(
    skeleton: Skeleton,
    frames: Sequence[Frame],
    limits: SanityLimits = SanityLimits(),
    *,
    translating_joints: Collection[int] = (),
) -> list[SanityItem]:
    """The coordinate and anatomy checks of ``frames`` (a few seconds of the stream).

    ``translating_joints``: joints whose offset the source animates (BVH position channels
    below the root); their bones are not expected to keep a length."""
    labels = {
        "up_axis": "Up axis",
        "units": "Units",
        "handedness": "Handedness",
        "left_right": "Left and right not swapped",
        "frames_consistent": "Orientations agree with positions",
        "bone_lengths": "Bone lengths constant",
    }
    if len(frames) < 2:
        return [SanityItem(k, v, None, "fewer than 2 frames to judge") for k, v in labels.items()]
    try:
        joints = find_gait_joints(skeleton)
    except JointsNotFound as exc:
        return [SanityItem(k, v, None, f"feet not found: {exc}") for k, v in labels.items()]
    poses = _poses(frames)
    head = _head_joint(skeleton)
    feet = [joints.foot["left"], joints.foot["right"]]
    items: list[SanityItem] = []
    up = _up_vector(poses, head, feet)
    items += _up_and_units(up, limits)
    consistency = _bone_directions(skeleton, poses)
    inconsistent = [j for j, angle in consistency.items() if angle > limits.max_bone_angle_deg]
    consistent = len(inconsistent) <= limits.max_inconsistent_share * max(1, len(consistency))
    side = _left_side_score(skeleton, joints, poses, up)
    items += _handedness_and_sides(skeleton, side, consistent, inconsistent, consistency)
    items.append(_bone_length_item(skeleton, poses, limits, set(translating_joints)))
    return items


def _up_vector(poses: _Poses, head: int | None, feet: list[int]) -> FloatArray | None:
    if head is None:
        return None
    feet_mid = poses.position[:, feet].mean(axis=1)
    ok = poses.valid[:, head] & poses.valid[:, feet].all(axis=1)
    return _mean_over_valid(poses.position[:, head] - feet_mid, ok)


def _axis_name(vector: FloatArray) -> str:
    axis = int(np.argmax(np.abs(vector)))
    return _AXES[axis + (3 if vector[axis] < 0 else 0)]


def _up_and_units(up: FloatArray | None, limits: SanityLimits) -> list[SanityItem]:
    if up is None:
        why = "no head joint found by name (a joint named ...Head...)"
        return [
            SanityItem("up_axis", "Up axis", None, why),
            SanityItem("units", "Units", None, why),
        ]
    height = float(np.linalg.norm(up))
    direction = up / height if height > 0 else up
    tilt = float(np.degrees(np.arccos(np.clip(direction[2], -1.0, 1.0))))
    axis = _axis_name(up)
    if tilt <= limits.max_up_tilt_deg:
        up_item = SanityItem(
            "up_axis", "Up axis", True, f"head above the feet along +Z ({tilt:.0f}°)"
        )
    else:
        up_item = SanityItem(
            "up_axis",
            "Up axis",
            False,
            f"the head is above the feet along {axis} of the stream, not +Z ({tilt:.0f}° off)",
            _up_axis_fix(axis),
        )
    return [up_item, _units_item(height, limits)]


def _up_axis_fix(axis: str) -> str:
    """What to change for a stream that is ``axis``-up (``axis`` like "+Y" or "-X")."""
    if axis == "+Y":  # Motive's default: the one convention a client setting converts
        return (
            "the stream is Y-up: set the source's up axis (NatNet: -o up_axis=y) or the "
            "server's streaming up axis to Z"
        )
    return (
        f"the stream is {axis}-up, which no source setting converts: set the server's "
        "streaming up axis to Z"
    )


def _units_item(height: float, limits: SanityLimits) -> SanityItem:
    detail = f"the head joint stands {height:.3g} units above the feet"
    if limits.min_height_m <= height <= limits.max_height_m:
        return SanityItem("units", "Units", True, f"head joint {height:.2f} m above the feet")
    for unit, factor in (("centimetres", 100.0), ("millimetres", 1000.0)):
        if limits.min_height_m * factor <= height <= limits.max_height_m * factor:
            return SanityItem(
                "units",
                "Units",
                False,
                f"{detail}: the stream is in {unit}, mocapbench reads metres",
                "set the mocap software's streaming units to metres (or the source's units "
                "option where it has one)",
            )
    return SanityItem(
        "units",
        "Units",
        False,
        f"{detail}: no subject of {limits.min_height_m:g}-{limits.max_height_m:g} m",
        "check the units the server streams and that the subject's skeleton is calibrated",
    )


def _bone_directions(skeleton: Skeleton, poses: _Poses) -> dict[int, float]:
    """Per bone (by child joint): the median angle, degrees, between where the parent's
    orientation points the child's rest offset and where the child is."""
    angles: dict[int, float] = {}
    for child, parent in enumerate(skeleton.parents):
        offset = np.array(skeleton.offsets[child], dtype=np.float64)
        if parent < 0 or np.linalg.norm(offset) < 1e-3:
            continue
        ok = poses.valid[:, child] & poses.valid[:, parent]
        if not ok.any():
            continue
        predicted = poses.rotation[parent].apply(offset)[ok]
        observed = (poses.position[:, child] - poses.position[:, parent])[ok]
        cosine = np.einsum("ij,ij->i", predicted, observed) / (
            np.linalg.norm(predicted, axis=1) * np.linalg.norm(observed, axis=1) + 1e-12
        )
        angles[child] = float(np.degrees(np.median(np.arccos(np.clip(cosine, -1.0, 1.0)))))
    return angles


def _forward(
    skeleton: Skeleton, joints: GaitJoints, poses: _Poses, side: str
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Foot-to-toe vectors of one side over time (a toe End Site through the foot's
    orientation), and where they are measured."""
    foot, toe = joints.foot[side], joints.toe[side]
    if joints.toe_is_end[side]:
        vectors = poses.rotation[foot].apply(np.array(skeleton.end_site_offsets[toe]))
        return vectors, poses.valid[:, foot]
    return poses.position[:, toe] - poses.position[:, foot], poses.valid[:, foot] & poses.valid[
        :, toe
    ]


#: feet that travel less than this (metres, horizontally, each) in the frames judged are
#: standing: the subject's forward is then where the toes point
WALKING_TRAVEL_M = 0.5


def _walking_direction(joints: GaitJoints, poses: _Poses, up_unit: FloatArray) -> FloatArray | None:
    """Where the subject walks, from the feet alone: a foot moves forward while it is off
    the floor (on a treadmill as over ground), so its horizontal steps weighted by its height
    above its lowest point add up forward. None while the feet stand (or barely move)."""
    total = np.zeros(3)
    for side in ("left", "right"):
        foot = joints.foot[side]
        ok = poses.valid[1:, foot] & poses.valid[:-1, foot]
        if not ok.any():
            return None
        position = poses.position[:, foot]
        step = np.diff(position, axis=0)
        step = step - np.outer(step @ up_unit, up_unit)
        if float(np.linalg.norm(step[ok], axis=1).sum()) < WALKING_TRAVEL_M:
            return None
        height = position @ up_unit
        lift = np.maximum(0.0, 0.5 * (height[1:] + height[:-1]) - float(height[1:][ok].min()))
        total += (step[ok] * lift[ok, None]).sum(axis=0)
    norm = float(np.linalg.norm(total))
    return None if norm < 1e-9 else total / norm


def _left_side_score(
    skeleton: Skeleton, joints: GaitJoints, poses: _Poses, up: FloatArray | None
) -> tuple[float, str] | None:
    """> 0: the left foot lies on the subject's left (up x forward); < 0: on its right; with
    what "forward" was (the walking direction, or where the toes point while standing)."""
    if up is None:
        return None
    up_unit = up / (np.linalg.norm(up) + 1e-12)
    walking = _walking_direction(joints, poses, up_unit)
    if walking is not None:
        score = _left_of(joints, poses, up_unit, walking)
        return None if score is None else (score, "the subject's walking direction")
    forwards = [_forward(skeleton, joints, poses, side) for side in ("left", "right")]
    both = forwards[0][1] & forwards[1][1]
    forward = _mean_over_valid(forwards[0][0] + forwards[1][0], both)
    if forward is None:
        return None
    score = _left_of(joints, poses, up_unit, forward)
    return None if score is None else (score, "where the subject's toes point (standing)")


def _left_of(
    joints: GaitJoints, poses: _Poses, up_unit: FloatArray, forward: FloatArray
) -> float | None:
    forward = forward - up_unit * float(forward @ up_unit)
    if np.linalg.norm(forward) < 1e-6:
        return None
    left_dir = np.cross(up_unit, forward / np.linalg.norm(forward))
    left, right = joints.foot["left"], joints.foot["right"]
    ok = poses.valid[:, left] & poses.valid[:, right]
    apart = _mean_over_valid(poses.position[:, left] - poses.position[:, right], ok)
    return None if apart is None else float(apart @ left_dir)


def _handedness_and_sides(
    skeleton: Skeleton,
    side: tuple[float, str] | None,
    consistent: bool,
    inconsistent: list[int],
    angles: dict[int, float],
) -> list[SanityItem]:
    worst = ", ".join(f"{skeleton.names[j]} {angles[j]:.0f}°" for j in inconsistent[:4])
    side_score, forward = side if side is not None else (None, "")
    consistent_item = SanityItem(
        "frames_consistent",
        "Orientations agree with positions",
        True,
        f"{len(angles) - len(inconsistent)} of {len(angles)} segments point at their child",
    )
    if side_score is None:
        unknown = "no forward direction (toes) or up direction (head) found"
        return [
            SanityItem("handedness", "Handedness", None, unknown),
            SanityItem("left_right", "Left and right not swapped", None, unknown),
            consistent_item,
        ]
    sides_ok = side_score > 0
    handed_ok = SanityItem("handedness", "Handedness", True, "right-handed axes")
    labels_ok = SanityItem(
        "left_right",
        "Left and right not swapped",
        True,
        f"the left foot is on the left of {forward}",
    )
    if sides_ok and consistent:
        return [handed_ok, labels_ok, consistent_item]
    if sides_ok:
        return [
            handed_ok,
            labels_ok,
            SanityItem(
                "frames_consistent",
                "Orientations agree with positions",
                False,
                f"segments do not point at their child ({worst}): positions and orientations "
                "are in different axis conventions",
                "convert orientations with the same axis change as positions (the source's "
                "up_axis, or the server's export axes)",
            ),
        ]
    if consistent:
        return [
            SanityItem(
                "handedness",
                "Handedness",
                False,
                f"the left foot lies to the right of {forward} while every "
                "segment agrees with its skeleton: the stream's axes are left-handed (mirrored)",
                "fix the axis convention of the stream (one axis is flipped: the server's "
                "export axes, or the source's axis option)",
            ),
            labels_ok,
            consistent_item,
        ]
    return [
        handed_ok,
        SanityItem(
            "left_right",
            "Left and right not swapped",
            False,
            f"the left foot's data lies to the right of {forward} and the segments "
            f"do not match the skeleton ({worst}): left and right labels are swapped",
            "fix the labelling in the mocap software (re-label the markers or re-calibrate the "
            "skeleton) so left data streams as left",
        ),
        SanityItem(
            "frames_consistent",
            "Orientations agree with positions",
            True,
            "the disagreement is explained by the swapped labels",
        ),
    ]


def _bone_length_item(
    skeleton: Skeleton, poses: _Poses, limits: SanityLimits, translating: set[int]
) -> SanityItem:
    label = "Bone lengths constant"
    worst: tuple[float, int, float] | None = None
    for child, parent in enumerate(skeleton.parents):
        if parent < 0 or child in translating:
            continue
        ok = poses.valid[:, child] & poses.valid[:, parent]
        if ok.sum() < 2:
            continue
        lengths = np.linalg.norm(poses.position[ok, child] - poses.position[ok, parent], axis=1)
        low, median, high = np.percentile(lengths, [5, 50, 95])
        spread = float(high - low)
        allowed = max(limits.bone_length_tolerance * float(median), limits.bone_length_floor_m)
        if spread > allowed and (worst is None or spread / allowed > worst[0]):
            worst = (spread / allowed, child, spread)
    if worst is None:
        return SanityItem(
            "bone_lengths", label, True, f"every bone within {limits.bone_length_tolerance:.0%}"
        )
    _, child, spread = worst
    bone = f"{skeleton.names[skeleton.parents[child]]} -> {skeleton.names[child]}"
    return SanityItem(
        "bone_lengths",
        label,
        False,
        f"bone {bone} changes length by {spread:.3g} m over the frames",
        "re-calibrate the subject's skeleton (a marker slipped or was swapped) before recording",
    )
