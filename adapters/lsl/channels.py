"""The MoCap channel layout of an LSL stream, both ways: a skeleton's frames as samples, and the
channel metadata of a MoCap stream (ours or another program's) as joints. Pure: no pylsl.

The layout follows the XDF "MoCap Meta Data" convention (sccn/xdf wiki): every channel has a
``label``, the ``object`` (here: the joint) it belongs to, a ``type`` from ``PositionX/Y/Z``
(unit ``meters``), ``OrientationA/B/C/D`` (a quaternion, A the scalar part) and ``Confidence``
(``normalized``: 1 tracked, 0 occluded), and a ``unit``. Per joint we send, in this order, X, Y,
Z, A, B, C, D, Confidence; an occluded joint's values are NaN. Channel 0 is the source frame
number (type ``FrameNumber``, a mocapbench extension, so dropped frames stay visible), and the
description carries the joint hierarchy (``desc/skeleton/segment``: name, parent, offset in
metres) so a reader can rebuild the skeleton; both are ignored by programs that do not know
them. Positions are in the canonical frame (metres, right-handed, Z up; ``desc/setup/up``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mocapbench.motion import Frame, MocapbenchError, Skeleton

FRAME_NUMBER = "FrameNumber"
POSITION = ("PositionX", "PositionY", "PositionZ")
#: quaternion channels in the convention's order (A scalar), and where each goes in our
#: scalar-last (x, y, z, w)
ORIENTATION = ("OrientationA", "OrientationB", "OrientationC", "OrientationD")
ORIENTATION_TO_XYZW = {"OrientationB": 0, "OrientationC": 1, "OrientationD": 2, "OrientationA": 3}
CONFIDENCE = "Confidence"
PER_JOINT = 8
#: position units a MoCap stream may declare, as metres
METRES_PER_UNIT = {
    "meters": 1.0,
    "metres": 1.0,
    "m": 1.0,
    "centimeters": 0.01,
    "centimetres": 0.01,
    "cm": 0.01,
    "millimeters": 0.001,
    "millimetres": 0.001,
    "mm": 0.001,
}


class ChannelLayoutError(MocapbenchError):
    """MoCap channel metadata that does not describe joint positions and orientations."""


@dataclass(frozen=True)
class Channel:
    label: str
    object: str
    type: str
    unit: str


def mocap_channels(skeleton: Skeleton) -> list[Channel]:
    """The channels of a stream of ``skeleton``'s frames, frame number first."""
    channels = [Channel("Frame", "", FRAME_NUMBER, "count")]
    for name in skeleton.names:
        channels += [Channel(f"{name}_{k[-1]}", name, k, "meters") for k in POSITION]
        channels += [Channel(f"{name}_Q{k[-1]}", name, k, "normalized") for k in ORIENTATION]
        channels.append(Channel(f"{name}_Confidence", name, CONFIDENCE, "normalized"))
    return channels


def frame_sample(frame: Frame) -> NDArray[np.float64]:
    """One frame as one sample of the :func:`mocap_channels` layout."""
    n_joints = len(frame.valid)
    values = np.empty((n_joints, PER_JOINT))
    values[:, 0:3] = frame.position
    values[:, 3] = frame.orientation[:, 3]  # A: the scalar part
    values[:, 4:7] = frame.orientation[:, 0:3]
    values[:, 7] = frame.valid
    values[~frame.valid, 0:7] = np.nan
    return np.concatenate(([float(frame.frame_number)], values.ravel()))


@dataclass(frozen=True)
class JointColumns:
    """Where one joint's values are in a sample: position x, y, z; quaternion x, y, z, w
    (None without orientation channels); confidence (None without one)."""

    name: str
    position: tuple[int, int, int]
    orientation: tuple[int, int, int, int] | None
    confidence: int | None
    metres_per_unit: float


@dataclass(frozen=True)
class MocapLayout:
    frame_number: int | None
    joints: tuple[JointColumns, ...]


