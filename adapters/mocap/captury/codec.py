"""RemoteCaptury wire format: bytes <-> messages (pure, no sockets).

Layouts as The Captury's RemoteCaptury.h defines them (thecaptury/RemoteCaptury @ 1d5d5eb,
``#pragma pack(1)``, little-endian). Every packet starts ``int32 type; int32 size`` where
``size`` counts the whole packet, header included. The same packets travel on the TCP control
connection (port 2101) and, for poses, in UDP datagrams.

There is no protocol version number: the layout is chosen by the packet type (actor packets 2,
59 and 63 carry joint records of three layouts; poses 7 and 54 two headers). Values are kept as
CapturyLive sends them: millimetres, Y up, Euler angles in degrees (see :mod:`.axes`).

Packets this client has no use for decode to :class:`UnknownPacket` (skipped by ``size``);
anything that does not fit its layout raises :class:`CapturyDecodeError` and only that.
"""

from __future__ import annotations

import enum
import socket
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field

from mocapbench.motion.errors import DecodeError

Vec3 = tuple[float, float, float]

#: RemoteCaptury refuses packets larger than this (receive(): "invalid packet size")
MAX_PACKET_SIZE = 10_000_000
HEADER = struct.Struct("<ii")


class CapturyDecodeError(DecodeError):
    """Bytes that are not a valid RemoteCaptury packet (the cause is in the message)."""


class PacketType(enum.IntEnum):
    """The subset of ``CapturyPacketTypes`` this codec reads or writes."""

    ERROR = 0
    ACTORS = 1
    ACTOR = 2
    STREAM = 5
    STREAM_ACK = 6
    POSE = 7
    DAY_SESSION_SHOT = 8
    SET_SHOT = 9
    SET_SHOT_ACK = 10
    START_RECORDING = 11
    START_RECORDING_ACK = 12
    STOP_RECORDING = 13
    STOP_RECORDING_ACK = 14
    GET_TIME = 16
    TIME = 17
    ACTOR_CONTINUED = 24
    POSE2 = 54
    COMPRESSED_POSE = 65
    COMPRESSED_POSE2 = 66
    ACTOR2 = 59
    ACTOR_CONTINUED2 = 60
    ACTORS2 = 62
    ACTOR3 = 63
    ACTOR_CONTINUED3 = 64
    GET_TIME2 = 68
    TIME2 = 69
    START_RECORDING2 = 71
    START_RECORDING_ACK2 = 72
    HELLO = 73
    GET_FRAMERATE = 78
    FRAMERATE = 79


class StreamFlags(enum.IntFlag):
    """``CAPTURY_STREAM_*`` bits of a stream request (RemoteCaptury.h)."""

    NOTHING = 0x0000
    POSES = 0x0001  # == GLOBAL_POSES
    LOCAL_POSES = 0x0003  # the client converts; the server still sends global poses
    ARTAGS = 0x0004
    IMAGES = 0x0008
    META_DATA = 0x0010
    IMU_DATA = 0x0020
    LATENCY_INFO = 0x0040
    FOOT_CONTACT = 0x0080
    COMPRESSED = 0x0100
    ANGLES = 0x0200
    SCALES = 0x0400
    BLENDSHAPES = 0x0800
    TCP = 0x1000
    ONLY_ROOT_TRANSLATION = 0x2000


ACTOR_TYPES = {PacketType.ACTOR: 1, PacketType.ACTOR2: 2, PacketType.ACTOR3: 3}
ACTOR_CONTINUED_TYPES = {
    PacketType.ACTOR_CONTINUED: 1,
    PacketType.ACTOR_CONTINUED2: 2,
    PacketType.ACTOR_CONTINUED3: 3,
}
_ACTOR_TYPE_OF_VERSION = {v: t for t, v in ACTOR_TYPES.items()}
_CONTINUED_TYPE_OF_VERSION = {v: t for t, v in ACTOR_CONTINUED_TYPES.items()}

