"""CapturyLive's values <-> the canonical frame (metres, Z up, scalar-last quaternions).

CapturyLive's world is Y up (the floor is x-z: ``snapActor(x, z, heading)``) in millimetres.
The canonical frame is reached by +90 degrees about X (``motion.rotations.Y_UP_TO_Z_UP``), a
proper rotation that keeps handedness: a point ``(x, y, z)`` becomes ``(x, -z, y)``.

A pose gives, per joint, the global translation and the global rotation as Euler angles
``(rx, ry, rz)`` in degrees with matrix ``Rz(rz) @ Ry(ry) @ Rx(rx)`` — RemoteCaptury's
``transformationMatrix`` — which is scipy's extrinsic ``"xyz"``. A rotation ``R`` in Captury's
axes is ``C R C^T`` in the canonical frame (``C`` the axis change).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from mocapbench.motion import Frame, Skeleton
from mocapbench.motion.rotations import Y_UP_TO_Z_UP_QUAT

from .codec import Actor, Joint, Pose

if TYPE_CHECKING:
    from scipy.spatial.transform import Rotation

FloatArray = NDArray[np.float64]

MM = 1e-3
EULER_ORDER = "xyz"  # extrinsic x, then y, then z: matrix Rz @ Ry @ Rx
_POINT_ORDER, _POINT_SIGN = np.array([0, 2, 1]), np.array([1.0, -1.0, 1.0])
_BACK_ORDER, _BACK_SIGN = np.array([0, 2, 1]), np.array([1.0, 1.0, -1.0])


def _axis_change() -> Rotation:
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(Y_UP_TO_Z_UP_QUAT)


def points_to_canonical(points_mm: NDArray[np.floating]) -> FloatArray:
    """Captury millimetres, Y up -> metres, Z up."""
    return np.asarray(points_mm, dtype=np.float64)[..., _POINT_ORDER] * (_POINT_SIGN * MM)


def points_from_canonical(points_m: NDArray[np.floating]) -> FloatArray:
    """Metres, Z up -> Captury millimetres, Y up."""
    return np.asarray(points_m, dtype=np.float64)[..., _BACK_ORDER] * (_BACK_SIGN / MM)


def euler_to_canonical_quat(euler_deg: NDArray[np.floating]) -> FloatArray:
    """Captury Euler angles (J, 3) in degrees -> canonical quaternions (J, 4), scalar last.

    Runs on every pose, so in closed form (the product ``qz * qy * qx`` written out; a scipy
    Rotation costs ~100 µs for 29 joints, this ~15 µs; the tests hold it to scipy and to
    RemoteCaptury's matrix). Conjugating by the axis change then moves the vector part like a
    point: ``(qx, qy, qz, qw) -> (qx, -qz, qy, qw)``.
    """
    half = np.radians(np.asarray(euler_deg, dtype=np.float64)) * 0.5
    cos, sin = np.cos(half), np.sin(half)
    cx, cy, cz = cos[..., 0], cos[..., 1], cos[..., 2]
    sx, sy, sz = sin[..., 0], sin[..., 1], sin[..., 2]
    out = np.empty((*half.shape[:-1], 4))
    out[..., 0] = sx * cy * cz - cx * sy * sz
    out[..., 2] = cx * sy * cz + sx * cy * sz  # captury y -> canonical z
    out[..., 1] = -(cx * cy * sz - sx * sy * cz)  # captury z -> canonical -y
    out[..., 3] = cx * cy * cz + sx * sy * sz
    return out


def canonical_quat_to_euler(quat: NDArray[np.floating]) -> FloatArray:
    """Canonical quaternions (J, 4) -> Captury Euler angles (J, 3) in degrees."""
    from scipy.spatial.transform import Rotation

    change = _axis_change()
    captury = change.inv() * Rotation.from_quat(np.asarray(quat, dtype=np.float64)) * change
    return np.asarray(captury.as_euler(EULER_ORDER, degrees=True), dtype=np.float64)


def skeleton_from_actor(actor: Actor) -> Skeleton:
    """The actor's joint tree with rest offsets in metres, Z up."""
    offsets = points_to_canonical(np.array([j.offset for j in actor.joints]).reshape(-1, 3))
    return Skeleton(
        names=tuple(j.name for j in actor.joints),
        parents=tuple(j.parent for j in actor.joints),
        offsets=offsets,
    )


def actor_from_skeleton(skeleton: Skeleton, actor_id: int, name: str, version: int = 3) -> Actor:
    """The actor packet CapturyLive would send for ``skeleton`` (rest orientations identity)."""
    offsets = points_from_canonical(skeleton.offsets)
    joints = tuple(
        Joint(n, p, (float(o[0]), float(o[1]), float(o[2])))
        for n, p, o in zip(skeleton.names, skeleton.parents, offsets, strict=True)
    )
    return Actor(actor_id, name, joints, len(joints), version)


def pose_values(frame: Frame) -> tuple[float, ...]:
    """A Frame's global poses as a pose packet's values (6 per joint, mm and degrees)."""
    table = np.empty((len(frame.position), 6))
    table[:, :3] = points_from_canonical(frame.position)
    table[:, 3:] = canonical_quat_to_euler(frame.orientation)
    return tuple(table.ravel().tolist())


def pose_to_frame(pose: Pose, n_joints: int, frame_number: int, host_time_ns: int) -> Frame:
    """The Frame of a pose packet; ``source_time`` is its timestamp in seconds."""
    table = np.asarray(pose.values[: 6 * n_joints], dtype=np.float64).reshape(n_joints, 6)
    return Frame(
        frame_number=frame_number,
        source_time=pose.timestamp_us * 1e-6,
        host_time_ns=host_time_ns,
        position=points_to_canonical(table[:, :3]),
        orientation=euler_to_canonical_quat(table[:, 3:]),
        # markerless: CapturyLive fits the whole body every frame, so no joint is occluded
        valid=np.ones(n_joints, dtype=bool),
    )
