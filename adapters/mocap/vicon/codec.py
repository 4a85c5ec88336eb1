"""Vicon DataStream ("CGStream") over TCP: bytes <-> typed objects (pure, no sockets).

Layout as Vicon's published DataStream SDK 1.11 sources define it (ViconCGStream/*.h,
StreamCommon/Buffer*.h; see ../shared/research/protocols.md §3):

* A packet is ``uint32 0x1a2b0001`` ("Objects"), ``uint32 length``, then ``length`` bytes of
  objects; each object is ``uint32 type``, ``uint32 length``, payload. Both directions.
* Values are packed, little-endian (the SDK memcpy's PODs on x86; no padding).
  A string is ``uint32 n`` + n bytes; a vector/set/map is ``uint32 n`` + n items; bool is
  one byte; fixed arrays (``double[3]``) have no count.
* Units as sent: millimetres, rotation matrices row-major, frame period in ticks of a
  135 MHz clock, latencies in seconds.

Like the SDK's reader, an object longer than its known fields is accepted (newer servers may
append fields) and an unknown object type is kept as :class:`UnknownObject`, so a newer server
still decodes. Anything else that does not fit raises :class:`ViconDecodeError` and only that.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt

from mocapbench.motion.errors import DecodeError

PACKET_ID = 0x1A2B0001
HEADER = struct.Struct("<II")
TICKS_PER_SECOND = 135_000_000  # StreamInfo.m_FramePeriod: "ticks per frame on a 135Mhz clock"
MAX_PACKET_BYTES = 64 * 1024 * 1024  # far above any mocap frame; guards against a garbage length

FloatArray = npt.NDArray[np.float64]
UIntArray = npt.NDArray[np.uint32]


class ViconDecodeError(DecodeError):
    """Bytes that are not a valid DataStream packet (the cause is in the message)."""


class ObjectType(IntEnum):
    """Object type ids (ViconCGStream/Enum.h); the ones this codec reads and writes."""

    STREAM_INFO = 1
    SUBJECT_INFO = 2
    FRAME_INFO = 5
    LABELED_RECONS = 6
    UNLABELED_RECONS = 7
    LOCAL_SEGMENTS = 8
    GLOBAL_SEGMENTS = 9
    TIMECODE = 23
    LATENCY_INFO = 26
    SUBJECT_TOPOLOGY = 28
    FRAME_RATE_INFO = 39
    PING = 42
    # client -> server
    OBJECT_ENUMS = 100001
    REQUEST_FRAME = 100002
    KEEP_ALIVE = 100003
    CONTENTS = 100004
    REQUEST_NEXT_FRAME = 100008


# --------------------------------------------------------------------------- reading


class _Reader:
    """Bounds-checked little-endian reads from one object's payload."""

    __slots__ = ("data", "end", "pos")

    def __init__(self, data: bytes | memoryview, start: int, end: int) -> None:
        self.data = data
        self.pos = start
        self.end = end

    def take(self, n: int, what: str) -> int:
        start = self.pos
        if n < 0 or start + n > self.end:
            raise ViconDecodeError(f"{what}: needs {n} bytes, {self.end - start} left")
        self.pos = start + n
        return start

    def unpack(self, fmt: struct.Struct, what: str) -> tuple[Any, ...]:
        return fmt.unpack_from(self.data, self.take(fmt.size, what))

    def u32(self, what: str) -> int:
        return int(_U32.unpack_from(self.data, self.take(4, what))[0])

    def count(self, item_size: int, what: str) -> int:
        n = self.u32(f"{what} count")
        if n * item_size > self.end - self.pos:
            raise ViconDecodeError(f"{what}: {n} items cannot fit in {self.end - self.pos} bytes")
        return n

    def string(self, what: str) -> str:
        n = self.u32(f"{what} length")
        start = self.take(n, what)
        return bytes(self.data[start : start + n]).decode("utf-8", errors="replace")

    def records(self, dtype: np.dtype, what: str) -> np.ndarray:
        n = self.count(dtype.itemsize, what)
        start = self.take(n * dtype.itemsize, what)
        return np.frombuffer(self.data, dtype=dtype, count=n, offset=start).copy()


