"""RemoteCaptury codec: the published byte layouts (RemoteCaptury.h, pack(1), little-endian),
round trips, TCP framing, and fuzzing (nothing but CapturyDecodeError escapes)."""

from __future__ import annotations

import contextlib
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapbench.adapters.mocap.captury import codec
from mocapbench.adapters.mocap.captury.codec import (
    Actor,
    ActorContinued,
    ActorCount,
    CapturyDecodeError,
    CompressedPose,
    Framerate,
    Joint,
    PacketType,
    Pose,
    Request,
    StreamFlags,
    StreamRequest,
    Time,
    UnknownPacket,
)

JOINTS = (
    Joint("Hips", -1, (0.0, 950.0, 0.0), (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
    Joint("Spine", 0, (0.0, 100.5, -3.25), (0.125, 0.0, 0.0), (1.0, 2.0, 1.0)),
)


def test_pose2_bytes_follow_the_published_struct() -> None:
    # CapturyPosePacket2: type, size, actor, uint64 timestamp, 4 x uint8, numValues, floats
    values = (1.0, 2.0, 3.0, 10.0, 20.0, 30.0)
    data = codec.encode(Pose(7, 123_456_789, values, 2, 90, 80, 3))
    expected = struct.pack("<iiiQBBBBi6f", 54, 28 + 24, 7, 123_456_789, 90, 80, 3, 0, 6, *values)
    assert data == expected
    assert codec.decode(expected) == Pose(7, 123_456_789, values, 2, 90, 80, 3)


def test_pose1_has_no_quality_bytes() -> None:
    data = struct.pack("<iiiQi3f", 7, 24 + 12, 5, 99, 3, 1.0, 2.0, 3.0)
    pose = codec.decode(data)
    assert pose == Pose(5, 99, (1.0, 2.0, 3.0), version=1)
    assert codec.encode(pose) == data


def test_actor_layout_1_uses_fixed_24_byte_names() -> None:
    head = struct.pack("<ii32sii", 2, 8 + 40 + 2 * 52, b"bob", 1000, 2)
    joints = b"".join(
        struct.pack("<24si3f3f", j.name.encode(), j.parent, *j.offset, *j.orientation)
        for j in JOINTS
    )
    actor = codec.decode(head + joints)
    assert isinstance(actor, Actor)
    assert (actor.id, actor.name, actor.version, actor.complete) == (1000, "bob", 1, True)
    assert [j.name for j in actor.joints] == ["Hips", "Spine"]
    assert actor.joints[1].offset == (0.0, 100.5, -3.25)
    assert actor.joints[1].scale == (1.0, 1.0, 1.0)  # layout 1 has no scale
    assert codec.encode(actor) == head + joints


def test_actor_layout_3_has_scales_and_nul_terminated_names() -> None:
    body = b"".join(
        struct.pack("<i3f3f3f", j.parent, *j.offset, *j.orientation, *j.scale)
        + j.name.encode()
        + b"\0"
        for j in JOINTS
    )
    head = struct.pack("<ii32sii", 63, 48 + len(body), b"walker", 42, 2)
    actor = codec.decode(head + body)
    assert isinstance(actor, Actor)
    assert actor.joints == JOINTS and actor.version == 3
    assert codec.encode(actor) == head + body


@pytest.mark.parametrize("version", [1, 2, 3])
def test_actor_and_continuation_round_trip(version: int) -> None:
    expected_scales = JOINTS if version == 3 else tuple(
        Joint(j.name, j.parent, j.offset, j.orientation) for j in JOINTS
    )  # fmt: skip
    first = Actor(9, "a", expected_scales[:1], 2, version)
    more = ActorContinued(9, 1, expected_scales[1:], version)
    assert codec.decode(codec.encode(first)) == first
    assert not first.complete
    assert codec.decode(codec.encode(more)) == more


def test_stream_request_carries_the_udp_endpoint_in_network_order() -> None:
    request = StreamRequest(StreamFlags.POSES, -1, ("127.0.0.1", 0x1234))
    data = codec.encode(request)
    # CapturyStreamPacketTcp: type, size, what, cameraId, in_addr ip, uint16 port (network order)
    assert data == struct.pack("<iiii", 5, 22, 1, -1) + bytes([127, 0, 0, 1, 0x12, 0x34])
    assert codec.decode(data) == request


def test_stream_request_short_layouts_and_angles() -> None:
    assert codec.decode(struct.pack("<iii", 5, 12, 1)) == StreamRequest(1)
    assert codec.decode(struct.pack("<iiii", 5, 16, 1, 3)) == StreamRequest(1, 3)
    with_angles = StreamRequest(0x201, -1, ("10.0.0.2", 5000), (4, 7))
    assert codec.decode(codec.encode(with_angles)) == with_angles


@pytest.mark.parametrize(
    "message",
    [
        Request(PacketType.GET_FRAMERATE),
        Request(PacketType.STREAM_ACK),
        ActorCount(3),
        Time(1_000_000_123),
        Time(55, 17, PacketType.TIME2),
        Time(0, 4, PacketType.GET_TIME2),
        Framerate(30000, 1001),
        UnknownPacket(81, b"key\0value\0"),
    ],
)
def test_small_messages_round_trip(message: codec.Message) -> None:
    assert codec.decode(codec.encode(message)) == message


def test_framerate_layout() -> None:
    assert codec.encode(Framerate(100, 1)) == struct.pack("<iiii", 79, 16, 100, 1)
    assert Framerate(30000, 1001).hz == pytest.approx(29.97, abs=1e-3)


def test_split_packets_takes_whole_packets_and_keeps_the_rest() -> None:
    stream = codec.encode(ActorCount(1)) + codec.encode(Framerate(50, 1)) + b"\x4f\x00\x00"
    buffer = bytearray(stream)
    packets = list(codec.split_packets(buffer))
    assert [codec.decode(p) for p in packets] == [ActorCount(1), Framerate(50, 1)]
    assert buffer == b"\x4f\x00\x00"


@pytest.mark.parametrize(
    ("data", "cause"),
    [
        (b"\x07\x00\x00", "shorter than a packet header"),
        (struct.pack("<ii", 7, 12), "size field 12 but 8 bytes"),
        (struct.pack("<iiiQi", 7, 28, 1, 0, 3) + b"\0" * 4, "3 values in 4 bytes"),
        (struct.pack("<iiiQi", 7, 24, 1, 0, -3), "root-translation-only"),
        (struct.pack("<ii32sii", 63, 48 + 44, b"x", 1, 1) + b"\1" * 44, "terminating NUL"),
        (struct.pack("<ii32sii", 2, 48 + 10, b"x", 1, 1) + b"\0" * 10, "type 2"),
        (struct.pack("<ii", 79, 12) + b"\0" * 4, "type 79"),
        (struct.pack("<ii32sii", 2, 48, b"\xff\xfe", 1, 0), "not UTF-8"),
    ],
)
def test_malformed_packets_name_the_cause(data: bytes, cause: str) -> None:
    with pytest.raises(CapturyDecodeError, match=cause):
        codec.decode(data)


def test_impossible_sizes_are_refused_by_the_framer() -> None:
    with pytest.raises(CapturyDecodeError, match="out of range"):
        list(codec.split_packets(bytearray(struct.pack("<ii", 54, 4))))
    with pytest.raises(CapturyDecodeError, match="out of range"):
        codec.packet_size(struct.pack("<ii", 54, 20_000_000))


def _valid_packets() -> list[bytes]:
    return [
        codec.encode(Pose(1, 10, tuple(float(i) for i in range(12)))),
        codec.encode(Actor(1, "a", JOINTS, 2, 3)),
        codec.encode(Actor(1, "a", JOINTS, 2, 1)),
        codec.encode(ActorContinued(1, 1, JOINTS[1:], 2)),
        codec.encode(StreamRequest(1, -1, ("1.2.3.4", 9), (1, 2))),
        codec.encode(Time(5, 1, PacketType.TIME2)),
        codec.encode(Framerate(1, 1)),
        codec.encode(ActorCount(2)),
        codec.encode(CompressedPose(1, 5, 12, codec.compress_values((1.0,) * 12, (-1, 0)))),
    ]


def _decode_or_codec_error(data: bytes) -> None:
    with contextlib.suppress(CapturyDecodeError):
        codec.decode(data)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_fuzz_random_bytes_raise_only_the_codec_error(data: bytes) -> None:
    _decode_or_codec_error(data)
    with contextlib.suppress(CapturyDecodeError):
        list(codec.split_packets(bytearray(data)))


@settings(max_examples=400, deadline=None)
@given(
    st.sampled_from(_valid_packets()),
    st.lists(st.tuples(st.integers(0, 400), st.integers(0, 255)), max_size=6),
    st.integers(0, 400),
)
def test_fuzz_mutated_packets_raise_only_the_codec_error(
    packet: bytes, flips: list[tuple[int, int]], cut: int
) -> None:
    data = bytearray(packet)
    for index, value in flips:
        if index < len(data):
            data[index] = value
    _decode_or_codec_error(bytes(data))
    _decode_or_codec_error(bytes(data[:cut]))
    # keep the size field consistent so mutations reach the body decoders
    if len(data) >= 8:
        struct.pack_into("<i", data, 4, len(data))
        _decode_or_codec_error(bytes(data))


def _equivalent_rotation_error_deg(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    from scipy.spatial.transform import Rotation

    ra = Rotation.from_euler("xyz", a, degrees=True)
    rb = Rotation.from_euler("xyz", b, degrees=True)
    return float(np.degrees((ra.inv() * rb).magnitude()))


def test_compressed_pose_layout_and_its_precision() -> None:
    parents = (-1, 0, 1, 1)
    rows = [
        (1000.03, 950.5, -2000.0, 10.0, -20.0, 30.0),
        (1000.0, 1050.0, -2000.0, 170.0, 45.0, -120.0),  # negative rz: the other solution
        (1100.0, 1500.0, -1990.0, -179.9, 89.0, 0.0),
        (900.0, 1500.0, -2010.0, 0.0, 0.0, -0.01),
    ]
    values = tuple(v for row in rows for v in row)
    packed = codec.compress_values(values, parents)
    assert len(packed) == codec.compressed_size(4) == (4 - 1) * 10 + 13  # decompressPose's check
    # the root's x as a signed 24-bit count of 1/16 mm, little-endian
    assert int.from_bytes(packed[:3], "little", signed=True) == round(1000.03 * 16)
    back = codec.decompress_values(packed, parents)
    for j in range(4):
        got, sent = back[6 * j : 6 * j + 6], values[6 * j : 6 * j + 6]
        assert np.abs(np.subtract(got[:3], sent[:3])).max() <= 1 / 32 + 1e-9
        assert 0.0 <= got[5] <= 180.0
        assert _equivalent_rotation_error_deg(got[3:], sent[3:]) < 0.2
    message = CompressedPose(3, 77, 24, packed)
    data = codec.encode(message)
    assert struct.unpack_from("<ii", data) == (66, 28 + len(packed))
    assert codec.decode(data) == message
    v1 = CompressedPose(3, 77, 24, packed, version=1)
    assert codec.decode(codec.encode(v1)) == v1


def test_compressed_pose_errors() -> None:
    with pytest.raises(CapturyDecodeError, match="2 m from its parent"):
        codec.compress_values((0.0,) * 6 + (5000.0,) + (0.0,) * 5, (-1, 0))
    with pytest.raises(CapturyDecodeError, match="packed bytes for 2 joints"):
        codec.decompress_values(b"\0" * 22, (-1, 0))
    bad = struct.pack("<iiiQBBBBi", 66, 28 + 5, 1, 0, 0, 0, 0, 0, 6) + b"\0" * 5
    with pytest.raises(CapturyDecodeError, match="compressed pose"):
        codec.decode(bad)
