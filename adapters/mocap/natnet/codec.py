"""NatNet (OptiTrack Motive) wire codec: bytes <-> messages, pure, version-aware, no sockets.

Every datagram is ``uint16 message id, uint16 payload size, payload``, little-endian, packed.
The layout of frames and model definitions depends on the negotiated *bitstream* version
(2.x, 3.0/3.1, 4.0, 4.1; see ../shared/research/protocols.md §1). From 4.1 on every count in a
frame and every dataset type in a model definition is followed by an ``int32`` byte size, which
this codec checks and uses to step over bytes a newer server may append.

Fixed-size records (rigid bodies, skeleton bones, labeled markers, marker positions) are read
with ``numpy.frombuffer`` as packed structured arrays — one call per block instead of one per
field, which is where decoding time goes — and written back with ``ndarray.tobytes``.
Values stay as on the wire: metres, Motive's axes (Y up by default), scalar-last quaternions.

Only :class:`NatNetError` leaves this module for malformed input.
"""

from __future__ import annotations

import enum
import logging
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import ClassVar, NamedTuple, NoReturn

import numpy as np
from numpy.typing import NDArray

from mocapbench.motion.errors import DecodeError

logger = logging.getLogger(__name__)

Records = NDArray[np.void]
Float32Array = NDArray[np.float32]


class NatNetError(DecodeError):
    """A NatNet datagram that does not follow the protocol, or a message that cannot be sent."""


class MessageId(enum.IntEnum):
    CONNECT = 0  # NAT_PING in NatNet 2.x
    SERVERINFO = 1
    REQUEST = 2
    RESPONSE = 3
    REQUEST_MODELDEF = 4
    MODELDEF = 5
    REQUEST_FRAMEOFDATA = 6
    FRAMEOFDATA = 7
    MESSAGESTRING = 8
    DISCONNECT = 9
    KEEPALIVE = 10
    DISCONNECTBYTIMEOUT = 11
    ECHOREQUEST = 12
    ECHORESPONSE = 13
    DISCOVERY = 14
    UNRECOGNIZED_REQUEST = 100  # verified on the wire: 0x0064, not 0x100


class Version(NamedTuple):
    """A NatNet version; tuples compare in order, so ``version >= Version(2, 6)`` works."""

    major: int
    minor: int
    revision: int = 0
    build: int = 0

    @classmethod
    def parse(cls, text: str) -> Version:
        """``"4.1"``, ``"2.10"`` or ``"3.0.0.0"``."""
        try:
            parts = [int(p) for p in text.strip().split(".")]
        except ValueError:
            raise NatNetError(f"not a NatNet version: {text!r}") from None
        if not 1 <= len(parts) <= 4 or any(not 0 <= p <= 255 for p in parts):
            raise NatNetError(f"not a NatNet version: {text!r}")
        return cls(*parts)

    def __str__(self) -> str:
        tail = [self.revision, self.build]
        while tail and tail[-1] == 0:
            tail.pop()
        return ".".join(str(p) for p in (self.major, self.minor, *tail))

    @property
    def has_block_sizes(self) -> bool:
        return (self.major, self.minor) >= (4, 1)


#: The bitstream versions the emulator serves and the tests cover.
SUPPORTED_BITSTREAMS = (Version(2, 10), Version(3, 0), Version(3, 1), Version(4, 0), Version(4, 1))
OLDEST_DECODABLE = Version(2, 0)

HEADER = struct.Struct("<HH")
MAX_PAYLOAD = 0xFFFF
_I32 = struct.Struct("<i")
_I32_PAIR = struct.Struct("<ii")
_U32_PAIR = struct.Struct("<II")
_U16 = struct.Struct("<H")
_U64 = struct.Struct("<Q")
_U64_PAIR = struct.Struct("<QQ")
_U64_TRIPLE = struct.Struct("<QQQ")
_F32 = struct.Struct("<f")
_F64 = struct.Struct("<d")
_VEC3 = struct.Struct("<3f")
_VEC4 = struct.Struct("<4f")

# -- record layouts ----------------------------------------------------------------------------
RIGID_BODY_DTYPE = np.dtype(
    [
        ("id", "<i4"),
        ("position", "<f4", (3,)),
        ("rotation", "<f4", (4,)),  # qx, qy, qz, qw
        ("mean_error", "<f4"),
        ("params", "<u2"),  # bit 0: tracking valid
    ]
)
#: Rigid body as sent before 2.6 (no params); only used to read the fixed part of 2.x bodies.
_RIGID_BODY_HEAD = struct.Struct("<i3f4f")

LABELED_MARKER_DTYPE = np.dtype(
    [
        ("id", "<i4"),  # high 16 bits model id, low 16 bits marker id
        ("position", "<f4", (3,)),
        ("size", "<f4"),
        ("params", "<u2"),
        ("residual", "<f4"),
    ]
)
_LABELED_MARKER_2_6 = np.dtype(
    [("id", "<i4"), ("position", "<f4", (3,)), ("size", "<f4"), ("params", "<u2")]
)
_LABELED_MARKER_2_0 = np.dtype([("id", "<i4"), ("position", "<f4", (3,)), ("size", "<f4")])
_VEC3_RECORD = np.dtype(("<f4", (3,)))  # frombuffer expands it to shape (n, 3)

# labeled-marker params bits
OCCLUDED = 0x01
POINT_CLOUD_SOLVED = 0x02
MODEL_SOLVED = 0x04
HAS_MODEL = 0x08
UNLABELED = 0x10
ACTIVE = 0x20
# rigid-body params bits
TRACKING_VALID = 0x01
# frame params bits
IS_RECORDING = 0x01
TRACKED_MODELS_CHANGED = 0x02


def rigid_body_records(
    ids: Sequence[int] | NDArray[np.integer],
    positions: NDArray[np.floating],
    rotations: NDArray[np.floating],
    mean_error: float | NDArray[np.floating] = 0.0,
    params: int | NDArray[np.integer] = TRACKING_VALID,
) -> Records:
    """A block of rigid bodies (or skeleton bones) ready to put in a :class:`FrameOfData`."""
    records = np.zeros(len(ids), RIGID_BODY_DTYPE)
    records["id"] = ids
    records["position"] = positions
    records["rotation"] = rotations
    records["mean_error"] = mean_error
    records["params"] = params
    return records


def labeled_marker_records(
    model_ids: Sequence[int] | NDArray[np.integer],
    marker_ids: Sequence[int] | NDArray[np.integer],
    positions: NDArray[np.floating],
    size: float | NDArray[np.floating] = 0.014,
    params: int | NDArray[np.integer] = MODEL_SOLVED | HAS_MODEL,
    residual: float | NDArray[np.floating] = 0.0,
) -> Records:
    """A block of labeled markers (ids packed as ``model_id << 16 | marker_id``)."""
    records = np.zeros(len(marker_ids), LABELED_MARKER_DTYPE)
    model = np.asarray(model_ids, dtype=np.int64)
    marker = np.asarray(marker_ids, dtype=np.int64)
    packed = ((model & 0xFFFF) << 16) | (marker & 0xFFFF)
    records["id"] = packed.astype(np.uint32).view(np.int32)
    records["position"] = positions
    records["size"] = size
    records["params"] = params
    records["residual"] = residual
    return records