_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_I64 = struct.Struct("<q")
_F64 = struct.Struct("<d")
_BOOL = struct.Struct("<?")
_SEGMENT_HEAD = struct.Struct("<II6f")  # parent id, segment id, bounds (float[6])
_ATTACHMENT = struct.Struct("<II")
_TIMECODE = struct.Struct("<BBBBHHIIB")  # order as VTimecode::Read (standard before user bits)

SEGMENT_DTYPE = np.dtype([("id", "<u4"), ("translation", "<f8", 3), ("rotation", "<f8", 9)])
LABELED_DTYPE = np.dtype(
    [
        ("subject_id", "<u4"),
        ("marker_id", "<u4"),
        ("radius", "<f8"),
        ("position", "<f8", 3),
        ("covariance", "<f8", 9),
        ("trajectory_id", "<u4"),
    ]
)
UNLABELED_DTYPE = np.dtype(
    [
        ("radius", "<f8"),
        ("position", "<f8", 3),
        ("covariance", "<f8", 9),
        ("trajectory_id", "<u4"),
    ]
)


# --------------------------------------------------------------------------- objects


class VObject:
    """One typed object of a packet."""

    type_id: ClassVar[int]

    def write(self, out: bytearray) -> None:
        raise NotImplementedError

    @classmethod
    def read(cls, r: _Reader) -> VObject:
        raise NotImplementedError


def _write_string(out: bytearray, text: str) -> None:
    raw = text.encode("utf-8")
    out += _U32.pack(len(raw))
    out += raw


@dataclass(frozen=True, slots=True)
class StreamInfo(VObject):
    """The stream's frame period in 135 MHz ticks."""

    type_id: ClassVar[int] = ObjectType.STREAM_INFO
    frame_period_ticks: int

    @property
    def rate_hz(self) -> float:
        return TICKS_PER_SECOND / self.frame_period_ticks if self.frame_period_ticks > 0 else 0.0

    @classmethod
    def for_rate(cls, rate_hz: float) -> StreamInfo:
        return cls(round(TICKS_PER_SECOND / rate_hz))

    def write(self, out: bytearray) -> None:
        out += _I64.pack(self.frame_period_ticks)

    @classmethod
    def read(cls, r: _Reader) -> StreamInfo:
        (period,) = r.unpack(_I64, "StreamInfo")
        return cls(int(period))


@dataclass(frozen=True, slots=True)
class SubjectSegment:
    """A segment of a subject: ``parent_id`` 0 for the root (the SDK's convention)."""

    parent_id: int
    segment_id: int
    name: str
    bounds: tuple[float, float, float, float, float, float] = (0.0,) * 6


@dataclass(frozen=True, slots=True)
class SubjectMarker:
    marker_id: int
    name: str