_JOINT1 = struct.Struct("<24si3f3f")  # CapturyJointPacket
_JOINT2 = struct.Struct("<i3f3f")  # CapturyJointPacket2, then a NUL-terminated name
_JOINT3 = struct.Struct("<i3f3f3f")  # CapturyJointPacket3, then a NUL-terminated name
_ACTOR = struct.Struct("<ii32sii")  # CapturyActorPacket header
_ACTOR_CONTINUED = struct.Struct("<iiii")
_ACTORS = struct.Struct("<iii")
_STREAM0 = struct.Struct("<iii")
_STREAM = struct.Struct("<iiii")
_STREAM_TCP = struct.Struct("<iiii4sH")  # ip as in_addr, port in network byte order
_POSE1 = struct.Struct("<iiiQi")
_POSE2 = struct.Struct("<iiiQBBBBi")
_TIME = struct.Struct("<iiQ")
_TIME2 = struct.Struct("<iiQi")
_FRAMERATE = struct.Struct("<iiii")
_SET_SHOT = struct.Struct("<ii100s")  # CapturySetShotPacket


@dataclass(frozen=True, slots=True)
class Request:
    """A header-only packet: ``GET_TIME``, ``GET_FRAMERATE``, ``STREAM_ACK``, ``HELLO``,
    ``ACTORS`` sent as a request, ..."""

    type: int


@dataclass(frozen=True, slots=True)
class ActorCount:
    """``capturyActors``/``capturyActors2`` with a body: how many actor packets follow."""

    count: int
    type: int = PacketType.ACTORS


@dataclass(frozen=True, slots=True)
class Joint:
    """One joint of an actor: rest ``offset`` from its parent (mm), rest ``orientation`` (the
    x, y, z part of a quaternion whose w >= 0 is implied), ``scale`` (layout 3 only)."""

    name: str
    parent: int
    offset: Vec3
    orientation: Vec3 = (0.0, 0.0, 0.0)
    scale: Vec3 = (1.0, 1.0, 1.0)


@dataclass(frozen=True, slots=True)
class Actor:
    """An actor packet. ``num_joints`` may exceed ``len(joints)``: the rest come in
    :class:`ActorContinued` packets. ``version`` is the joint layout (1, 2 or 3)."""

    id: int
    name: str
    joints: tuple[Joint, ...]
    num_joints: int
    version: int = 3

    @property
    def complete(self) -> bool:
        return len(self.joints) == self.num_joints


@dataclass(frozen=True, slots=True)
class ActorContinued:
    """More joints of actor ``id`` from index ``start_joint`` on."""

    id: int
    start_joint: int
    joints: tuple[Joint, ...]
    version: int = 3


@dataclass(frozen=True, slots=True)
class StreamRequest:
    """``capturyStream``: what to stream (:class:`StreamFlags`) and where. ``address`` is the
    client's UDP endpoint (``None`` in the short layouts without one); ``angles`` the
    physiological angle ids asked for."""

    what: int
    camera_id: int = -1
    address: tuple[str, int] | None = None
    angles: tuple[int, ...] = ()


@dataclass(frozen=True, slots=True)
class Pose:
    """A pose packet: global joint ``values``, 6 per joint (x, y, z in mm, then Euler angles
    rx, ry, rz in degrees), possibly followed by blend shapes or scales. Layout 2 (``POSE2``)
    adds tracking quality, scaling progress and foot-contact flags."""

    actor: int
    timestamp_us: int
    values: tuple[float, ...]
    version: int = 2
    tracking_quality: int = 100
    scaling_progress: int = 100
    flags: int = 0

    @property
    def transform_count(self) -> int:
        return len(self.values) // 6


@dataclass(frozen=True, slots=True)
class CompressedPose:
    """``capturyCompressedPose``/``2``: the pose in RemoteCaptury's lossy packing, ``data``
    kept packed because unpacking needs the actor's joint tree (:func:`decompress_values`)."""

    actor: int
    timestamp_us: int
    num_values: int
    data: bytes = field(repr=False)
    version: int = 2
    tracking_quality: int = 100
    scaling_progress: int = 100
    flags: int = 0

    @property
    def transform_count(self) -> int:
        return self.num_values // 6


