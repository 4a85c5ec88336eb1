"""QTM RT protocol codec (little-endian port, protocol 1.25): packets <-> values, no sockets.

Every packet is ``<II`` size (including this 8-byte header) and type, then the body. Text
bodies (command, error, XML) are NUL-terminated. A data body is ``<qII`` timestamp (µs),
frame number, component count, then components, each ``<II`` size (including its header)
and type. This codec decodes the 6D (5), 6D residual (11) and skeleton (18) components; any
other component is kept as raw bytes, skipped by its size. Layouts as Qualisys' own clients
read them (qtm-rt ``packet.py``, the C++ SDK ``RTPacket.cpp``); 6D rotation matrices are sent
column by column.

Only :class:`QtmDecodeError` escapes :func:`decode_packet`, :func:`decode_data` and
:class:`PacketSplitter`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, TypeVar

import numpy as np

from mocapbench.motion.errors import DecodeError

PACKET_HEADER = struct.Struct("<II")
DATA_HEADER = struct.Struct("<qII")
COMPONENT_HEADER = struct.Struct("<II")
SIX_D_HEADER = struct.Struct("<iHH")  # body count, 2D drop rate, 2D out-of-sync rate
COUNT = struct.Struct("<i")
# a sanity bound for a stream we cannot resynchronise: far above any skeleton/6D packet
MAX_PACKET_SIZE = 64 * 1024 * 1024

BODY_6D = np.dtype([("position", "<f4", 3), ("rotation", "<f4", 9)])
BODY_6D_RESIDUAL = np.dtype([("position", "<f4", 3), ("rotation", "<f4", 9), ("residual", "<f4")])
SEGMENT = np.dtype([("id", "<u4"), ("position", "<f4", 3), ("rotation", "<f4", 4)])


class QtmDecodeError(DecodeError):
    """Bytes that are not a well-formed QTM RT packet (the message says what is wrong)."""


class StreamDesyncError(QtmDecodeError):
    """A packet header in a TCP stream that cannot be right; ``packets`` are the whole packets
    that came before it in the same call."""

    def __init__(self, message: str, packets: list[Packet]) -> None:
        super().__init__(message)
        self.packets = packets


class PacketType(IntEnum):
    ERROR = 0
    COMMAND = 1
    XML = 2
    DATA = 3
    NO_MORE_DATA = 4
    C3D_FILE = 5
    EVENT = 6
    DISCOVER = 7
    QTM_FILE = 8


class ComponentType(IntEnum):
    MARKERS_3D = 1
    MARKERS_3D_NO_LABELS = 2
    ANALOG = 3
    FORCE = 4
    SIX_D = 5
    SIX_D_EULER = 6
    MARKERS_2D = 7
    MARKERS_2D_LINEARIZED = 8
    MARKERS_3D_RESIDUAL = 9
    MARKERS_3D_NO_LABELS_RESIDUAL = 10
    SIX_D_RESIDUAL = 11
    SIX_D_EULER_RESIDUAL = 12
    ANALOG_SINGLE = 13
    IMAGE = 14
    FORCE_SINGLE = 15
    GAZE_VECTOR = 16
    TIMECODE = 17
    SKELETON = 18
    EYE_TRACKER = 19


class QtmEvent(IntEnum):
    CONNECTED = 1
    CONNECTION_CLOSED = 2
    CAPTURE_STARTED = 3
    CAPTURE_STOPPED = 4
    CALIBRATION_STARTED = 6
    CALIBRATION_STOPPED = 7
    RT_FROM_FILE_STARTED = 8
    RT_FROM_FILE_STOPPED = 9
    WAITING_FOR_TRIGGER = 10
    CAMERA_SETTINGS_CHANGED = 11
    QTM_SHUTTING_DOWN = 12
    CAPTURE_SAVED = 13


@dataclass(frozen=True)
class Packet:
    type: int  # a PacketType value; unknown types are kept, not rejected
    body: bytes


@dataclass(frozen=True, eq=False)
class SixDComponent:
    """Rigid bodies in QTM order (index = position in the 6D parameters' body list).

    ``positions`` (N, 3) mm, ``rotations`` (N, 3, 3) matrices, ``residuals`` (N,) mm or None
    for the plain 6D component. A body that is not tracked is NaN.
    """

    positions: np.ndarray
    rotations: np.ndarray
    residuals: np.ndarray | None = None
    drop_rate: int = 0
    out_of_sync_rate: int = 0

    @property
    def type(self) -> ComponentType:
        return ComponentType.SIX_D if self.residuals is None else ComponentType.SIX_D_RESIDUAL


@dataclass(frozen=True, eq=False)
class SkeletonSegments:
    """One skeleton's segments: ``ids`` (S,), ``positions`` (S, 3) mm, ``rotations`` (S, 4)
    quaternions scalar-last, global or relative to the parent segment as requested."""

    ids: np.ndarray
    positions: np.ndarray
    rotations: np.ndarray


@dataclass(frozen=True, eq=False)
class SkeletonComponent:
    skeletons: tuple[SkeletonSegments, ...]

    type = ComponentType.SKELETON


@dataclass(frozen=True)
class RawComponent:
    """A component this codec does not decode, kept as its payload bytes."""

    type: int
    payload: bytes


Component = SixDComponent | SkeletonComponent | RawComponent
ComponentKind = TypeVar("ComponentKind", SixDComponent, SkeletonComponent, RawComponent)


@dataclass(frozen=True, eq=False)
class DataPacket:
    timestamp_us: int
    frame_number: int
    components: tuple[Component, ...]

    def first(self, kind: type[ComponentKind], *types: int) -> ComponentKind | None:
        """The first component of class ``kind`` (and, if given, one of ``types``)."""
        for component in self.components:
            if isinstance(component, kind) and (not types or int(component.type) in types):
                return component
        return None


# -- packets ------------------------------------------------------------------------------


def encode_packet(packet_type: int, body: bytes) -> bytes:
    return PACKET_HEADER.pack(PACKET_HEADER.size + len(body), packet_type) + body


def encode_text(packet_type: int, text: str) -> bytes:
    """A command, error or XML packet: the text and its terminating NUL."""
    return encode_packet(packet_type, text.encode("utf-8") + b"\0")


def decode_text(body: bytes) -> str:
    """The text of a command, error or XML body (the trailing NUL is optional)."""
    if body.endswith(b"\0"):
        body = body[:-1]
    try:
        return body.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise QtmDecodeError(
            f"text packet is not UTF-8 ({exc.reason} at byte {exc.start})"
        ) from None


def encode_event(event: int) -> bytes:
    return encode_packet(PacketType.EVENT, bytes([event]))


def decode_event(body: bytes) -> int:
    if len(body) != 1:
        raise QtmDecodeError(f"event packet has {len(body)} body bytes, expected 1")
    return body[0]


def _header(data: bytes | bytearray | memoryview, offset: int = 0) -> tuple[int, int]:
    size, packet_type = PACKET_HEADER.unpack_from(data, offset)
    if size < PACKET_HEADER.size:
        raise QtmDecodeError(f"packet size {size} is smaller than its 8-byte header")
    if size > MAX_PACKET_SIZE:
        raise QtmDecodeError(f"packet size {size} is beyond {MAX_PACKET_SIZE} bytes")
    return size, packet_type


def decode_packet(data: bytes) -> Packet:
    """Exactly one packet (e.g. one UDP datagram)."""
    if len(data) < PACKET_HEADER.size:
        raise QtmDecodeError(f"{len(data)} bytes is shorter than a packet header")
    size, packet_type = _header(data)
    if size != len(data):
        raise QtmDecodeError(f"packet header says {size} bytes but {len(data)} arrived")
    return Packet(packet_type, bytes(data[PACKET_HEADER.size :]))


class PacketSplitter:
    """Cuts a TCP byte stream into packets. A bad header means the stream cannot be
    resynchronised: it raises StreamDesyncError (with the good packets before it) and the
    connection should be dropped."""

    def __init__(self) -> None:
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[Packet]:
        buffer = self._buffer
        buffer += data
        packets: list[Packet] = []
        offset = 0
        while len(buffer) - offset >= PACKET_HEADER.size:
            try:
                size, packet_type = _header(buffer, offset)
            except QtmDecodeError as exc:
                del buffer[:]
                raise StreamDesyncError(str(exc), packets) from None
            if len(buffer) - offset < size:
                break
            packets.append(
                Packet(packet_type, bytes(buffer[offset + PACKET_HEADER.size : offset + size]))
            )
            offset += size
        del buffer[:offset]
        return packets

    @property
    def pending(self) -> int:
        """Bytes of an incomplete packet held back."""
        return len(self._buffer)


# -- data packets -------------------------------------------------------------------------


# A signalling-NaN float32 (any NaN bit pattern may arrive) becomes a quiet NaN in float64, the
# "not measured" it stands for; numpy's "invalid value encountered in cast" warning is noise
# there, and under -W error it would escape the decoder as a RuntimeWarning.
def _quiet_nan_casts() -> np.errstate:
    return np.errstate(invalid="ignore")


def _records(payload: memoryview, offset: int, count: int, dtype: np.dtype, what: str) -> Any:
    if count < 0:
        raise QtmDecodeError(f"{what}: negative count {count}")
    end = offset + count * dtype.itemsize
    if end > len(payload):
        raise QtmDecodeError(
            f"{what}: {count} records need {end - offset} bytes, {len(payload) - offset} left"
        )
    return np.frombuffer(payload, dtype=dtype, count=count, offset=offset), end


def _decode_six_d(payload: memoryview, with_residual: bool) -> SixDComponent:
    if len(payload) < SIX_D_HEADER.size:
        raise QtmDecodeError("6D component shorter than its header")
    count, drop, out_of_sync = SIX_D_HEADER.unpack_from(payload)
    dtype = BODY_6D_RESIDUAL if with_residual else BODY_6D
    bodies, _ = _records(payload, SIX_D_HEADER.size, count, dtype, "6D component")
    with _quiet_nan_casts():
        positions = bodies["position"].astype(np.float64)
        # column by column on the wire: reshaped row-wise it is the transpose
        rotations = bodies["rotation"].astype(np.float64).reshape(-1, 3, 3).transpose(0, 2, 1)
        residuals = bodies["residual"].astype(np.float64) if with_residual else None
    return SixDComponent(positions, rotations, residuals, drop, out_of_sync)


def _decode_skeletons(payload: memoryview) -> SkeletonComponent:
    if len(payload) < COUNT.size:
        raise QtmDecodeError("skeleton component shorter than its count")
    (count,) = COUNT.unpack_from(payload)
    if count < 0:
        raise QtmDecodeError(f"skeleton component: negative skeleton count {count}")
    offset = COUNT.size
    skeletons = []
    for index in range(count):
        if offset + COUNT.size > len(payload):
            raise QtmDecodeError(f"skeleton {index}: segment count beyond the component")
        (n_segments,) = COUNT.unpack_from(payload, offset)
        segments, offset = _records(
            payload, offset + COUNT.size, n_segments, SEGMENT, f"skeleton {index}"
        )
        with _quiet_nan_casts():
            skeletons.append(
                SkeletonSegments(
                    segments["id"].astype(np.int64),
                    segments["position"].astype(np.float64),
                    segments["rotation"].astype(np.float64),
                )
            )
    return SkeletonComponent(tuple(skeletons))


def decode_data(body: bytes) -> DataPacket:
    """The body of a data packet (type 3)."""
    view = memoryview(body)
    if len(view) < DATA_HEADER.size:
        raise QtmDecodeError(f"data packet body of {len(view)} bytes is shorter than its header")
    timestamp, frame_number, n_components = DATA_HEADER.unpack_from(view)
    offset = DATA_HEADER.size
    components: list[Component] = []
    for index in range(n_components):
        if offset + COMPONENT_HEADER.size > len(view):
            raise QtmDecodeError(
                f"component {index} of {n_components} starts beyond the end of the packet"
            )
        size, kind = COMPONENT_HEADER.unpack_from(view, offset)
        if size < COMPONENT_HEADER.size or offset + size > len(view):
            raise QtmDecodeError(
                f"component {index} (type {kind}) has size {size}, "
                f"{len(view) - offset} bytes left in the packet"
            )
        payload = view[offset + COMPONENT_HEADER.size : offset + size]
        if kind == ComponentType.SIX_D:
            components.append(_decode_six_d(payload, with_residual=False))
        elif kind == ComponentType.SIX_D_RESIDUAL:
            components.append(_decode_six_d(payload, with_residual=True))
        elif kind == ComponentType.SKELETON:
            components.append(_decode_skeletons(payload))
        else:
            components.append(RawComponent(kind, bytes(payload)))
        offset += size
    return DataPacket(timestamp, frame_number, tuple(components))


def _encode_six_d(component: SixDComponent) -> bytes:
    with_residual = component.residuals is not None
    positions = np.asarray(component.positions, dtype=np.float64).reshape(-1, 3)
    bodies = np.zeros(len(positions), dtype=BODY_6D_RESIDUAL if with_residual else BODY_6D)
    bodies["position"] = positions
    rotations = np.asarray(component.rotations, dtype=np.float64).reshape(-1, 3, 3)
    bodies["rotation"] = rotations.transpose(0, 2, 1).reshape(-1, 9)
    if component.residuals is not None:
        bodies["residual"] = component.residuals
    header = SIX_D_HEADER.pack(len(bodies), component.drop_rate, component.out_of_sync_rate)
    return header + bodies.tobytes()


def _encode_skeletons(component: SkeletonComponent) -> bytes:
    parts = [COUNT.pack(len(component.skeletons))]
    for skeleton in component.skeletons:
        segments = np.zeros(len(skeleton.ids), dtype=SEGMENT)
        segments["id"] = skeleton.ids
        segments["position"] = skeleton.positions
        segments["rotation"] = skeleton.rotations
        parts.append(COUNT.pack(len(segments)))
        parts.append(segments.tobytes())
    return b"".join(parts)


def encode_component(component: Component) -> bytes:
    if isinstance(component, SixDComponent):
        payload = _encode_six_d(component)
    elif isinstance(component, SkeletonComponent):
        payload = _encode_skeletons(component)
    else:
        payload = component.payload
    return COMPONENT_HEADER.pack(COMPONENT_HEADER.size + len(payload), component.type) + payload


def encode_data(packet: DataPacket) -> bytes:
    """A whole data packet (header included)."""
    body = DATA_HEADER.pack(packet.timestamp_us, packet.frame_number, len(packet.components))
    body += b"".join(encode_component(c) for c in packet.components)
    return encode_packet(PacketType.DATA, body)