# -- frame of data -----------------------------------------------------------------------------
@dataclass(slots=True)
class MarkerSetData:
    name: str
    positions: Float32Array  # (N, 3)


@dataclass(slots=True)
class SkeletonData:
    id: int
    bones: Records  # RIGID_BODY_DTYPE; bone ids are ``skeleton_id << 16 | bone_id``


@dataclass(slots=True)
class AssetData:
    id: int
    rigid_bodies: Records  # RIGID_BODY_DTYPE
    markers: Records  # LABELED_MARKER_DTYPE


@dataclass(slots=True)
class AnalogData:
    """One force plate or device: per channel the samples of this mocap frame."""

    id: int
    channels: list[Float32Array]


_EMPTY_VEC3: Float32Array = np.zeros((0, 3), np.float32)
_EMPTY_RB: Records = np.zeros(0, RIGID_BODY_DTYPE)
_EMPTY_LM: Records = np.zeros(0, LABELED_MARKER_DTYPE)
for _empty in (_EMPTY_VEC3, _EMPTY_RB, _EMPTY_LM):
    _empty.setflags(write=False)


@dataclass(slots=True)
class FrameOfData:
    """NAT_FRAMEOFDATA. Record arrays may be read-only views into the datagram."""

    message_id: ClassVar[int] = MessageId.FRAMEOFDATA
    frame_number: int
    marker_sets: list[MarkerSetData] = field(default_factory=list)
    unlabeled_markers: Float32Array = field(default_factory=lambda: _EMPTY_VEC3)
    rigid_bodies: Records = field(default_factory=lambda: _EMPTY_RB)
    skeletons: list[SkeletonData] = field(default_factory=list)
    assets: list[AssetData] = field(default_factory=list)
    labeled_markers: Records = field(default_factory=lambda: _EMPTY_LM)
    force_plates: list[AnalogData] = field(default_factory=list)
    devices: list[AnalogData] = field(default_factory=list)
    timecode: int = 0
    timecode_subframe: int = 0
    timestamp: float = 0.0
    camera_mid_exposure: int | None = None  # server ticks, 3.0+
    camera_data_received: int | None = None
    transmit_timestamp: int | None = None
    precision_timestamp_seconds: int | None = None  # PTP, 4.0+
    precision_timestamp_fraction: int | None = None
    params: int = 0
    #: 2.x only: per rigid body the marker positions sent inline with it
    rigid_body_markers: list[Float32Array] | None = None
    #: bytes inside 4.1 size-delimited blocks that this codec does not know (newer servers)
    skipped_bytes: int = 0
    #: the int32 after the suffix (0 from Motive), None when the datagram ends without it
    end_of_data_tag: int | None = None

    @property
    def is_recording(self) -> bool:
        return bool(self.params & IS_RECORDING)

    @property
    def tracked_models_changed(self) -> bool:
        return bool(self.params & TRACKED_MODELS_CHANGED)


@dataclass(frozen=True)
class FrameLayout:
    """What a bitstream version puts in a frame (rules of OptiTrack's NatNetClient.py 4.1)."""

    version: Version
    block_sizes: bool
    skeletons: bool
    assets: bool
    labeled_markers: bool
    force_plates: bool
    devices: bool
    rigid_body_markers: bool  # 2.x: markers inline with every rigid body
    rigid_body_params: bool
    timestamp_f64: bool
    hires_timestamps: bool
    precision_timestamps: bool
    labeled_dtype: np.dtype[np.void]
    suffix: struct.Struct = field(compare=False)  # timecode .. params in one unpack


@lru_cache(maxsize=64)
def frame_layout(version: Version) -> FrameLayout:
    if version < OLDEST_DECODABLE:
        raise NatNetError(f"NatNet bitstream {version} is older than 2.0 and not supported")
    v = version[:2]
    if v >= (3, 0):
        labeled_dtype = LABELED_MARKER_DTYPE
    elif v >= (2, 6):
        labeled_dtype = _LABELED_MARKER_2_6
    else:
        labeled_dtype = _LABELED_MARKER_2_0
    return FrameLayout(
        version=Version(*version),
        block_sizes=v >= (4, 1),
        skeletons=v >= (2, 1),
        assets=v >= (4, 1),
        labeled_markers=v >= (2, 3),
        force_plates=v >= (2, 9),
        devices=v >= (2, 11),
        rigid_body_markers=v < (3, 0),
        rigid_body_params=v >= (2, 6),
        timestamp_f64=v >= (2, 7),
        hires_timestamps=v >= (3, 0),
        precision_timestamps=v >= (4, 0),
        labeled_dtype=np.dtype(labeled_dtype),
        suffix=struct.Struct(
            ("<IId" if v >= (2, 7) else "<IIf")
            + ("QQQ" if v >= (3, 0) else "")
            + ("II" if v >= (4, 0) else "")
            + "H"
        ),
    )


class _SkipLog:
    """Logs once per process that a newer server sent bytes this codec steps over."""

    logged = False

    @classmethod
    def note(cls, where: str, n_bytes: int) -> None:
        if not cls.logged:
            cls.logged = True
            logger.warning("NatNet: skipped %d unknown bytes at the end of %s", n_bytes, where)


def _count(
    buf: bytes, off: int, end: int, sized: bool, min_item: int, what: str
) -> tuple[int, int, int]:
    """Read a block count (and its 4.1 byte size); returns count, offset, block end."""
    if not sized:
        if off + 4 > end:
            raise NatNetError(f"frame ends before the {what} count (offset {off})")
        n = _I32.unpack_from(buf, off)[0]
        off += 4
        if n < 0 or n * min_item > end - off:
            raise NatNetError(f"{what} count {n} does not fit the frame (offset {off - 4})")
        return n, off, -1
    if off + 8 > end:
        raise NatNetError(f"frame ends before the {what} count and size (offset {off})")
    n, size = _I32_PAIR.unpack_from(buf, off)
    off += 8
    if not 0 <= size <= end - off:
        raise NatNetError(f"{what} block size {size} does not fit the frame")
    if n < 0 or n * min_item > size:
        raise NatNetError(f"{what} count {n} does not fit its block of {size} bytes")
    return n, off, off + size


def _bad_count(n: int, off: int, what: str) -> NoReturn:
    raise NatNetError(f"{what} count {n} does not fit the frame (offset {off - 4})")


def _close_block(off: int, block_end: int, what: str, frame: FrameOfData | None = None) -> int:
    """Check a 4.1 block against its size field; step over bytes a newer server appended."""
    if block_end < 0 or off == block_end:
        return off
    if off > block_end:
        raise NatNetError(f"{what} block holds more bytes than its size field says")
    if frame is not None:
        frame.skipped_bytes += block_end - off
    else:
        _SkipLog.note(what, block_end - off)
    return block_end


def _cstring(buf: bytes, off: int, end: int, what: str) -> tuple[str, int]:
    nul = buf.find(b"\0", off, end)
    if nul < 0:
        raise NatNetError(f"{what} name is not NUL-terminated (offset {off})")
    return buf[off:nul].decode("utf-8", "replace"), nul + 1


def _records(buf: bytes, off: int, end: int, dtype: np.dtype, n: int, what: str) -> Records:
    size = n * dtype.itemsize
    if off + size > end:
        raise NatNetError(f"{n} {what} do not fit the frame (offset {off})")
    return np.frombuffer(buf, dtype, n, off)