@dataclass(frozen=True, slots=True)
class SubjectInfo(VObject):
    """A subject's name, segment tree and markers (marker -> segment attachments)."""

    type_id: ClassVar[int] = ObjectType.SUBJECT_INFO
    subject_id: int
    name: str
    segments: tuple[SubjectSegment, ...]
    markers: tuple[SubjectMarker, ...] = ()
    attachments: tuple[tuple[int, int], ...] = ()  # (marker id, segment id)

    def write(self, out: bytearray) -> None:
        out += _U32.pack(self.subject_id)
        _write_string(out, self.name)
        out += _U32.pack(len(self.segments))
        for seg in self.segments:
            out += _SEGMENT_HEAD.pack(seg.parent_id, seg.segment_id, *seg.bounds)
            _write_string(out, seg.name)
        out += _U32.pack(len(self.markers))
        for marker in self.markers:
            out += _U32.pack(marker.marker_id)
            _write_string(out, marker.name)
        out += _U32.pack(len(self.attachments))
        for marker_id, segment_id in self.attachments:
            out += _ATTACHMENT.pack(marker_id, segment_id)

    @classmethod
    def read(cls, r: _Reader) -> SubjectInfo:
        subject_id = r.u32("SubjectInfo subject id")
        name = r.string("subject name")
        segments = []
        for _ in range(r.count(_SEGMENT_HEAD.size + 4, "segments")):
            parent, seg_id, *bounds = r.unpack(_SEGMENT_HEAD, "segment")
            segments.append(
                SubjectSegment(int(parent), int(seg_id), r.string("segment name"), tuple(bounds))
            )
        markers = []
        for _ in range(r.count(8, "markers")):
            marker_id = r.u32("marker id")
            markers.append(SubjectMarker(marker_id, r.string("marker name")))
        attachments = []
        for _ in range(r.count(_ATTACHMENT.size, "attachments")):
            attachment_marker, seg_id = r.unpack(_ATTACHMENT, "attachment")
            attachments.append((int(attachment_marker), int(seg_id)))
        return cls(subject_id, name, tuple(segments), tuple(markers), tuple(attachments))


@dataclass(frozen=True, slots=True, eq=False)
class _SegmentPoses(VObject):
    """Per-subject segment poses: ids (N,), translation (N,3) mm, rotation (N,3,3) row-major.
    A segment that is not in the list is occluded in this frame (as the SDK reads it)."""

    subject_id: int
    segment_ids: UIntArray
    translation: FloatArray
    rotation: FloatArray

    @classmethod
    def from_arrays(
        cls,
        subject_id: int,
        ids: npt.ArrayLike,
        translation: npt.ArrayLike,
        rotation: npt.ArrayLike,
    ) -> _SegmentPoses:
        ids = np.asarray(ids, dtype=np.uint32).reshape(-1)
        return cls(
            subject_id,
            ids,
            np.asarray(translation, dtype=np.float64).reshape(len(ids), 3),
            np.asarray(rotation, dtype=np.float64).reshape(len(ids), 3, 3),
        )

    def write(self, out: bytearray) -> None:
        rows = np.empty(len(self.segment_ids), SEGMENT_DTYPE)
        rows["id"] = self.segment_ids
        rows["translation"] = self.translation
        rows["rotation"] = self.rotation.reshape(-1, 9)
        out += _U32.pack(self.subject_id)
        out += _U32.pack(len(rows))
        out += rows.tobytes()

    @classmethod
    def read(cls, r: _Reader) -> _SegmentPoses:
        subject_id = r.u32("subject id")
        rows = r.records(SEGMENT_DTYPE, "segments")
        return cls(
            subject_id,
            rows["id"],
            rows["translation"],
            rows["rotation"].reshape(-1, 3, 3),
        )

    def same_as(self, other: _SegmentPoses) -> bool:
        return (
            type(self) is type(other)
            and self.subject_id == other.subject_id
            and np.array_equal(self.segment_ids, other.segment_ids)
            and np.array_equal(self.translation, other.translation)
            and np.array_equal(self.rotation, other.rotation)
        )


@dataclass(frozen=True, slots=True, eq=False)
class GlobalSegments(_SegmentPoses):
    """Segment poses in the world frame."""

    type_id: ClassVar[int] = ObjectType.GLOBAL_SEGMENTS


@dataclass(frozen=True, slots=True, eq=False)
class LocalSegments(_SegmentPoses):
    """Segment poses relative to the parent segment (the root: relative to the world)."""

    type_id: ClassVar[int] = ObjectType.LOCAL_SEGMENTS


@dataclass(frozen=True, slots=True, eq=False)
class SubjectTopology(_SegmentPoses):
    """Static per-segment offsets from the parent (the subject's rest pose)."""

    type_id: ClassVar[int] = ObjectType.SUBJECT_TOPOLOGY


