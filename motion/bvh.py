"""BVH (Biovision hierarchy) reading and writing, converted to and from the canonical frame.

Reading follows the common interpretation (and bvhio's): a joint's translation starts at its
OFFSET and its position channels, where present, overwrite the matching components; rotation
channels compose intrinsically in the order they are listed (``Zrotation Xrotation Yrotation``
means ``R = Rz * Rx * Ry``). Any channel order and any subset of the six channels is accepted
on any joint.

Units and up axis are converted on the way in (``units``/``up`` arguments; ``auto`` guesses,
see :func:`guess_units` and :func:`guess_up`) and back on the way out.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from .errors import MocapbenchError
from .kinematics import forward_kinematics
from .rotations import (
    Y_UP_TO_Z_UP_MATRIX,
    Y_UP_TO_Z_UP_QUAT,
    conjugate_by,
    euler_to_quat,
    quat_conjugate,
    rotations,
)
from .skeleton import Skeleton
from .take import Take, TakeMeta

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
Units = Literal["auto", "m", "cm", "mm"]
UpAxis = Literal["auto", "y", "z"]

METRES_PER_UNIT = {"m": 1.0, "cm": 0.01, "mm": 0.001}
CHANNEL_NAMES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_CHANNEL_BY_LOWER = {c.lower(): c for c in CHANNEL_NAMES}


class BVHError(MocapbenchError, ValueError):
    """A BVH file that cannot be read; the message names the line and the cause."""

    def __init__(self, message: str, line: int | None = None, path: str | None = None) -> None:
        where = f"{path or '<bvh>'}" + (f":{line}" if line is not None else "")
        super().__init__(f"{where}: {message}")
        self.line = line
        self.path = path


# -- parsed structure ------------------------------------------------------------------------


@dataclass
class _Joint:
    name: str
    parent: int
    offset: tuple[float, float, float]
    channels: list[str] = field(default_factory=list)
    line: int = 0


@dataclass
class _Hierarchy:
    joints: list[_Joint]
    end_sites: list[tuple[int, tuple[float, float, float]]]

    @property
    def n_channels(self) -> int:
        return sum(len(j.channels) for j in self.joints)


class _Tokens:
    """Whitespace tokens of the HIERARCHY section with their line numbers."""

    def __init__(self, lines: list[str], path: str | None) -> None:
        self._items: list[tuple[str, int]] = []
        self.path = path
        self.motion_line = 0
        for number, text in enumerate(lines, start=1):
            stripped = text.strip()
            if stripped.upper() == "MOTION":
                self.motion_line = number
                break
            # braces may stand alone or stick to names ("{" on the joint's line)
            spaced = stripped.replace("{", " { ").replace("}", " } ")
            self._items.extend((token, number) for token in spaced.split())
        self._pos = 0

    def error(self, message: str, line: int | None = None) -> BVHError:
        return BVHError(message, line if line is not None else self.line, self.path)

    @property
    def line(self) -> int:
        if self._pos < len(self._items):
            return self._items[self._pos][1]
        return self._items[-1][1] if self._items else 1

    def peek(self) -> str | None:
        return self._items[self._pos][0] if self._pos < len(self._items) else None

    def take(self, what: str) -> str:
        if self._pos >= len(self._items):
            raise self.error(f"unexpected end of HIERARCHY, expected {what}")
        token = self._items[self._pos][0]
        self._pos += 1
        return token

    def expect(self, literal: str) -> None:
        line = self.line
        token = self.take(repr(literal))
        if token.upper() != literal.upper():
            raise self.error(f"expected {literal!r}, found {token!r}", line)

    def number(self, what: str) -> float:
        line = self.line
        token = self.take(what)
        try:
            value = float(token)
        except ValueError:
            raise self.error(f"{what} must be a number, found {token!r}", line) from None
        if not np.isfinite(value):
            raise self.error(f"{what} must be finite, found {token!r}", line)
        return value

    @property
    def exhausted(self) -> bool:
        return self._pos >= len(self._items)


def _parse_hierarchy(tokens: _Tokens) -> _Hierarchy:
    tokens.expect("HIERARCHY")
    joints: list[_Joint] = []
    end_sites: list[tuple[int, tuple[float, float, float]]] = []
    if (tokens.peek() or "").upper() != "ROOT":
        raise tokens.error(f"expected ROOT, found {tokens.peek()!r}")
    tokens.take("ROOT")
    _parse_joint(tokens, -1, joints, end_sites)
    if not tokens.exhausted:
        token = tokens.peek()
        if (token or "").upper() == "ROOT":
            raise tokens.error("a second ROOT: files with several skeletons are not supported")
        raise tokens.error(f"unexpected {token!r} after the ROOT joint's closing brace")
    if tokens.motion_line == 0:
        raise BVHError("no MOTION section", None, tokens.path)
    return _Hierarchy(joints, end_sites)


def _parse_offset(tokens: _Tokens, owner: str) -> tuple[float, float, float]:
    tokens.expect("OFFSET")
    what = f"OFFSET of {owner}"
    return (tokens.number(what), tokens.number(what), tokens.number(what))


def _parse_joint(
    tokens: _Tokens,
    parent: int,
    joints: list[_Joint],
    end_sites: list[tuple[int, tuple[float, float, float]]],
) -> None:
    line = tokens.line
    name = tokens.take("a joint name")
    if name in {"{", "}"}:
        raise tokens.error("a joint needs a name", line)
    if any(j.name == name for j in joints):
        raise tokens.error(f"duplicate joint name {name!r}", line)
    tokens.expect("{")
    joint = _Joint(name, parent, _parse_offset(tokens, name), line=line)
    index = len(joints)
    joints.append(joint)
    if (tokens.peek() or "").upper() == "CHANNELS":
        joint.channels = _parse_channels(tokens, name)
    while True:
        token = (tokens.peek() or "").upper()
        if token == "JOINT":
            tokens.take("JOINT")
            _parse_joint(tokens, index, joints, end_sites)
        elif token == "END":
            tokens.take("End")
            tokens.expect("Site")
            tokens.expect("{")
            end_sites.append((index, _parse_offset(tokens, f"the End Site of {name}")))
            tokens.expect("}")
        elif token == "}":
            tokens.take("}")
            return
        elif token == "":
            raise tokens.error(f"joint {name!r} is not closed with '}}'")
        else:
            raise tokens.error(f"unexpected {tokens.peek()!r} inside joint {name!r}")


def _parse_channels(tokens: _Tokens, owner: str) -> list[str]:
    tokens.take("CHANNELS")
    line = tokens.line
    count_token = tokens.take("a channel count")
    try:
        count = int(count_token)
    except ValueError:
        raise tokens.error(f"channel count of {owner} must be an integer", line) from None
    if not 0 <= count <= 6:
        raise tokens.error(f"{owner} declares {count} channels; a joint has at most 6", line)
    channels = []
    for _ in range(count):
        line = tokens.line
        token = tokens.take("a channel name")
        canonical = _CHANNEL_BY_LOWER.get(token.lower())
        if canonical is None:
            raise tokens.error(
                f"unknown channel {token!r} on {owner} (known: {', '.join(CHANNEL_NAMES)});"
                " or the CHANNELS count does not match the names",
                line,
            )
        if canonical in channels:
            raise tokens.error(f"channel {canonical} listed twice on {owner}", line)
        channels.append(canonical)
    return channels


# -- MOTION section -------------------------------------------------------------------------


def _header_value(lines: list[str], index: int, label: str, path: str | None) -> str:
    if index >= len(lines):
        raise BVHError(f"missing '{label}:' line after MOTION", index, path)
    text = lines[index].strip()
    key, _, value = text.partition(":")
    if " ".join(key.split()).lower() != label.lower() or not value.strip():
        raise BVHError(f"expected '{label}: <value>', found {text!r}", index + 1, path)
    return value.strip()


def _parse_motion(
    lines: list[str], motion_line: int, n_channels: int, path: str | None
) -> tuple[FloatArray, float]:
    frames_text = _header_value(lines, motion_line, "Frames", path)
    try:
        n_frames = int(frames_text)
    except ValueError:
        raise BVHError(
            f"Frames must be an integer, found {frames_text!r}", motion_line + 1, path
        ) from None
    if n_frames <= 0:
        raise BVHError("the file has zero frames", motion_line + 1, path)
    time_text = _header_value(lines, motion_line + 1, "Frame Time", path)
    try:
        frame_time = float(time_text)
    except ValueError:
        frame_time = float("nan")
    if not np.isfinite(frame_time) or frame_time <= 0:
        raise BVHError(f"Frame Time must be positive, found {time_text!r}", motion_line + 2, path)

    first = motion_line + 2  # index of the first data line
    data_lines = [(i, t) for i, t in enumerate(lines[first:], start=first + 1) if t.strip()]
    if len(data_lines) < n_frames:
        last = data_lines[-1][0] if data_lines else first
        raise BVHError(
            f"truncated MOTION: the header declares {n_frames} frames, the file has "
            f"{len(data_lines)}",
            last,
            path,
        )
    if len(data_lines) > n_frames:
        raise BVHError(
            f"{len(data_lines)} frame lines but the header declares {n_frames}",
            data_lines[n_frames][0],
            path,
        )
    if n_channels == 0:
        return np.zeros((n_frames, 0)), frame_time
    try:
        values = np.loadtxt([t for _, t in data_lines], dtype=np.float64, ndmin=2, comments=None)
    except ValueError:
        values = None
    if values is None or values.shape != (n_frames, n_channels):
        raise _locate_bad_line(data_lines, n_channels, path)
    if not np.isfinite(values).all():
        row = int(np.flatnonzero(~np.isfinite(values).all(axis=1))[0])
        raise BVHError("non-finite value (nan or inf) in MOTION", data_lines[row][0], path)
    return values, frame_time


def _locate_bad_line(
    data_lines: list[tuple[int, str]], n_channels: int, path: str | None
) -> BVHError:
    """The slow path, taken only for a broken file: find and describe the first bad line."""
    for number, text in data_lines:
        tokens = text.split()
        if len(tokens) != n_channels:
            return BVHError(
                f"frame line has {len(tokens)} values, "
                f"the hierarchy declares {n_channels} channels",
                number,
                path,
            )
        for column, token in enumerate(tokens, start=1):
            try:
                float(token)
            except ValueError:
                return BVHError(f"value {column} is not a number: {token!r}", number, path)
    return BVHError("MOTION data could not be read", None, path)


# -- units and axes -------------------------------------------------------------------------


def _placement_joints(hierarchy: _Hierarchy) -> set[int]:
    """Joints whose OFFSET places the body in the room rather than describing it: the root and,
    when the skeleton branches, the single-child chain from the root to the first joint with
    several children (e.g. ``joint_Root -> Hips`` whose OFFSET is the subject's start position)."""
    children: dict[int, list[int]] = {}
    for j, item in enumerate(hierarchy.joints):
        children.setdefault(item.parent, []).append(j)
    chain, last = [0], 0
    while len(children.get(last, [])) == 1:
        last = children[last][0]
        chain.append(last)
    return set(chain) if len(children.get(last, [])) > 1 else {0}


def _rest_positions(hierarchy: _Hierarchy) -> tuple[FloatArray, FloatArray]:
    """Rest-pose joint and end-site positions of the body in file units and axes (no rotation),
    the placement OFFSETs (see :func:`_placement_joints`) left out."""
    joints = hierarchy.joints
    placement = _placement_joints(hierarchy)
    positions = np.zeros((len(joints), 3))
    for j, joint in enumerate(joints):
        base = positions[joint.parent] if joint.parent >= 0 else np.zeros(3)
        positions[j] = base + (0.0 if j in placement else np.asarray(joint.offset))
    ends = np.array(
        [positions[p] + np.asarray(o) for p, o in hierarchy.end_sites], dtype=np.float64
    ).reshape(-1, 3)
    return positions, ends


def guess_units(extent: float) -> str:
    """``auto`` units from the body's largest extent in the rest pose (a human is 1-2.5 m tall).

    Below 10 the file is taken to be in metres, below 500 in centimetres, else millimetres.
    """
    if extent < 10:
        return "m"
    if extent < 500:
        return "cm"
    return "mm"


#: the rest pose decides the up axis only when its limbs clearly stand along Y or Z
_CLEAR_REST_POSE = 2.0


def _rest_pose_up(hierarchy: _Hierarchy) -> str | None:
    """Up axis from the bones of the rest pose, or None when the pose does not say.

    Every bone (OFFSET below the placement joints, End Sites included) adds its length along
    each axis: in a T- or A-pose legs, spine and neck stand vertical and only arms and feet lie
    horizontal. Skeletons whose bones all run along their joints' own X axes (rest rotations
    carried by the motion, as in the fixtures) stand along neither Y nor Z: None.
    """
    placement = _placement_joints(hierarchy)
    bones = [np.asarray(j.offset) for i, j in enumerate(hierarchy.joints) if i not in placement]
    bones += [np.asarray(o) for _, o in hierarchy.end_sites]
    if not bones:
        return None
    span = np.abs(np.array(bones, dtype=np.float64)).sum(axis=0)
    vertical, other = (2, 1) if span[2] > span[1] else (1, 2)
    if span[vertical] < _CLEAR_REST_POSE * span[other] or span[vertical] < 0.5 * span[0]:
        return None
    return "zy"[vertical == 1]


def _motion_up(hierarchy: _Hierarchy, values: FloatArray, frame_time: float) -> str:
    """Up axis from the motion: the body's lowest points (the feet on the floor) lie on a plane.

    Per frame the lowest joint along the true vertical stays at floor height (within foot roll),
    while along a horizontal axis the extreme joint swings and travels. So the axis whose
    per-frame minimum varies least, relative to the body's extent along it, is up.
    """
    sample = values[:: max(1, len(values) // 200)]
    meta = TakeMeta(system="", source="", rate_hz=_rate(frame_time), units="m", up="z")
    take = _to_take(hierarchy, sample, frame_time, 1.0, _axis_change("z"), meta)
    positions, _ = forward_kinematics(
        take.skeleton, take.root_position, take.rotation, take.local_translation
    )
    body = [j for j in range(len(hierarchy.joints)) if j not in _placement_joints(hierarchy)]
    positions = positions[:, body or [0]]
    flatness = {}
    for axis in (1, 2):
        lowest = positions[:, :, axis].min(axis=1)
        extent = float(np.median(np.ptp(positions[:, :, axis], axis=1)))
        spread = float(np.percentile(lowest, 95) - np.percentile(lowest, 5))
        flatness[axis] = spread / extent if extent > 0 else float("inf")
    return "y" if flatness[1] <= flatness[2] else "z"


def guess_up(
    hierarchy: _Hierarchy, values: FloatArray | None = None, frame_time: float = 0.01
) -> str:
    """``auto`` up axis (Y or Z; positive is up), decided by the body, never by placement OFFSETs.

    The rest pose's bones decide where they clearly stand along one axis
    (:func:`_rest_pose_up`); otherwise the motion does (:func:`_motion_up`), and with fewer
    than two frames of motion the larger bone span.
    """
    from_rest = _rest_pose_up(hierarchy)
    if from_rest is not None:
        return from_rest
    if values is not None and len(values) >= 2:
        return _motion_up(hierarchy, values, frame_time)
    positions, ends = _rest_positions(hierarchy)
    span = np.ptp(np.vstack([positions, ends]), axis=0)
    return "z" if span[2] > span[1] else "y"


@dataclass(frozen=True)
class _AxisChange:
    """From a file's axes to the canonical ones (``quat`` None: nothing to change)."""

    quat: FloatArray | None
    matrix: FloatArray

    def inverse(self) -> _AxisChange:
        return _AxisChange(None if self.quat is None else quat_conjugate(self.quat), self.matrix.T)


def _axis_change(up: str) -> _AxisChange:
    return (
        _AxisChange(Y_UP_TO_Z_UP_QUAT, Y_UP_TO_Z_UP_MATRIX)
        if up == "y"
        else _AxisChange(None, np.eye(3))
    )


# -- reading --------------------------------------------------------------------------------


def read_bvh(
    path: str | os.PathLike[str],
    *,
    units: Units = "auto",
    up: UpAxis = "auto",
    system: str = "unknown",
) -> Take:
    """Read a BVH file into a Take in the canonical frame (metres, Z up, right-handed)."""
    name = str(path)
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise BVHError(f"cannot read the file: {exc.strerror}", None, name) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return parse_bvh(text, units=units, up=up, system=system, source=name)


def parse_bvh(
    text: str,
    *,
    units: Units = "auto",
    up: UpAxis = "auto",
    system: str = "unknown",
    source: str | None = None,
) -> Take:
    """Parse BVH text (see :func:`read_bvh`)."""
    lines = text.splitlines()
    tokens = _Tokens(lines, source)
    if tokens.exhausted:
        raise BVHError("empty file, expected HIERARCHY", 1, source)
    hierarchy = _parse_hierarchy(tokens)
    values, frame_time = _parse_motion(lines, tokens.motion_line, hierarchy.n_channels, source)

    rest, ends = _rest_positions(hierarchy)
    all_points = np.vstack([rest, ends])
    extent = float(np.ptp(all_points, axis=0).max()) if len(all_points) > 1 else 0.0
    file_units = guess_units(extent) if units == "auto" else units
    file_up = guess_up(hierarchy, values, frame_time) if up == "auto" else up
    if units == "auto" or up == "auto":
        logger.debug("%s: units %s, up %s (extent %.3g)", source, file_units, file_up, extent)
    if file_units not in METRES_PER_UNIT:
        raise BVHError(f"unknown units {file_units!r}; use m, cm or mm", None, source)
    return _to_take(
        hierarchy,
        values,
        frame_time,
        METRES_PER_UNIT[file_units],
        _axis_change(file_up),
        TakeMeta(
            system=system,
            source=source or "",
            rate_hz=_rate(frame_time),
            units=file_units,
            up=file_up,
        ),
    )


def _rate(frame_time: float) -> float:
    rate = 1.0 / frame_time
    nearest = round(rate)
    # "0.0333333" means 30 Hz: snap rates printed with limited precision
    return float(nearest) if nearest > 0 and abs(rate - nearest) < 1e-3 * nearest else rate


def _channel_columns(hierarchy: _Hierarchy) -> Iterator[tuple[int, _Joint, int]]:
    column = 0
    for j, joint in enumerate(hierarchy.joints):
        yield j, joint, column
        column += len(joint.channels)


def _to_take(
    hierarchy: _Hierarchy,
    values: FloatArray,
    frame_time: float,
    scale: float,
    change: _AxisChange,
    meta: TakeMeta,
) -> Take:
    n_frames, n_joints = len(values), len(hierarchy.joints)
    translation = np.empty((n_frames, n_joints, 3))
    euler_angles = np.zeros((n_frames, n_joints, 3))
    orders: list[str] = []
    animated_translation = False
    for j, joint, column in _channel_columns(hierarchy):
        translation[:, j] = joint.offset
        order = ""
        for k, channel in enumerate(joint.channels):
            axis = "XYZ".index(channel[0])
            if channel.endswith("position"):
                translation[:, j, axis] = values[:, column + k]
                animated_translation |= j > 0
            else:
                euler_angles[:, j, len(order)] = values[:, column + k]
                order += channel[0]
        orders.append(order)

    local = np.empty((n_frames, n_joints, 4))
    for order in set(orders):
        members = [j for j, o in enumerate(orders) if o == order]
        if not order:
            local[:, members] = (0.0, 0.0, 0.0, 1.0)
            continue
        local[:, members] = euler_to_quat(order, euler_angles[:, members, : len(order)])

    matrix = change.matrix * scale
    offsets = np.asarray([j.offset for j in hierarchy.joints], dtype=np.float64) @ matrix.T
    end_offsets = np.asarray([o for _, o in hierarchy.end_sites], dtype=np.float64).reshape(-1, 3)
    skeleton = Skeleton(
        tuple(j.name for j in hierarchy.joints),
        tuple(j.parent for j in hierarchy.joints),
        offsets,
        tuple(p for p, _ in hierarchy.end_sites),
        end_offsets @ matrix.T,
    )
    translation = translation @ matrix.T
    rotation = local if change.quat is None else conjugate_by(local, change.quat)
    extra = dict(
        meta.extra, rotation_orders=orders, channels=[j.channels for j in hierarchy.joints]
    )
    return Take(
        skeleton=skeleton,
        time=np.arange(n_frames, dtype=np.float64)
        * (1.0 / meta.rate_hz if meta.rate_hz else frame_time),
        frame=np.arange(n_frames, dtype=np.int64),
        root_position=translation[:, 0].copy(),
        rotation=rotation,
        valid=np.ones((n_frames, n_joints), dtype=bool),
        meta=TakeMeta(
            system=meta.system,
            source=meta.source,
            rate_hz=meta.rate_hz,
            units=meta.units,
            up=meta.up,
            extra=extra,
        ),
        local_translation=translation if animated_translation else None,
    )


def read_bvh_positions(
    path: str | os.PathLike[str], *, units: Units = "auto", up: UpAxis = "auto"
) -> tuple[Take, FloatArray]:
    """A take and its global joint positions ``(T, J, 3)`` in metres, canonical frame."""
    take = read_bvh(path, units=units, up=up)
    positions, _ = forward_kinematics(
        take.skeleton, take.root_position, take.rotation, take.local_translation
    )
    return take, positions


# -- writing --------------------------------------------------------------------------------

ROTATION_ORDER = "ZXY"


DECIMALS = {"m": 8, "cm": 6, "mm": 5}  # 10 nm resolution whatever the units


def format_bvh(
    take: Take, *, units: str = "cm", up: str = "y", precision: int | None = None
) -> str:
    """BVH text for ``take``: root with 6 channels, other joints with 3 rotation channels
    (6 where the take animates joint offsets), rotation order Z X Y, End Sites kept.

    Values are printed with ``precision`` decimals (default: 10 nm in the chosen units)."""
    if units not in METRES_PER_UNIT:
        raise BVHError(f"unknown units {units!r}; use m, cm or mm")
    if up not in ("y", "z"):
        raise BVHError(f"unknown up axis {up!r}; use y or z")
    if not (np.isfinite(take.rotation).all() and np.isfinite(take.root_position).all()):
        raise BVHError(
            "the take has missing (occluded) samples and BVH cannot carry gaps; "
            "gap-fill the take before writing BVH"
        )
    skeleton = take.skeleton
    back = _axis_change(up).inverse()
    matrix = back.matrix / METRES_PER_UNIT[units]
    with_translation = take.local_translation is not None
    out = ["HIERARCHY"]
    _write_joints(
        out,
        skeleton,
        skeleton.offsets @ matrix.T,
        skeleton.end_site_offsets @ matrix.T,
        with_translation,
    )
    out += ["MOTION", f"Frames: {take.n_frames}", f"Frame Time: {_frame_time(take):.9g}"]
    columns = _motion_columns(take, back, matrix, with_translation)
    fmt = f"%.{DECIMALS[units] if precision is None else precision}f"
    row_format = " ".join([fmt] * columns.shape[1])  # one % per row, not one per value
    body = "\n".join(row_format % tuple(row) for row in columns.tolist())
    return "\n".join(out) + "\n" + body + "\n"


def write_bvh(
    take: Take, path: str | os.PathLike[str], *, units: str = "cm", up: str = "y"
) -> None:
    """Write ``take`` as BVH (see :func:`format_bvh`); written to a temporary file, then renamed,
    so a crash never leaves half a file under the final name."""
    target = Path(path)
    tmp = target.with_name(f".{target.name}.partial")
    tmp.write_text(format_bvh(take, units=units, up=up), encoding="ascii")
    tmp.replace(target)


def _frame_time(take: Take) -> float:
    rate = take.rate_hz
    return 1.0 / rate if rate > 0 else 1.0


def _children(skeleton: Skeleton) -> dict[int, list[int]]:
    children: dict[int, list[int]] = {}
    for j, p in enumerate(skeleton.parents):
        children.setdefault(p, []).append(j)
    return children


def depth_first_order(skeleton: Skeleton) -> list[int]:
    """Joint indices in the order a BVH hierarchy lists them (and its MOTION columns)."""
    children = _children(skeleton)
    order: list[int] = []
    stack = [0]
    while stack:
        joint = stack.pop()
        order.append(joint)
        stack.extend(reversed(children.get(joint, [])))
    return order


def _write_joints(
    out: list[str],
    skeleton: Skeleton,
    offsets: FloatArray,
    end_offsets: FloatArray,
    with_translation: bool,
) -> None:
    children = _children(skeleton)
    ends: dict[int, list[int]] = {}
    for e, p in enumerate(skeleton.end_site_parents):
        ends.setdefault(p, []).append(e)
    rot = " ".join(f"{a}rotation" for a in ROTATION_ORDER)

    def emit(j: int, depth: int) -> None:
        pad = "\t" * depth
        out.append(f"{pad}{'ROOT' if j == 0 else 'JOINT'} {skeleton.names[j]}")
        out.append(f"{pad}{{")
        out.append(f"{pad}\tOFFSET {' '.join(f'{v:.9g}' for v in offsets[j])}")
        if j == 0 or with_translation:
            out.append(f"{pad}\tCHANNELS 6 Xposition Yposition Zposition {rot}")
        else:
            out.append(f"{pad}\tCHANNELS 3 {rot}")
        for child in children.get(j, []):
            emit(child, depth + 1)
        for e in ends.get(j, []):
            out.append(f"{pad}\tEnd Site")
            out.append(f"{pad}\t{{")
            out.append(f"{pad}\t\tOFFSET {' '.join(f'{v:.9g}' for v in end_offsets[e])}")
            out.append(f"{pad}\t}}")
        out.append(f"{pad}}}")

    emit(0, 0)


def _motion_columns(
    take: Take, back: _AxisChange, matrix: FloatArray, with_translation: bool
) -> FloatArray:
    n_frames, n_joints = take.n_frames, take.skeleton.n_joints
    local = take.rotation if back.quat is None else conjugate_by(take.rotation, back.quat)
    euler = rotations(local).as_euler(ROTATION_ORDER, degrees=True).reshape(n_frames, n_joints, 3)
    root = take.root_position @ matrix.T
    parts: list[FloatArray] = []
    for j in depth_first_order(take.skeleton):
        if j == 0:
            parts.append(root)
        elif with_translation:
            assert take.local_translation is not None
            parts.append(take.local_translation[:, j] @ matrix.T)
        parts.append(euler[:, j])
    return np.concatenate(parts, axis=1)