def _vec3s(buf: bytes, off: int, end: int, n: int, what: str) -> Float32Array:
    if n == 0:
        return _EMPTY_VEC3
    if off + 12 * n > end:
        raise NatNetError(f"{n} {what} do not fit the frame (offset {off})")
    return np.frombuffer(buf, _VEC3_RECORD, n, off)  # a (n, 3) float32 array


def _rigid_bodies_2x(
    buf: bytes, off: int, end: int, n: int, layout: FrameLayout, markers_out: list[Float32Array]
) -> tuple[Records, int]:
    """2.x rigid bodies: variable size (inline markers with ids and sizes), one at a time."""
    if n < 0 or n * (_RIGID_BODY_HEAD.size + 8) > end - off:
        raise NatNetError(f"{n} rigid bodies do not fit the frame (offset {off})")
    records = np.zeros(n, RIGID_BODY_DTYPE)
    for i in range(n):
        if off + _RIGID_BODY_HEAD.size + 4 > end:
            raise NatNetError(f"rigid body {i} does not fit the frame (offset {off})")
        values = _RIGID_BODY_HEAD.unpack_from(buf, off)
        off += _RIGID_BODY_HEAD.size
        (n_markers,) = _I32.unpack_from(buf, off)
        off += 4
        per_marker = 20 if layout.version >= (2, 0) else 12  # position (+ id and size)
        if n_markers < 0 or off + per_marker * n_markers > end:
            raise NatNetError(f"rigid body {i} marker count {n_markers} does not fit")
        markers_out.append(_vec3s(buf, off, end, n_markers, "rigid-body markers"))
        off += per_marker * n_markers
        tail = 4 + (2 if layout.rigid_body_params else 0)
        if off + tail > end:
            raise NatNetError(f"rigid body {i} ends early (offset {off})")
        (mean_error,) = _F32.unpack_from(buf, off)
        params = _U16.unpack_from(buf, off + 4)[0] if layout.rigid_body_params else 0
        off += tail
        records[i] = (values[0], values[1:4], values[4:8], mean_error, params)
    return records, off


def decode_frame(payload: bytes | bytearray | memoryview, version: Version) -> FrameOfData:
    """Decode a NAT_FRAMEOFDATA payload (after the 4-byte header); trailing bytes are ignored."""
    frame, _ = decode_frame_exact(payload, version)
    if frame.skipped_bytes:
        _SkipLog.note(f"frame {frame.frame_number}", frame.skipped_bytes)
    return frame


def decode_frame_exact(
    payload: bytes | bytearray | memoryview, version: Version
) -> tuple[FrameOfData, int]:
    """Like :func:`decode_frame`, also returning how many payload bytes the layout used."""
    buf = bytes(payload) if not isinstance(payload, bytes) else payload
    layout = frame_layout(version)
    try:
        frame, off = _decode_frame(buf, 0, len(buf), layout)
        return frame, off
    except NatNetError:
        raise
    except (struct.error, ValueError, IndexError, OverflowError) as exc:  # safety net
        raise NatNetError(f"malformed NatNet {version} frame: {exc}") from None


def _decode_frame(buf: bytes, start: int, end: int, layout: FrameLayout) -> tuple[FrameOfData, int]:
    """Decode ``buf[start:end]`` in place (no copy of the datagram); returns the end offset."""
    sized = layout.block_sizes
    unpack_i32 = _I32.unpack_from
    block_end = -1
    if end - start < 4:
        raise NatNetError("frame of data shorter than its frame number")
    # every field given: dataclass default factories cost more than the small frames they fill
    frame = FrameOfData(
        _I32.unpack_from(buf, start)[0], [], _EMPTY_VEC3, _EMPTY_RB, [], [], _EMPTY_LM, [], []
    )
    off = start + 4

    if sized:
        n, off, block_end = _count(buf, off, end, True, 5, "marker sets")
    else:  # inlined: this runs for every block of every frame
        n = unpack_i32(buf, off)[0]
        off += 4
        if n < 0 or n * 5 > end - off:
            _bad_count(n, off, "marker sets")
    if n:
        for _ in range(n):
            name, off = _cstring(buf, off, end, "marker set")
            if off + 4 > end:
                raise NatNetError(f"marker set {name!r} ends before its marker count")
            (m,) = _I32.unpack_from(buf, off)
            off += 4
            if m < 0:
                raise NatNetError(f"marker set {name!r} has a negative marker count")
            frame.marker_sets.append(MarkerSetData(name, _vec3s(buf, off, end, m, "markers")))
            off += 12 * m
    off = _close_block(off, block_end, "marker sets", frame)

    if sized:
        n, off, block_end = _count(buf, off, end, True, 12, "unlabeled markers")
    else:  # inlined: this runs for every block of every frame
        n = unpack_i32(buf, off)[0]
        off += 4
        if n < 0 or n * 12 > end - off:
            _bad_count(n, off, "unlabeled markers")
    frame.unlabeled_markers = _vec3s(buf, off, end, n, "unlabeled markers")
    off = _close_block(off + 12 * n, block_end, "unlabeled markers", frame)

    if sized:
        n, off, block_end = _count(buf, off, end, True, 32, "rigid bodies")
    else:  # inlined: this runs for every block of every frame
        n = unpack_i32(buf, off)[0]
        off += 4
        if n < 0 or n * 32 > end - off:
            _bad_count(n, off, "rigid bodies")
    if n and layout.rigid_body_markers:
        frame.rigid_body_markers = []
        frame.rigid_bodies, off = _rigid_bodies_2x(
            buf, off, end, n, layout, frame.rigid_body_markers
        )
    elif n:
        frame.rigid_bodies = _records(buf, off, end, RIGID_BODY_DTYPE, n, "rigid bodies")
        off += n * RIGID_BODY_DTYPE.itemsize
    off = _close_block(off, block_end, "rigid bodies", frame)

    if layout.skeletons:
        if sized:
            n, off, block_end = _count(buf, off, end, True, 8, "skeletons")
        else:  # inlined: this runs for every block of every frame
            n = unpack_i32(buf, off)[0]
            off += 4
            if n < 0 or n * 8 > end - off:
                _bad_count(n, off, "skeletons")
        for _ in range(n):
            if off + 8 > end:
                raise NatNetError(f"skeleton header does not fit the frame (offset {off})")
            skeleton_id, n_bones = _I32_PAIR.unpack_from(buf, off)
            off += 8
            if n_bones < 0:
                raise NatNetError(f"skeleton {skeleton_id} has a negative bone count")
            if layout.rigid_body_markers:
                markers: list[Float32Array] = []
                bones, off = _rigid_bodies_2x(buf, off, end, n_bones, layout, markers)
            else:
                bones = _records(buf, off, end, RIGID_BODY_DTYPE, n_bones, "skeleton bones")
                off += n_bones * RIGID_BODY_DTYPE.itemsize
            frame.skeletons.append(SkeletonData(skeleton_id, bones))
        off = _close_block(off, block_end, "skeletons", frame)

    if layout.assets:
        if sized:
            n, off, block_end = _count(buf, off, end, True, 12, "assets")
        else:  # inlined: this runs for every block of every frame
            n = unpack_i32(buf, off)[0]
            off += 4
            if n < 0 or n * 12 > end - off:
                _bad_count(n, off, "assets")
        for _ in range(n):
            off = _decode_asset(buf, off, end, frame)
        off = _close_block(off, block_end, "assets", frame)

    if layout.labeled_markers:
        dtype = layout.labeled_dtype
        if sized:
            n, off, block_end = _count(buf, off, end, True, dtype.itemsize, "labeled markers")
        else:  # inlined: this runs for every block of every frame
            n = unpack_i32(buf, off)[0]
            off += 4
            if n < 0 or n * dtype.itemsize > end - off:
                _bad_count(n, off, "labeled markers")
        if n:
            frame.labeled_markers = _records(buf, off, end, dtype, n, "labeled markers")
            off += n * dtype.itemsize
        off = _close_block(off, block_end, "labeled markers", frame)

    if layout.force_plates:
        if sized:
            n, off, block_end = _count(buf, off, end, True, 8, "force plates")
        else:  # inlined: this runs for every block of every frame
            n = unpack_i32(buf, off)[0]
            off += 4
            if n < 0 or n * 8 > end - off:
                _bad_count(n, off, "force plates")
        for _ in range(n):
            plate, off = _decode_analog(buf, off, end, "force plate")
            frame.force_plates.append(plate)
        off = _close_block(off, block_end, "force plates", frame)

    if layout.devices:
        if sized:
            n, off, block_end = _count(buf, off, end, True, 8, "devices")
        else:  # inlined: this runs for every block of every frame
            n = unpack_i32(buf, off)[0]
            off += 4
            if n < 0 or n * 8 > end - off:
                _bad_count(n, off, "devices")
        for _ in range(n):
            device, off = _decode_analog(buf, off, end, "device")
            frame.devices.append(device)
        off = _close_block(off, block_end, "devices", frame)

    return frame, _decode_suffix(buf, off, end, layout, frame)