@dataclass(frozen=True, slots=True)
class FrameInfo(VObject):
    """``m_FrameID``, counted from 0 on the wire. The SDK's ``GetFrameNumber`` (and so Nexus,
    Shogun and every SDK client) reports it plus one: see :func:`sdk_frame_number`."""

    type_id: ClassVar[int] = ObjectType.FRAME_INFO
    frame_number: int

    def write(self, out: bytearray) -> None:
        out += _U32.pack(self.frame_number)

    @classmethod
    def read(cls, r: _Reader) -> FrameInfo:
        return cls(r.u32("FrameInfo"))


def sdk_frame_number(frame_id: int) -> int:
    """The frame number Vicon's SDK reports for wire ``m_FrameID`` (CoreClient.cpp:
    ``o_rFrameNumber = m_LatestFrame.m_Frame.m_FrameID + 1``); the frame's time stays
    ``m_FrameID`` frame periods."""
    return frame_id + 1


def wire_frame_id(frame_number: int) -> int:
    """The ``m_FrameID`` that the SDK reports as ``frame_number``."""
    return frame_number - 1


@dataclass(frozen=True, slots=True)
class Timecode(VObject):
    """SMPTE timecode; ``standard`` 0 PAL, 1 NTSC, 2 NTSC drop, 3 film, 4 NTSC film, 5 ATSC,
    0xFFFFFFFF none."""

    type_id: ClassVar[int] = ObjectType.TIMECODE
    hours: int
    minutes: int
    seconds: int
    frames: int
    subframe: int = 0
    subframes_per_frame: int = 1
    standard: int = 0
    user_bits: int = 0
    field_flag: int = 0

    def write(self, out: bytearray) -> None:
        out += _TIMECODE.pack(
            self.hours,
            self.minutes,
            self.seconds,
            self.frames,
            self.subframe,
            self.subframes_per_frame,
            self.standard,
            self.user_bits,
            self.field_flag,
        )

    @classmethod
    def read(cls, r: _Reader) -> Timecode:
        return cls(*r.unpack(_TIMECODE, "Timecode"))


@dataclass(frozen=True, slots=True)
class LatencyInfo(VObject):
    """Named latency samples in seconds; the SDK's total latency is their sum."""

    type_id: ClassVar[int] = ObjectType.LATENCY_INFO
    samples: tuple[tuple[str, float], ...]

    @property
    def total_s(self) -> float:
        return float(sum(value for _, value in self.samples))

    def write(self, out: bytearray) -> None:
        out += _U32.pack(len(self.samples))
        for name, value in self.samples:
            _write_string(out, name)
            out += _F64.pack(value)

    @classmethod
    def read(cls, r: _Reader) -> LatencyInfo:
        samples = []
        for _ in range(r.count(12, "latency samples")):
            name = r.string("latency sample name")
            (value,) = r.unpack(_F64, "latency sample")
            samples.append((name, float(value)))
        return cls(tuple(samples))


@dataclass(frozen=True, slots=True)
class FrameRateInfo(VObject):
    """Named frame rates in Hz (a std::map, so sent sorted by name)."""

    type_id: ClassVar[int] = ObjectType.FRAME_RATE_INFO
    rates: tuple[tuple[str, float], ...]

    def write(self, out: bytearray) -> None:
        out += _U32.pack(len(self.rates))
        for name, value in sorted(self.rates):
            _write_string(out, name)
            out += _F64.pack(value)

    @classmethod
    def read(cls, r: _Reader) -> FrameRateInfo:
        return cls(LatencyInfo.read(r).samples)  # same layout: map<string, double>


@dataclass(frozen=True, slots=True, eq=False)
class _Recons(VObject):
    records: np.ndarray
    dtype: ClassVar[np.dtype]

    def write(self, out: bytearray) -> None:
        rows = np.asarray(self.records, dtype=self.dtype)
        out += _U32.pack(len(rows))
        out += rows.tobytes()

    @classmethod
    def read(cls, r: _Reader) -> _Recons:
        return cls(r.records(cls.dtype, "reconstructions"))

    def same_as(self, other: _Recons) -> bool:
        return type(self) is type(other) and self.records.tobytes() == other.records.tobytes()