@dataclass(frozen=True, slots=True)
class Time:
    """``capturyTime`` (no id) or ``capturyTime2`` (echoes the client's ``time_id``): server
    time in microseconds. The same layouts with GET types are the client's requests."""

    timestamp_us: int
    time_id: int | None = None
    type: int = PacketType.TIME


@dataclass(frozen=True, slots=True)
class SetShot:
    """``capturySetShot``: the name of CapturyLive's next recording (at most 99 bytes)."""

    name: str


@dataclass(frozen=True, slots=True)
class Framerate:
    numerator: int
    denominator: int

    @property
    def hz(self) -> float:
        return self.numerator / self.denominator if self.denominator else 0.0


@dataclass(frozen=True, slots=True)
class UnknownPacket:
    """A packet this codec does not interpret, kept whole so it can be counted or passed on."""

    type: int
    payload: bytes = field(repr=False)


Message = (
    Request
    | ActorCount
    | Actor
    | ActorContinued
    | StreamRequest
    | Pose
    | CompressedPose
    | Time
    | Framerate
    | SetShot
    | UnknownPacket
)


# ---------------------------------------------------------------------------- decoding


def packet_size(buffer: bytes | bytearray | memoryview) -> int | None:
    """The full size of the packet at the start of ``buffer``, None when the header is not
    complete yet. Raises :class:`CapturyDecodeError` for a size no valid packet has."""
    if len(buffer) < HEADER.size:
        return None
    _, size = HEADER.unpack_from(buffer)
    if size < HEADER.size or size > MAX_PACKET_SIZE:
        raise CapturyDecodeError(
            f"packet size {size} out of range {HEADER.size}..{MAX_PACKET_SIZE}"
        )
    return size


def split_packets(buffer: bytearray) -> Iterator[bytes]:
    """Take every complete packet off the front of a TCP receive ``buffer`` (in place)."""
    while True:
        size = packet_size(buffer)
        if size is None or len(buffer) < size:
            return
        packet = bytes(buffer[:size])
        del buffer[:size]
        yield packet


def decode(data: bytes) -> Message:
    """One whole packet (``len(data)`` must equal its ``size`` field)."""
    if len(data) < HEADER.size:
        raise CapturyDecodeError(f"{len(data)} bytes: shorter than a packet header")
    kind, size = HEADER.unpack_from(data)
    if size != len(data):
        raise CapturyDecodeError(f"type {kind}: size field {size} but {len(data)} bytes")
    try:
        decoder = _DECODERS.get(kind)
        if decoder is None:
            return UnknownPacket(kind, bytes(data[HEADER.size :]))
        return decoder(kind, data)
    except struct.error as exc:
        raise CapturyDecodeError(f"type {kind} ({size} bytes): {exc}") from None


def _text(raw: bytes, what: str) -> str:
    try:
        return raw.split(b"\0", 1)[0].decode("utf-8")
    except UnicodeDecodeError:
        raise CapturyDecodeError(f"{what}: not UTF-8 text") from None


def _decode_request(kind: int, data: bytes) -> Message:
    if kind in (PacketType.ACTORS, PacketType.ACTORS2) and len(data) >= _ACTORS.size:
        return ActorCount(_ACTORS.unpack_from(data)[2], kind)
    if len(data) != HEADER.size:
        return UnknownPacket(kind, bytes(data[HEADER.size :]))
    return Request(kind)