def _decode_asset(buf: bytes, off: int, end: int, frame: FrameOfData) -> int:
    if off + 8 > end:
        raise NatNetError(f"asset header does not fit the frame (offset {off})")
    asset_id, n_bodies = _I32_PAIR.unpack_from(buf, off)
    off += 8
    if n_bodies < 0:
        raise NatNetError(f"asset {asset_id} has a negative rigid-body count")
    bodies = _records(buf, off, end, RIGID_BODY_DTYPE, n_bodies, "asset rigid bodies")
    off += n_bodies * RIGID_BODY_DTYPE.itemsize
    if off + 4 > end:
        raise NatNetError(f"asset {asset_id} ends before its marker count")
    (n_markers,) = _I32.unpack_from(buf, off)
    off += 4
    if n_markers < 0:
        raise NatNetError(f"asset {asset_id} has a negative marker count")
    markers = _records(buf, off, end, LABELED_MARKER_DTYPE, n_markers, "asset markers")
    off += n_markers * LABELED_MARKER_DTYPE.itemsize
    frame.assets.append(AssetData(asset_id, bodies, markers))
    return off


def _decode_analog(buf: bytes, off: int, end: int, what: str) -> tuple[AnalogData, int]:
    if off + 8 > end:
        raise NatNetError(f"{what} header does not fit the frame (offset {off})")
    analog_id, n_channels = _I32_PAIR.unpack_from(buf, off)
    off += 8
    if n_channels < 0 or off + 4 * n_channels > end:
        raise NatNetError(f"{what} {analog_id} channel count {n_channels} does not fit")
    channels = []
    for _ in range(n_channels):
        (n_samples,) = _I32.unpack_from(buf, off)
        off += 4
        if n_samples < 0 or off + 4 * n_samples > end:
            raise NatNetError(f"{what} {analog_id} sample count {n_samples} does not fit")
        channels.append(np.frombuffer(buf, "<f4", n_samples, off))
        off += 4 * n_samples
    return AnalogData(analog_id, channels), off


def _decode_suffix(buf: bytes, off: int, end: int, layout: FrameLayout, frame: FrameOfData) -> int:
    suffix = layout.suffix
    if off + suffix.size > end:
        raise NatNetError(f"frame ends inside its suffix ({end - off} of {suffix.size} bytes)")
    values = suffix.unpack_from(buf, off)
    off += suffix.size
    frame.timecode, frame.timecode_subframe, frame.timestamp = values[:3]
    if layout.hires_timestamps:
        frame.camera_mid_exposure, frame.camera_data_received, frame.transmit_timestamp = values[
            3:6
        ]
    if layout.precision_timestamps:
        frame.precision_timestamp_seconds, frame.precision_timestamp_fraction = values[6:8]
    frame.params = values[-1]
    if off + 4 <= end:  # end-of-data tag (Motive sends it; OptiTrack's Python sample does not)
        frame.end_of_data_tag = _I32.unpack_from(buf, off)[0]
        off += 4
    return off


def _as_records(records: Records, dtype: np.dtype) -> bytes:
    """Packed bytes of ``records`` in ``dtype`` (fields the version lacks are dropped)."""
    if records.dtype == dtype:
        return records.tobytes()
    out = np.zeros(len(records), dtype)
    for name in dtype.names or ():
        if records.dtype.names and name in records.dtype.names:
            out[name] = records[name]
    return out.tobytes()


def _rigid_bodies_2x_bytes(records: Records, layout: FrameLayout) -> bytes:
    parts = []
    for rec in records:
        parts.append(_RIGID_BODY_HEAD.pack(int(rec["id"]), *rec["position"], *rec["rotation"]))
        parts.append(_I32.pack(0))  # no inline markers
        parts.append(_F32.pack(float(rec["mean_error"])))
        if layout.rigid_body_params:
            parts.append(_U16.pack(int(rec["params"])))
    return b"".join(parts)


def encode_frame(frame: FrameOfData, version: Version) -> bytes:
    """The payload of a NAT_FRAMEOFDATA for ``version`` (header not included)."""
    layout = frame_layout(version)
    parts: list[bytes] = [_I32.pack(frame.frame_number)]

    def block(count: int, body: bytes) -> None:
        parts.append(_I32.pack(count))
        if layout.block_sizes:
            parts.append(_I32.pack(len(body)))
        parts.append(body)

    block(
        len(frame.marker_sets),
        b"".join(
            _cstring_bytes(ms.name)
            + _I32.pack(len(ms.positions))
            + np.asarray(ms.positions, "<f4").tobytes()
            for ms in frame.marker_sets
        ),
    )
    block(len(frame.unlabeled_markers), np.asarray(frame.unlabeled_markers, "<f4").tobytes())
    block(len(frame.rigid_bodies), _bodies_bytes(frame.rigid_bodies, layout))
    if layout.skeletons:
        block(
            len(frame.skeletons),
            b"".join(
                _I32_PAIR.pack(s.id, len(s.bones)) + _bodies_bytes(s.bones, layout)
                for s in frame.skeletons
            ),
        )
    if layout.assets:
        block(
            len(frame.assets),
            b"".join(
                _I32_PAIR.pack(a.id, len(a.rigid_bodies))
                + _as_records(a.rigid_bodies, RIGID_BODY_DTYPE)
                + _I32.pack(len(a.markers))
                + _as_records(a.markers, LABELED_MARKER_DTYPE)
                for a in frame.assets
            ),
        )
    if layout.labeled_markers:
        block(len(frame.labeled_markers), _as_records(frame.labeled_markers, layout.labeled_dtype))
    if layout.force_plates:
        block(len(frame.force_plates), b"".join(_analog_bytes(p) for p in frame.force_plates))
    if layout.devices:
        block(len(frame.devices), b"".join(_analog_bytes(d) for d in frame.devices))

    parts.append(_U32_PAIR.pack(frame.timecode, frame.timecode_subframe))
    parts.append((_F64 if layout.timestamp_f64 else _F32).pack(frame.timestamp))
    if layout.hires_timestamps:
        parts.append(
            _U64_TRIPLE.pack(
                frame.camera_mid_exposure or 0,
                frame.camera_data_received or 0,
                frame.transmit_timestamp or 0,
            )
        )
    if layout.precision_timestamps:
        parts.append(
            _U32_PAIR.pack(
                frame.precision_timestamp_seconds or 0, frame.precision_timestamp_fraction or 0
            )
        )
    parts.append(_U16.pack(frame.params & 0xFFFF))
    parts.append(_I32.pack(0))  # end-of-data tag, as Motive sends it
    return b"".join(parts)