@dataclass(frozen=True, slots=True, eq=False)
class LabeledRecons(_Recons):
    """Labelled markers: rows of LABELED_DTYPE (subject, marker id, radius, position mm, ...)."""

    type_id: ClassVar[int] = ObjectType.LABELED_RECONS
    dtype: ClassVar[np.dtype] = LABELED_DTYPE


@dataclass(frozen=True, slots=True, eq=False)
class UnlabeledRecons(_Recons):
    """Unlabelled markers: rows of UNLABELED_DTYPE (radius, position mm, covariance, id)."""

    type_id: ClassVar[int] = ObjectType.UNLABELED_RECONS
    dtype: ClassVar[np.dtype] = UNLABELED_DTYPE


@dataclass(frozen=True, slots=True)
class ObjectEnums(VObject):
    """Server -> client first: the types it can send; client -> server: the types it wants."""

    type_id: ClassVar[int] = ObjectType.OBJECT_ENUMS
    enums: frozenset[int]

    def write(self, out: bytearray) -> None:
        out += _U32.pack(len(self.enums))
        for value in sorted(self.enums):  # a std::set: ascending
            out += _U32.pack(value)

    @classmethod
    def read(cls, r: _Reader) -> ObjectEnums:
        n = r.count(4, "enums")
        start = r.take(4 * n, "enums")
        return cls(frozenset(struct.unpack_from(f"<{n}I", r.data, start)))


@dataclass(frozen=True, slots=True)
class Contents(VObject):
    """Heads a frame packet: ``table`` maps each type to a value (we send the object count;
    unverified what Vicon's servers put there), ``unchanged`` lists static types not resent."""

    type_id: ClassVar[int] = ObjectType.CONTENTS
    table: tuple[tuple[int, int], ...] = ()
    unchanged: frozenset[int] = field(default_factory=frozenset)

    def write(self, out: bytearray) -> None:
        out += _U32.pack(len(self.table))
        for key, value in sorted(self.table):
            out += _ATTACHMENT.pack(key, value)
        ObjectEnums(self.unchanged).write(out)

    @classmethod
    def read(cls, r: _Reader) -> Contents:
        table = []
        for _ in range(r.count(8, "contents table")):
            key, value = r.unpack(_ATTACHMENT, "contents entry")
            table.append((int(key), int(value)))
        return cls(tuple(table), ObjectEnums.read(r).enums)


@dataclass(frozen=True, slots=True)
class RequestFrame(VObject):
    """``streaming`` True: server push from now on; False: one frame now (client pull)."""

    type_id: ClassVar[int] = ObjectType.REQUEST_FRAME
    streaming: bool

    def write(self, out: bytearray) -> None:
        out += _BOOL.pack(self.streaming)

    @classmethod
    def read(cls, r: _Reader) -> RequestFrame:
        return cls(r.data[r.take(1, "RequestFrame")] != 0)


@dataclass(frozen=True, slots=True)
class RequestNextFrame(VObject):
    """Client pull with pre-fetch: send the next ``count`` frames as they are captured."""

    type_id: ClassVar[int] = ObjectType.REQUEST_NEXT_FRAME
    count: int = 1

    def write(self, out: bytearray) -> None:
        out += _U32.pack(self.count)

    @classmethod
    def read(cls, r: _Reader) -> RequestNextFrame:
        return cls(r.u32("RequestNextFrame"))


@dataclass(frozen=True, slots=True)
class KeepAlive(VObject):
    type_id: ClassVar[int] = ObjectType.KEEP_ALIVE

    def write(self, out: bytearray) -> None:
        return None

    @classmethod
    def read(cls, r: _Reader) -> KeepAlive:
        return cls()