def _decode_joints(data: bytes, at: int, version: int, limit: int) -> tuple[Joint, ...]:
    joints: list[Joint] = []
    end = len(data)
    while at < end and len(joints) < limit:
        if version == 1:
            raw, parent, *v = _JOINT1.unpack_from(data, at)
            name = _text(raw, "joint name")
            at += _JOINT1.size
            scale: Vec3 = (1.0, 1.0, 1.0)
        else:
            layout = _JOINT2 if version == 2 else _JOINT3
            parent, *v = layout.unpack_from(data, at)
            at += layout.size
            nul = data.find(b"\0", at)
            if nul < 0:
                raise CapturyDecodeError("joint name without its terminating NUL")
            name = _text(data[at:nul], "joint name")
            at = nul + 1
            scale = (v[6], v[7], v[8]) if version == 3 else (1.0, 1.0, 1.0)
        joints.append(Joint(name, parent, (v[0], v[1], v[2]), (v[3], v[4], v[5]), scale))
    if at != end:
        raise CapturyDecodeError(f"{end - at} bytes after the last joint")
    return tuple(joints)


def _decode_actor(kind: int, data: bytes) -> Actor:
    _, _, raw_name, actor_id, num_joints = _ACTOR.unpack_from(data)
    if not 0 <= num_joints <= MAX_PACKET_SIZE // 16:
        raise CapturyDecodeError(f"actor {actor_id}: {num_joints} joints")
    version = ACTOR_TYPES[PacketType(kind)]
    joints = _decode_joints(data, _ACTOR.size, version, num_joints)
    return Actor(actor_id, _text(raw_name, "actor name"), joints, num_joints, version)


def _decode_actor_continued(kind: int, data: bytes) -> ActorContinued:
    _, _, actor_id, start = _ACTOR_CONTINUED.unpack_from(data)
    if start < 0:
        raise CapturyDecodeError(f"actor {actor_id}: continuation from joint {start}")
    version = ACTOR_CONTINUED_TYPES[PacketType(kind)]
    joints = _decode_joints(data, _ACTOR_CONTINUED.size, version, MAX_PACKET_SIZE)
    return ActorContinued(actor_id, start, joints, version)


def _decode_stream(kind: int, data: bytes) -> StreamRequest:
    n = len(data)
    if n == _STREAM0.size:
        return StreamRequest(_STREAM0.unpack_from(data)[2])
    if n == _STREAM.size:
        _, _, what, camera = _STREAM.unpack_from(data)
        return StreamRequest(what, camera)
    _, _, what, camera, ip, port_be = _STREAM_TCP.unpack_from(data)
    address = (socket.inet_ntoa(ip), socket.ntohs(port_be))
    angles: tuple[int, ...] = ()
    if n > _STREAM_TCP.size:
        (count,) = struct.unpack_from("<H", data, _STREAM_TCP.size)
        angles = struct.unpack_from(f"<{count}H", data, _STREAM_TCP.size + 2)
        if n != _STREAM_TCP.size + 2 + 2 * count:
            raise CapturyDecodeError(f"stream request: {n} bytes for {count} angles")
    return StreamRequest(what, camera, address, angles)


def _decode_pose(kind: int, data: bytes) -> Pose | CompressedPose:
    if kind in (PacketType.COMPRESSED_POSE, PacketType.COMPRESSED_POSE2):
        return _decode_compressed(kind, data)
    if kind == PacketType.POSE:
        _, _, actor, stamp, count = _POSE1.unpack_from(data)
        at, quality, progress, flags, version = _POSE1.size, 100, 100, 0, 1
    else:
        _, _, actor, stamp, quality, progress, flags, _, count = _POSE2.unpack_from(data)
        at, version = _POSE2.size, 2
    if count < 0:
        raise CapturyDecodeError("root-translation-only poses (negative value count) unsupported")
    if len(data) != at + 4 * count:
        # a pose split over continuation packets would land here; CapturyLive splits only
        # poses larger than a datagram, which a body skeleton never is
        raise CapturyDecodeError(f"pose of actor {actor}: {count} values in {len(data) - at} bytes")
    values = struct.unpack_from(f"<{count}f", data, at)
    return Pose(actor, stamp, values, version, quality, progress, flags)