def _bodies_bytes(records: Records, layout: FrameLayout) -> bytes:
    if layout.rigid_body_markers:
        return _rigid_bodies_2x_bytes(records, layout)
    return _as_records(records, RIGID_BODY_DTYPE)


def _analog_bytes(analog: AnalogData) -> bytes:
    body = [_I32_PAIR.pack(analog.id, len(analog.channels))]
    for samples in analog.channels:
        values = np.asarray(samples, "<f4")
        body.append(_I32.pack(len(values)) + values.tobytes())
    return b"".join(body)


def _cstring_bytes(text: str) -> bytes:
    raw = text.encode("utf-8")
    if b"\0" in raw:
        raise NatNetError(f"a NatNet name cannot contain NUL: {text!r}")
    return raw + b"\0"


# -- model definitions (NAT_MODELDEF) ----------------------------------------------------------
class DatasetType(enum.IntEnum):
    MARKER_SET = 0
    RIGID_BODY = 1
    SKELETON = 2
    FORCE_PLATE = 3
    DEVICE = 4
    CAMERA = 5
    ASSET = 6


Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@dataclass(frozen=True)
class MarkerSetDescription:
    dataset_type: ClassVar[int] = DatasetType.MARKER_SET
    name: str
    marker_names: tuple[str, ...] = ()


@dataclass(frozen=True)
class RigidBodyMarkerDescription:
    offset: Vec3
    active_label: int = 0
    name: str = ""  # 4.0+


@dataclass(frozen=True)
class RigidBodyDescription:
    """A rigid body, or a skeleton bone (then ``parent_id`` is the parent bone's id)."""

    dataset_type: ClassVar[int] = DatasetType.RIGID_BODY
    name: str
    id: int
    parent_id: int
    offset: Vec3
    markers: tuple[RigidBodyMarkerDescription, ...] = ()  # 3.0+


@dataclass(frozen=True)
class SkeletonDescription:
    dataset_type: ClassVar[int] = DatasetType.SKELETON
    name: str
    id: int
    bones: tuple[RigidBodyDescription, ...]


@dataclass(frozen=True)
class ForcePlateDescription:
    dataset_type: ClassVar[int] = DatasetType.FORCE_PLATE
    id: int
    serial_number: str
    width: float
    length: float
    origin: Vec3
    calibration_matrix: tuple[tuple[float, ...], ...]  # 12 x 12
    corners: tuple[Vec3, Vec3, Vec3, Vec3]
    plate_type: int
    channel_data_type: int
    channel_names: tuple[str, ...]


@dataclass(frozen=True)
class DeviceDescription:
    dataset_type: ClassVar[int] = DatasetType.DEVICE
    id: int
    name: str
    serial_number: str
    device_type: int
    channel_data_type: int
    channel_names: tuple[str, ...]


@dataclass(frozen=True)
class CameraDescription:
    dataset_type: ClassVar[int] = DatasetType.CAMERA
    name: str
    position: Vec3
    orientation: Quat


@dataclass(frozen=True)
class MarkerDescription:
    name: str
    id: int
    position: Vec3
    size: float
    params: int


@dataclass(frozen=True)
class AssetDescription:
    dataset_type: ClassVar[int] = DatasetType.ASSET
    name: str
    asset_type: int
    id: int
    rigid_bodies: tuple[RigidBodyDescription, ...]
    markers: tuple[MarkerDescription, ...]


@dataclass(frozen=True)
class UnknownDescription:
    """A dataset type this codec does not know, skipped by its 4.1 size field."""

    dataset_type: int
    payload: bytes


Description = (
    MarkerSetDescription
    | RigidBodyDescription
    | SkeletonDescription
    | ForcePlateDescription
    | DeviceDescription
    | CameraDescription
    | AssetDescription
    | UnknownDescription
)


@dataclass(frozen=True)
class ModelDefinitions:
    message_id: ClassVar[int] = MessageId.MODELDEF
    descriptions: tuple[Description, ...]

    def skeletons(self) -> list[SkeletonDescription]:
        return [d for d in self.descriptions if isinstance(d, SkeletonDescription)]


class _Cursor:
    """Sequential reads for the slow paths (model definitions, small messages)."""

    __slots__ = ("buf", "end", "off")

    def __init__(self, buf: bytes, off: int = 0, end: int | None = None) -> None:
        self.buf = buf
        self.off = off
        self.end = len(buf) if end is None else end

    def take(self, fmt: struct.Struct, what: str) -> tuple[int | float, ...]:
        if self.off + fmt.size > self.end:
            raise NatNetError(f"message ends inside {what} (offset {self.off})")
        values = fmt.unpack_from(self.buf, self.off)
        self.off += fmt.size
        return values

    def i32(self, what: str) -> int:
        return int(self.take(_I32, what)[0])

    def count(self, what: str, min_item: int) -> int:
        n = self.i32(what)
        if n < 0 or n * min_item > self.end - self.off:
            raise NatNetError(f"{what} {n} does not fit the message")
        return n

    def f32(self, what: str) -> float:
        return float(self.take(_F32, what)[0])

    def vec3(self, what: str) -> Vec3:
        x, y, z = self.take(_VEC3, what)
        return (float(x), float(y), float(z))

    def quat(self, what: str) -> Quat:
        x, y, z, w = self.take(_VEC4, what)
        return (float(x), float(y), float(z), float(w))

    def cstring(self, what: str) -> str:
        text, self.off = _cstring(self.buf, self.off, self.end, what)
        return text


def _read_rigid_body_description(cur: _Cursor, version: Version) -> RigidBodyDescription:
    name = cur.cstring("rigid body") if version >= (2, 0) else ""
    rb_id = cur.i32("rigid body id")
    parent_id = cur.i32("rigid body parent")
    offset = cur.vec3("rigid body offset")
    markers: tuple[RigidBodyMarkerDescription, ...] = ()
    if version >= (3, 0):
        n = cur.count("rigid body marker count", 16)
        offsets = [cur.vec3("marker offset") for _ in range(n)]
        labels = [cur.i32("marker active label") for _ in range(n)]
        names = [cur.cstring("marker") for _ in range(n)] if version >= (4, 0) else [""] * n
        markers = tuple(
            RigidBodyMarkerDescription(o, lab, nm)
            for o, lab, nm in zip(offsets, labels, names, strict=True)
        )
    return RigidBodyDescription(name, rb_id, parent_id, offset, markers)