@dataclass(frozen=True, slots=True)
class Ping(VObject):
    type_id: ClassVar[int] = ObjectType.PING
    ping_id: int

    def write(self, out: bytearray) -> None:
        out += _U64.pack(self.ping_id)

    @classmethod
    def read(cls, r: _Reader) -> Ping:
        (value,) = r.unpack(_U64, "Ping")
        return cls(int(value))


@dataclass(frozen=True, slots=True)
class UnknownObject(VObject):
    """An object type this codec does not read, kept as bytes (skipped by its length)."""

    object_type: int
    payload: bytes

    def write(self, out: bytearray) -> None:
        out += self.payload


_READERS: dict[int, type[VObject]] = {
    cls.type_id: cls
    for cls in (
        StreamInfo,
        SubjectInfo,
        FrameInfo,
        LabeledRecons,
        UnlabeledRecons,
        LocalSegments,
        GlobalSegments,
        Timecode,
        LatencyInfo,
        SubjectTopology,
        FrameRateInfo,
        Ping,
        ObjectEnums,
        RequestFrame,
        KeepAlive,
        Contents,
        RequestNextFrame,
    )
}


# --------------------------------------------------------------------------- packets


def encode_object(obj: VObject) -> bytes:
    """One object with its type and length header (packets are concatenations of these)."""
    out = bytearray(8)
    obj.write(out)
    type_id = obj.object_type if isinstance(obj, UnknownObject) else obj.type_id
    HEADER.pack_into(out, 0, type_id, len(out) - 8)
    return bytes(out)


def pack_objects(encoded_objects: list[bytes]) -> bytes:
    """A packet of already encoded objects (the emulator encodes shared objects once)."""
    body = b"".join(encoded_objects)
    return HEADER.pack(PACKET_ID, len(body)) + body


def encode(objects: list[VObject] | tuple[VObject, ...]) -> bytes:
    """A packet holding ``objects`` in order."""
    return pack_objects([encode_object(o) for o in objects])


def packet_length(header: bytes) -> int:
    """The body length announced by an 8-byte packet header; checks the packet id."""
    if len(header) != HEADER.size:
        raise ViconDecodeError(f"packet header needs {HEADER.size} bytes, got {len(header)}")
    packet_id, length = HEADER.unpack(header)
    if packet_id != PACKET_ID:
        raise ViconDecodeError(
            f"packet id 0x{packet_id:08x} is not 0x{PACKET_ID:08x} (not a DataStream packet)"
        )
    if length > MAX_PACKET_BYTES:
        raise ViconDecodeError(f"packet length {length} exceeds {MAX_PACKET_BYTES} bytes")
    return int(length)


def decode_body(body: bytes | memoryview) -> list[VObject]:
    """The objects of a packet body (the bytes after the 8-byte packet header)."""
    objects: list[VObject] = []
    pos, end = 0, len(body)
    while pos < end:
        if end - pos < HEADER.size:
            raise ViconDecodeError(f"{end - pos} stray bytes after the last object")
        type_id, length = HEADER.unpack_from(body, pos)
        start = pos + HEADER.size
        if length > end - start:
            raise ViconDecodeError(
                f"object type {type_id} claims {length} bytes, {end - start} left in the packet"
            )
        reader_cls = _READERS.get(type_id)
        if reader_cls is None:
            objects.append(UnknownObject(type_id, bytes(body[start : start + length])))
        else:
            try:
                objects.append(reader_cls.read(_Reader(body, start, start + length)))
            except ViconDecodeError as exc:
                raise ViconDecodeError(f"{reader_cls.__name__}: {exc}") from None
        pos = start + length
    return objects


def decode(packet: bytes | memoryview) -> list[VObject]:
    """The objects of one whole packet (header included); trailing bytes are an error."""
    data = memoryview(packet).cast("B") if not isinstance(packet, bytes) else packet
    length = packet_length(bytes(data[: HEADER.size]))
    if len(data) != HEADER.size + length:
        raise ViconDecodeError(
            f"packet announces {length} body bytes, has {len(data) - HEADER.size}"
        )
    return decode_body(data[HEADER.size :])