def _decode_compressed(kind: int, data: bytes) -> CompressedPose:
    if kind == PacketType.COMPRESSED_POSE:
        _, _, actor, stamp, count = _POSE1.unpack_from(data)
        at, quality, progress, flags, version = _POSE1.size, 100, 100, 0, 1
    else:
        _, _, actor, stamp, quality, progress, flags, _, count = _POSE2.unpack_from(data)
        at, version = _POSE2.size, 2
    joints = count // 6
    if count < 6 or count % 6 or len(data) - at != compressed_size(joints):
        raise CapturyDecodeError(
            f"compressed pose of actor {actor}: {count} values in {len(data) - at} bytes"
        )
    return CompressedPose(actor, stamp, count, data[at:], version, quality, progress, flags)


def _decode_time(kind: int, data: bytes) -> Time:
    if kind in (PacketType.TIME2, PacketType.GET_TIME2):
        _, _, stamp, time_id = _TIME2.unpack(data)
        return Time(stamp, time_id, kind)
    if kind == PacketType.GET_TIME and len(data) == HEADER.size:
        return Time(0, None, kind)
    _, _, stamp = _TIME.unpack(data)
    return Time(stamp, None, kind)


def _decode_set_shot(kind: int, data: bytes) -> SetShot:
    if len(data) != _SET_SHOT.size:
        raise CapturyDecodeError(f"set-shot packet of {len(data)} bytes, expected {_SET_SHOT.size}")
    return SetShot(_text(_SET_SHOT.unpack(data)[2], "shot name"))


def _decode_framerate(kind: int, data: bytes) -> Framerate:
    _, _, numerator, denominator = _FRAMERATE.unpack(data)
    return Framerate(numerator, denominator)


_DECODERS = {
    PacketType.ACTORS: _decode_request,
    PacketType.ACTORS2: _decode_request,
    PacketType.STREAM_ACK: _decode_request,
    PacketType.HELLO: _decode_request,
    PacketType.GET_FRAMERATE: _decode_request,
    PacketType.ERROR: _decode_request,
    PacketType.SET_SHOT_ACK: _decode_request,
    PacketType.START_RECORDING: _decode_request,
    PacketType.START_RECORDING_ACK: _decode_request,
    PacketType.STOP_RECORDING: _decode_request,
    PacketType.STOP_RECORDING_ACK: _decode_request,
    PacketType.START_RECORDING2: _decode_request,
    PacketType.START_RECORDING_ACK2: _decode_time,
    PacketType.SET_SHOT: _decode_set_shot,
    PacketType.ACTOR: _decode_actor,
    PacketType.ACTOR2: _decode_actor,
    PacketType.ACTOR3: _decode_actor,
    PacketType.ACTOR_CONTINUED: _decode_actor_continued,
    PacketType.ACTOR_CONTINUED2: _decode_actor_continued,
    PacketType.ACTOR_CONTINUED3: _decode_actor_continued,
    PacketType.STREAM: _decode_stream,
    PacketType.POSE: _decode_pose,
    PacketType.POSE2: _decode_pose,
    PacketType.COMPRESSED_POSE: _decode_pose,
    PacketType.COMPRESSED_POSE2: _decode_pose,
    PacketType.GET_TIME: _decode_time,
    PacketType.TIME: _decode_time,
    PacketType.GET_TIME2: _decode_time,
    PacketType.TIME2: _decode_time,
    PacketType.FRAMERATE: _decode_framerate,
}


# ---------------------------------------------------------------------------- encoding


def _packet(kind: int, body: bytes) -> bytes:
    return HEADER.pack(kind, HEADER.size + len(body)) + body


def _name_field(name: str, width: int) -> bytes:
    raw = name.encode("utf-8")
    if len(raw) >= width:
        raise CapturyDecodeError(f"name {name!r} longer than {width - 1} bytes")
    return raw.ljust(width, b"\0")


def _encode_joint(joint: Joint, version: int) -> bytes:
    if version == 1:
        return _JOINT1.pack(
            _name_field(joint.name, 24), joint.parent, *joint.offset, *joint.orientation
        )
    name = joint.name.encode("utf-8") + b"\0"
    if version == 2:
        return _JOINT2.pack(joint.parent, *joint.offset, *joint.orientation) + name
    return _JOINT3.pack(joint.parent, *joint.offset, *joint.orientation, *joint.scale) + name