def _read_description(cur: _Cursor, kind: int, version: Version) -> Description:
    if kind == DatasetType.MARKER_SET:
        name = cur.cstring("marker set")
        n = cur.count("marker set size", 1)
        return MarkerSetDescription(name, tuple(cur.cstring("marker") for _ in range(n)))
    if kind == DatasetType.RIGID_BODY:
        return _read_rigid_body_description(cur, version)
    if kind == DatasetType.SKELETON:
        name = cur.cstring("skeleton")
        skeleton_id = cur.i32("skeleton id")
        n = cur.count("skeleton bone count", 21)
        bones = tuple(_read_rigid_body_description(cur, version) for _ in range(n))
        return SkeletonDescription(name, skeleton_id, bones)
    if kind in (DatasetType.FORCE_PLATE, DatasetType.DEVICE) and version < (3, 0):
        raise NatNetError(f"dataset type {kind} is not described for NatNet {version}")
    if kind == DatasetType.FORCE_PLATE:
        plate_id = cur.i32("force plate id")
        serial = cur.cstring("force plate serial")
        width, length = cur.f32("force plate width"), cur.f32("force plate length")
        origin = cur.vec3("force plate origin")
        matrix = tuple(
            tuple(float(v) for v in cur.take(_CAL_ROW, "calibration matrix")) for _ in range(12)
        )
        c0, c1, c2, c3 = (cur.vec3("force plate corner") for _ in range(4))
        plate_type = cur.i32("plate type")
        data_type = cur.i32("channel data type")
        n = cur.count("channel count", 1)
        names = tuple(cur.cstring("channel") for _ in range(n))
        return ForcePlateDescription(
            plate_id,
            serial,
            width,
            length,
            origin,
            matrix,
            (c0, c1, c2, c3),
            plate_type,
            data_type,
            names,
        )
    if kind == DatasetType.DEVICE:
        device_id = cur.i32("device id")
        name = cur.cstring("device")
        serial = cur.cstring("device serial")
        device_type = cur.i32("device type")
        data_type = cur.i32("channel data type")
        n = cur.count("channel count", 1)
        names = tuple(cur.cstring("channel") for _ in range(n))
        return DeviceDescription(device_id, name, serial, device_type, data_type, names)
    if kind == DatasetType.CAMERA:
        name = cur.cstring("camera")
        return CameraDescription(name, cur.vec3("camera position"), cur.quat("camera rotation"))
    if kind == DatasetType.ASSET:
        name = cur.cstring("asset")
        asset_type = cur.i32("asset type")
        asset_id = cur.i32("asset id")
        n = cur.count("asset rigid body count", 21)
        bodies = tuple(_read_rigid_body_description(cur, version) for _ in range(n))
        n = cur.count("asset marker count", 23)
        markers = tuple(
            MarkerDescription(
                cur.cstring("asset marker"),
                cur.i32("marker id"),
                cur.vec3("marker position"),
                cur.f32("marker size"),
                int(cur.take(_U16, "marker params")[0]),
            )
            for _ in range(n)
        )
        return AssetDescription(name, asset_type, asset_id, bodies, markers)
    raise NatNetError(f"unknown dataset type {kind} in model definitions (NatNet {version})")


_CAL_ROW = struct.Struct("<12f")


def decode_model_definitions(
    payload: bytes | bytearray | memoryview, version: Version
) -> ModelDefinitions:
    """Decode a NAT_MODELDEF payload. In 4.1+ unknown dataset types are kept as raw bytes."""
    buf = bytes(payload)
    try:
        cur = _Cursor(buf)
        n = cur.count("dataset count", 4)
        descriptions: list[Description] = []
        for _ in range(n):
            kind = cur.i32("dataset type")
            if version.has_block_sizes:
                size = cur.i32("dataset size")
                if not 0 <= size <= cur.end - cur.off:
                    raise NatNetError(f"dataset size {size} does not fit the message")
                body_end = cur.off + size
                if kind not in DatasetType.__members__.values():
                    _SkipLog.note(f"model definitions (dataset type {kind})", size)
                    descriptions.append(UnknownDescription(kind, buf[cur.off : body_end]))
                    cur.off = body_end
                    continue
                inner = _Cursor(buf, cur.off, body_end)
                descriptions.append(_read_description(inner, kind, version))
                cur.off = _close_block(inner.off, body_end, f"dataset type {kind}")
            else:
                descriptions.append(_read_description(cur, kind, version))
        return ModelDefinitions(tuple(descriptions))
    except NatNetError:
        raise
    except (struct.error, ValueError, IndexError, OverflowError) as exc:
        raise NatNetError(f"malformed NatNet {version} model definitions: {exc}") from None


def _rigid_body_description_bytes(rb: RigidBodyDescription, version: Version) -> bytes:
    parts = [_cstring_bytes(rb.name)] if version >= (2, 0) else []
    parts.append(_I32_PAIR.pack(rb.id, rb.parent_id) + _VEC3.pack(*rb.offset))
    if version >= (3, 0):
        parts.append(_I32.pack(len(rb.markers)))
        parts.extend(_VEC3.pack(*m.offset) for m in rb.markers)
        parts.extend(_I32.pack(m.active_label) for m in rb.markers)
        if version >= (4, 0):
            parts.extend(_cstring_bytes(m.name) for m in rb.markers)
    return b"".join(parts)


def _description_bytes(desc: Description, version: Version) -> bytes:
    if isinstance(desc, MarkerSetDescription):
        return (
            _cstring_bytes(desc.name)
            + _I32.pack(len(desc.marker_names))
            + b"".join(_cstring_bytes(n) for n in desc.marker_names)
        )
    if isinstance(desc, RigidBodyDescription):
        return _rigid_body_description_bytes(desc, version)
    if isinstance(desc, SkeletonDescription):
        return (
            _cstring_bytes(desc.name)
            + _I32_PAIR.pack(desc.id, len(desc.bones))
            + b"".join(_rigid_body_description_bytes(b, version) for b in desc.bones)
        )
    if isinstance(desc, UnknownDescription):
        return desc.payload
    if version < (3, 0):
        raise NatNetError(f"{type(desc).__name__} cannot be sent in NatNet {version}")
    if isinstance(desc, ForcePlateDescription):
        return b"".join(
            [
                _I32.pack(desc.id),
                _cstring_bytes(desc.serial_number),
                _F32.pack(desc.width) + _F32.pack(desc.length) + _VEC3.pack(*desc.origin),
                b"".join(_CAL_ROW.pack(*row) for row in desc.calibration_matrix),
                b"".join(_VEC3.pack(*c) for c in desc.corners),
                _I32_PAIR.pack(desc.plate_type, desc.channel_data_type),
                _I32.pack(len(desc.channel_names)),
                b"".join(_cstring_bytes(n) for n in desc.channel_names),
            ]
        )
    if isinstance(desc, DeviceDescription):
        return b"".join(
            [
                _I32.pack(desc.id),
                _cstring_bytes(desc.name),
                _cstring_bytes(desc.serial_number),
                _I32_PAIR.pack(desc.device_type, desc.channel_data_type),
                _I32.pack(len(desc.channel_names)),
                b"".join(_cstring_bytes(n) for n in desc.channel_names),
            ]
        )
    if isinstance(desc, CameraDescription):
        return (
            _cstring_bytes(desc.name) + _VEC3.pack(*desc.position) + _VEC4.pack(*desc.orientation)
        )
    if isinstance(desc, AssetDescription):
        return b"".join(
            [
                _cstring_bytes(desc.name),
                _I32_PAIR.pack(desc.asset_type, desc.id),
                _I32.pack(len(desc.rigid_bodies)),
                b"".join(_rigid_body_description_bytes(b, version) for b in desc.rigid_bodies),
                _I32.pack(len(desc.markers)),
                b"".join(
                    _cstring_bytes(m.name)
                    + _I32.pack(m.id)
                    + _VEC3.pack(*m.position)
                    + _F32.pack(m.size)
                    + _U16.pack(m.params)
                    for m in desc.markers
                ),
            ]
        )
    raise NatNetError(f"cannot encode {desc!r}")