def read_layout(channels: Sequence[Mapping[str, str]]) -> MocapLayout:
    """The joints a MoCap stream's channel metadata describes (dicts with ``label``, ``type``,
    ``unit`` and ``object`` or ``marker``), in the order they first appear."""
    frame_number: int | None = None
    found: dict[str, dict[str, tuple[int, str]]] = {}
    for index, channel in enumerate(channels):
        kind = str(channel.get("type", "")).strip()
        if kind == FRAME_NUMBER:
            frame_number = index
            continue
        owner = str(channel.get("object") or channel.get("marker") or "").strip()
        if kind in POSITION + ORIENTATION + (CONFIDENCE,):
            if not owner:
                raise ChannelLayoutError(
                    f"channel {index} ({channel.get('label')!r}): a {kind} channel without "
                    "an object or marker it belongs to"
                )
            found.setdefault(owner, {})[kind] = (index, str(channel.get("unit", "")).strip())
    if not found:
        raise ChannelLayoutError(
            "no PositionX/Y/Z channels in the stream's metadata (desc/channels/channel/type, "
            "the XDF MoCap convention)"
        )
    return MocapLayout(frame_number, tuple(_joint(name, kinds) for name, kinds in found.items()))


def _joint(name: str, kinds: dict[str, tuple[int, str]]) -> JointColumns:
    missing = [k for k in POSITION if k not in kinds]
    if missing:
        raise ChannelLayoutError(f"{name}: no {', '.join(missing)} channel")
    units = {kinds[k][1].lower() for k in POSITION}
    if len(units) != 1 or next(iter(units)) not in METRES_PER_UNIT:
        raise ChannelLayoutError(
            f"{name}: position unit {', '.join(sorted(units)) or 'missing'}; expected one of "
            f"{', '.join(sorted(set(METRES_PER_UNIT)))}"
        )
    present = [k for k in ORIENTATION if k in kinds]
    if present and len(present) != 4:
        raise ChannelLayoutError(f"{name}: a quaternion needs all of {', '.join(ORIENTATION)}")
    orientation = None
    if present:
        xyzw = sorted(ORIENTATION, key=ORIENTATION_TO_XYZW.__getitem__)
        orientation = tuple(kinds[k][0] for k in xyzw)
    position = tuple(kinds[k][0] for k in POSITION)
    confidence = kinds[CONFIDENCE][0] if CONFIDENCE in kinds else None
    return JointColumns(
        name,
        position,  # type: ignore[arg-type]
        orientation,  # type: ignore[arg-type]
        confidence,
        METRES_PER_UNIT[next(iter(units))],
    )


@dataclass(frozen=True)
class Poses:
    """A stream's samples as arrays: frame numbers (None: the stream has none), positions
    (T, J, 3) in metres, orientations (T, J, 4) scalar-last, validity (T, J)."""

    frame: NDArray[np.int64] | None
    position: NDArray[np.float64]
    orientation: NDArray[np.float64]
    valid: NDArray[np.bool_]


def sample_poses(layout: MocapLayout, samples: NDArray[np.float64]) -> Poses:
    """Samples ``(T, channels)`` as poses; a joint without orientation channels is refused
    (the scorer needs joint rotations), NaN or zero confidence is an occlusion."""
    without = [j.name for j in layout.joints if j.orientation is None]
    if without:
        raise ChannelLayoutError(
            f"no orientation channels for {', '.join(without[:6])}: mocapbench scores joint "
            "rotations, and a stream of positions only has none"
        )
    position = np.stack(
        [samples[:, list(j.position)] * j.metres_per_unit for j in layout.joints], 1
    )
    orientation = np.stack([samples[:, list(j.orientation or ())] for j in layout.joints], 1)
    valid = np.asarray(np.isfinite(position).all(axis=-1), dtype=bool)
    valid &= np.isfinite(orientation).all(axis=-1)
    for k, joint in enumerate(layout.joints):
        if joint.confidence is not None:
            valid[:, k] &= samples[:, joint.confidence] > 0
    frame = None
    if layout.frame_number is not None:
        frame = np.rint(samples[:, layout.frame_number]).astype(np.int64)
    return Poses(frame, position, orientation, valid)