def encode(message: Message) -> bytes:
    """The packet for ``message`` (the inverse of :func:`decode`)."""
    if isinstance(message, Request):
        return _packet(message.type, b"")
    if isinstance(message, ActorCount):
        return _packet(message.type, struct.pack("<i", message.count))
    if isinstance(message, Actor):
        body = _name_field(message.name, 32) + struct.pack("<ii", message.id, message.num_joints)
        joints = b"".join(_encode_joint(j, message.version) for j in message.joints)
        return _packet(_ACTOR_TYPE_OF_VERSION[message.version], body + joints)
    if isinstance(message, ActorContinued):
        body = struct.pack("<ii", message.id, message.start_joint)
        joints = b"".join(_encode_joint(j, message.version) for j in message.joints)
        return _packet(_CONTINUED_TYPE_OF_VERSION[message.version], body + joints)
    if isinstance(message, StreamRequest):
        return _encode_stream(message)
    if isinstance(message, Pose):
        return encode_pose(message)
    if isinstance(message, CompressedPose):
        return _encode_compressed(message)
    if isinstance(message, Time):
        if message.time_id is not None:
            return _packet(message.type, struct.pack("<Qi", message.timestamp_us, message.time_id))
        return _packet(message.type, struct.pack("<Q", message.timestamp_us))
    if isinstance(message, Framerate):
        return _packet(
            PacketType.FRAMERATE, struct.pack("<ii", message.numerator, message.denominator)
        )
    if isinstance(message, SetShot):
        return _packet(PacketType.SET_SHOT, _name_field(message.name, 100))
    return _packet(message.type, message.payload)


def _encode_stream(message: StreamRequest) -> bytes:
    if message.address is None:
        return _packet(PacketType.STREAM, struct.pack("<ii", message.what, message.camera_id))
    host, port = message.address
    body = struct.pack(
        "<ii4sH", message.what, message.camera_id, socket.inet_aton(host), socket.htons(port)
    )
    if message.angles:
        body += struct.pack(f"<H{len(message.angles)}H", len(message.angles), *message.angles)
    return _packet(PacketType.STREAM, body)


def encode_pose(pose: Pose) -> bytes:
    count = len(pose.values)
    size = (_POSE1.size if pose.version == 1 else _POSE2.size) + 4 * count
    if pose.version == 1:
        head = _POSE1.pack(PacketType.POSE, size, pose.actor, pose.timestamp_us, count)
    else:
        head = _POSE2.pack(
            PacketType.POSE2,
            size,
            pose.actor,
            pose.timestamp_us,
            pose.tracking_quality,
            pose.scaling_progress,
            pose.flags,
            0,
            count,
        )
    return head + struct.pack(f"<{count}f", *pose.values)


def _encode_compressed(pose: CompressedPose) -> bytes:
    if pose.version == 1:
        size = _POSE1.size + len(pose.data)
        head = _POSE1.pack(
            PacketType.COMPRESSED_POSE, size, pose.actor, pose.timestamp_us, pose.num_values
        )
    else:
        head = _POSE2.pack(
            PacketType.COMPRESSED_POSE2,
            _POSE2.size + len(pose.data),
            pose.actor,
            pose.timestamp_us,
            pose.tracking_quality,
            pose.scaling_progress,
            pose.flags,
            0,
            pose.num_values,
        )
    return head + pose.data


# ---------------------------------------------------------------------------- compression
# RemoteCaptury's decompressPose(): the root position as three signed 24-bit integers, every
# other joint's position as three signed 16-bit offsets from its parent's (decompressed)
# position, all in 1/16 mm; then per joint one uint32 of angles: bits 0-10 rx and 11-21 ry
# in steps of 360/2047 degrees from -180, bits 22-31 rz in steps of 180/1023 degrees from 0.

POSITION_STEP_MM = 0.0625
_XY_STEP = 360.0 / 2047
_Z_STEP = 180.0 / 1023