def encode_model_definitions(defs: ModelDefinitions, version: Version) -> bytes:
    parts = [_I32.pack(len(defs.descriptions))]
    for desc in defs.descriptions:
        body = _description_bytes(desc, version)
        parts.append(_I32.pack(desc.dataset_type))
        if version.has_block_sizes:
            parts.append(_I32.pack(len(body)))
        parts.append(body)
    return b"".join(parts)


# -- handshake, commands, clock sync -----------------------------------------------------------
VersionBytes = tuple[int, int, int, int]
_NAME_FIELD = 256


@dataclass(frozen=True)
class SenderInfo:
    """NAT_CONNECT / NAT_DISCOVERY payload (``sSender``): who is asking, which versions."""

    message_id: int = MessageId.CONNECT
    name: str = "mocapbench"
    app_version: VersionBytes = (0, 0, 0, 0)
    natnet_version: VersionBytes = (0, 0, 0, 0)


@dataclass(frozen=True)
class ServerInfo:
    """NAT_SERVERINFO. The fields after the versions exist from NatNet 3.0 on."""

    message_id: ClassVar[int] = MessageId.SERVERINFO
    app_name: str
    app_version: VersionBytes
    natnet_version: Version
    clock_frequency: int | None = None  # high-resolution ticks per second
    data_port: int | None = None
    is_multicast: bool | None = None
    multicast_group: str | None = None


@dataclass(frozen=True)
class Request:
    """NAT_REQUEST: a command string such as ``FrameRate`` or ``Bitstream,4.0``."""

    message_id: ClassVar[int] = MessageId.REQUEST
    command: str


@dataclass(frozen=True)
class Response:
    """NAT_RESPONSE: 4 bytes (an int32 return code or a float32, by command) or a string."""

    message_id: ClassVar[int] = MessageId.RESPONSE
    payload: bytes

    @classmethod
    def of_int(cls, value: int) -> Response:
        return cls(_I32.pack(value))

    @classmethod
    def of_float(cls, value: float) -> Response:
        return cls(_F32.pack(value))

    @classmethod
    def of_text(cls, text: str) -> Response:
        raw = _cstring_bytes(text)
        if len(raw) == 4:  # would read as a number; Motive's replies never have 3 characters
            raw += b"\0"
        return cls(raw)

    @property
    def is_number(self) -> bool:
        return len(self.payload) == 4

    def as_int(self) -> int:
        if not self.is_number:
            raise NatNetError("response is a string, not a number")
        return int(_I32.unpack(self.payload)[0])

    def as_float(self) -> float:
        if not self.is_number:
            raise NatNetError("response is a string, not a number")
        return float(_F32.unpack(self.payload)[0])

    @property
    def text(self) -> str:
        return self.payload.split(b"\0", 1)[0].decode("utf-8", "replace")


@dataclass(frozen=True)
class MessageString:
    message_id: ClassVar[int] = MessageId.MESSAGESTRING
    text: str


@dataclass(frozen=True)
class EchoRequest:
    """NAT_ECHOREQUEST (clock sync): the client's own timestamp, echoed back."""

    message_id: ClassVar[int] = MessageId.ECHOREQUEST
    client_timestamp: int


@dataclass(frozen=True)
class EchoResponse:
    message_id: ClassVar[int] = MessageId.ECHORESPONSE
    client_timestamp: int
    server_ticks: int


@dataclass(frozen=True)
class Bare:
    """A message without payload: REQUEST_MODELDEF, KEEPALIVE, DISCONNECT, UNRECOGNIZED ..."""

    message_id: int


@dataclass(frozen=True)
class UnknownMessage:
    message_id: int
    payload: bytes


Message = (
    FrameOfData
    | ModelDefinitions
    | SenderInfo
    | ServerInfo
    | Request
    | Response
    | MessageString
    | EchoRequest
    | EchoResponse
    | Bare
    | UnknownMessage
)

_BARE_IDS = frozenset(
    {
        MessageId.REQUEST_MODELDEF,
        MessageId.REQUEST_FRAMEOFDATA,
        MessageId.DISCONNECT,
        MessageId.KEEPALIVE,
        MessageId.DISCONNECTBYTIMEOUT,
        MessageId.UNRECOGNIZED_REQUEST,
    }
)
_SERVER_INFO_3 = struct.Struct("<QHB4s")


def _decode_sender(message_id: int, payload: bytes) -> SenderInfo:
    """sSender: ``char name[256]; uint8 app[4]; uint8 natnet[4]``.

    Shorter payloads are accepted as a bare name: NatNet 2.x clients (and PyPI ``natnet``)
    ping with just ``"Ping\0"``, and Motive answers them.
    """
    name = payload[:_NAME_FIELD].split(b"\0", 1)[0].decode("utf-8", "replace")
    if len(payload) < _NAME_FIELD + 8:
        return SenderInfo(message_id, name)
    app = _version_bytes(payload[256:260])
    natnet = _version_bytes(payload[260:264])
    # OptiTrack's Python sample writes the requested version one byte late (payload[265:269]).
    if app == natnet == (0, 0, 0, 0) and len(payload) >= 269 and payload[264] == 0:
        natnet = _version_bytes(payload[265:269])
    return SenderInfo(message_id, name, app, natnet)


def _version_bytes(raw: bytes) -> VersionBytes:
    a, b, c, d = raw
    return (a, b, c, d)


def _decode_server_info(payload: bytes) -> ServerInfo:
    if len(payload) < _NAME_FIELD + 8:
        raise NatNetError(f"server info payload of {len(payload)} bytes, need at least 264")
    # the name buffer holds stale bytes after the NUL: always cut there
    name = payload[:_NAME_FIELD].split(b"\0", 1)[0].decode("utf-8", "replace")
    app = _version_bytes(payload[256:260])
    natnet = Version(*payload[260:264])
    if natnet >= (3, 0) and len(payload) >= 264 + _SERVER_INFO_3.size:
        freq, port, multicast, group = _SERVER_INFO_3.unpack_from(payload, 264)
        return ServerInfo(name, app, natnet, freq, port, bool(multicast), ".".join(map(str, group)))
    return ServerInfo(name, app, natnet)


def _decode_text(payload: bytes) -> str:
    return payload.split(b"\0", 1)[0].decode("utf-8", "replace")


def split_header(datagram: bytes | bytearray | memoryview) -> tuple[int, bytes]:
    """Message id and payload of one datagram (the payload as long as its size field says)."""
    buf = bytes(datagram)
    if len(buf) < HEADER.size:
        raise NatNetError(f"datagram of {len(buf)} bytes is shorter than the NatNet header")
    message_id, size = HEADER.unpack_from(buf)
    if HEADER.size + size > len(buf):
        raise NatNetError(
            f"message {message_id} declares {size} payload bytes but the datagram has "
            f"{len(buf) - HEADER.size}"
        )
    return message_id, buf[HEADER.size : HEADER.size + size]


def decode(datagram: bytes | bytearray | memoryview, version: Version | None) -> Message:
    """Decode one datagram. Frames and model definitions need the bitstream ``version``."""
    buf = datagram if isinstance(datagram, bytes) else bytes(datagram)
    if version is not None and len(buf) >= 4 and buf[0] == MessageId.FRAMEOFDATA and not buf[1]:
        return _decode_frame_datagram(buf, version)  # the hot path: no payload copy
    message_id, payload = split_header(buf)
    if message_id in (MessageId.FRAMEOFDATA, MessageId.MODELDEF) and version is None:
        raise NatNetError("frame or model definitions before the bitstream version is known")
    try:
        return _decode_payload(message_id, payload, version)
    except NatNetError:
        raise
    except (struct.error, ValueError, IndexError, OverflowError) as exc:
        raise NatNetError(f"malformed NatNet message {message_id}: {exc}") from None


def _decode_frame_datagram(buf: bytes, version: Version) -> FrameOfData:
    (size,) = _U16.unpack_from(buf, 2)
    if 4 + size > len(buf):
        raise NatNetError(
            f"message 7 declares {size} payload bytes but the datagram has {len(buf) - 4}"
        )
    try:
        frame, _ = _decode_frame(buf, 4, 4 + size, frame_layout(version))
    except NatNetError:
        raise
    except (struct.error, ValueError, IndexError, OverflowError) as exc:  # safety net
        raise NatNetError(f"malformed NatNet {version} frame: {exc}") from None
    if frame.skipped_bytes:
        _SkipLog.note(f"frame {frame.frame_number}", frame.skipped_bytes)
    return frame


def _decode_payload(message_id: int, payload: bytes, version: Version | None) -> Message:
    if message_id == MessageId.FRAMEOFDATA:
        assert version is not None
        return decode_frame(payload, version)
    if message_id == MessageId.MODELDEF:
        assert version is not None
        return decode_model_definitions(payload, version)
    if message_id == MessageId.SERVERINFO:
        return _decode_server_info(payload)
    if message_id in (MessageId.CONNECT, MessageId.DISCOVERY):
        return _decode_sender(message_id, payload)
    if message_id == MessageId.REQUEST:
        return Request(_decode_text(payload))
    if message_id == MessageId.RESPONSE:
        return Response(payload)
    if message_id == MessageId.MESSAGESTRING:
        return MessageString(_decode_text(payload))
    if message_id == MessageId.ECHOREQUEST:
        return EchoRequest(int(_Cursor(payload).take(_U64, "echo request")[0]))
    if message_id == MessageId.ECHORESPONSE:
        echoed, ticks = _Cursor(payload).take(_U64_PAIR, "echo response")
        return EchoResponse(int(echoed), int(ticks))
    if message_id in _BARE_IDS:
        return Bare(message_id)
    return UnknownMessage(message_id, payload)


def encode_payload(message: Message, version: Version | None = None) -> bytes:
    """The payload bytes of ``message`` (frames and model definitions need ``version``)."""
    if isinstance(message, FrameOfData | ModelDefinitions):
        if version is None:
            raise NatNetError("encoding a frame or model definitions needs a bitstream version")
        if isinstance(message, FrameOfData):
            return encode_frame(message, version)
        return encode_model_definitions(message, version)
    if isinstance(message, SenderInfo):
        name = message.name.encode("utf-8")[: _NAME_FIELD - 1]
        return (
            name.ljust(_NAME_FIELD, b"\0")
            + bytes(message.app_version)
            + bytes(message.natnet_version)
        )
    if isinstance(message, ServerInfo):
        head = (
            message.app_name.encode("utf-8")[: _NAME_FIELD - 1].ljust(_NAME_FIELD, b"\0")
            + bytes(message.app_version)
            + bytes(message.natnet_version)
        )
        if message.natnet_version < (3, 0):
            return head
        group = bytes(int(p) for p in (message.multicast_group or "0.0.0.0").split("."))
        return head + _SERVER_INFO_3.pack(
            message.clock_frequency or 0,
            message.data_port or 0,
            int(bool(message.is_multicast)),
            group,
        )
    if isinstance(message, Request):
        return _cstring_bytes(message.command)
    if isinstance(message, Response):
        return message.payload
    if isinstance(message, MessageString):
        return _cstring_bytes(message.text)
    if isinstance(message, EchoRequest):
        return _U64.pack(message.client_timestamp)
    if isinstance(message, EchoResponse):
        return _U64_PAIR.pack(message.client_timestamp, message.server_ticks)
    if isinstance(message, Bare):
        return b""
    if isinstance(message, UnknownMessage):
        return message.payload
    raise NatNetError(f"cannot encode {type(message).__name__}")


def encode(message: Message, version: Version | None = None) -> bytes:
    """One datagram: header and payload."""
    try:
        payload = encode_payload(message, version)
    except struct.error as exc:
        raise NatNetError(f"value out of range for {type(message).__name__}: {exc}") from None
    if len(payload) > MAX_PAYLOAD:
        raise NatNetError(f"{type(message).__name__} of {len(payload)} bytes exceeds 64 KiB")
    return HEADER.pack(message.message_id, len(payload)) + payload


def infer_frame_version(payload: bytes, candidates: Sequence[Version] | None = None) -> Version:
    """The newest bitstream whose frame layout uses exactly the bytes of ``payload``.

    For a lone frame with no server info to say the version (``mocapbench decode`` of a .bin).
    Layouts that end in Motive's zero end-of-data tag are preferred: without that rule a 2.6
    frame (float32 timestamp + tag) would read as a 2.7 frame (float64 timestamp, no tag).
    """
    fits: list[tuple[Version, bool]] = []
    for version in candidates or _INFERENCE_ORDER:
        try:
            frame, used = decode_frame_exact(payload, version)
        except NatNetError:
            continue
        if used == len(payload) and not frame.skipped_bytes:
            fits.append((version, frame.end_of_data_tag == 0))
    for version, tagged in fits:
        if tagged:
            return version
    if fits:
        return fits[0][0]
    raise NatNetError("no NatNet bitstream version (2.5 to 4.1) fits this frame")


_INFERENCE_ORDER = (
    Version(4, 1),
    Version(4, 0),
    Version(3, 0),
    Version(2, 11),
    Version(2, 9),
    Version(2, 7),
    Version(2, 6),
    Version(2, 5),
)