def compressed_size(n_joints: int) -> int:
    """Bytes of packed values for ``n_joints`` (no blend shapes): 13 + 10 per further joint."""
    return 13 + 10 * (n_joints - 1) if n_joints > 0 else 0


def decompress_values(data: bytes, parents: tuple[int, ...]) -> tuple[float, ...]:
    """Unpack a compressed pose of an actor whose joint ``parents`` are given (root first)."""
    n = len(parents)
    if len(data) != compressed_size(n):
        raise CapturyDecodeError(f"{len(data)} packed bytes for {n} joints")
    values = [0.0] * (6 * n)
    at = 0
    for j, parent in enumerate(parents):
        if j == 0:
            for axis in range(3):
                raw = int.from_bytes(data[at : at + 3], "little", signed=True)
                values[axis] = raw * POSITION_STEP_MM
                at += 3
        else:
            if not 0 <= parent < j:
                raise CapturyDecodeError(f"joint {j}: parent {parent} does not come before it")
            dx, dy, dz = struct.unpack_from("<3h", data, at)
            at += 6
            base = 6 * parent
            values[6 * j] = dx * POSITION_STEP_MM + values[base]
            values[6 * j + 1] = dy * POSITION_STEP_MM + values[base + 1]
            values[6 * j + 2] = dz * POSITION_STEP_MM + values[base + 2]
        (bits,) = struct.unpack_from("<I", data, at)
        at += 4
        values[6 * j + 3] = (bits & 0x7FF) * _XY_STEP - 180.0
        values[6 * j + 4] = ((bits >> 11) & 0x7FF) * _XY_STEP - 180.0
        values[6 * j + 5] = (bits >> 22) * _Z_STEP
    return tuple(values)


def _wrap_degrees(angle: float) -> float:
    return (angle + 180.0) % 360.0 - 180.0


def compress_values(values: tuple[float, ...], parents: tuple[int, ...]) -> bytes:
    """Pack global joint values (6 per joint) as CapturyLive's compressed pose.

    rz must land in [0, 180]: a negative one is replaced by the other Euler solution of the
    same rotation, ``(rx + 180, 180 - ry, rz + 180)``. Offsets are taken from the parent's
    *decompressed* position, so rounding does not add up along a chain.
    """
    n = len(parents)
    if len(values) < 6 * n:
        raise CapturyDecodeError(f"{len(values)} values for {n} joints")
    out = bytearray()
    unpacked: list[tuple[float, float, float]] = []
    for j, parent in enumerate(parents):
        x, y, z, rx, ry, rz = values[6 * j : 6 * j + 6]
        if j == 0:
            steps = [round(v / POSITION_STEP_MM) for v in (x, y, z)]
            for step in steps:
                out += step.to_bytes(3, "little", signed=True)
            unpacked.append((steps[0] * 0.0625, steps[1] * 0.0625, steps[2] * 0.0625))
        else:
            if not 0 <= parent < j:
                raise CapturyDecodeError(f"joint {j}: parent {parent} does not come before it")
            px, py, pz = unpacked[parent]
            steps = [round((v - p) / POSITION_STEP_MM) for v, p in ((x, px), (y, py), (z, pz))]
            try:
                out += struct.pack("<3h", *steps)
            except struct.error:
                raise CapturyDecodeError(f"joint {j}: more than 2 m from its parent") from None
            unpacked.append(
                (px + steps[0] * 0.0625, py + steps[1] * 0.0625, pz + steps[2] * 0.0625)
            )
        rz = _wrap_degrees(rz)
        if rz < 0:
            rx, ry, rz = rx + 180.0, 180.0 - ry, rz + 180.0
        bits_x = round((_wrap_degrees(rx) + 180.0) / _XY_STEP) % 2047
        bits_y = round((_wrap_degrees(ry) + 180.0) / _XY_STEP) % 2047
        bits_z = min(round(rz / _Z_STEP), 1023)
        out += struct.pack("<I", bits_x | bits_y << 11 | bits_z << 22)
    return bytes(out)
