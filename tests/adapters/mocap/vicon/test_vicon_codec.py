"""DataStream codec: byte layouts written out by hand from the SDK headers, round trips,
forward compatibility (unknown objects, longer objects) and the errors it raises."""

from __future__ import annotations

import contextlib
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapbench.adapters.mocap.vicon import ViconSource, codec
from mocapbench.adapters.mocap.vicon.codec import (
    Contents,
    FrameInfo,
    FrameRateInfo,
    GlobalSegments,
    KeepAlive,
    LabeledRecons,
    LatencyInfo,
    LocalSegments,
    ObjectEnums,
    Ping,
    RequestFrame,
    RequestNextFrame,
    StreamInfo,
    SubjectInfo,
    SubjectMarker,
    SubjectSegment,
    SubjectTopology,
    Timecode,
    UnknownObject,
    UnlabeledRecons,
    ViconDecodeError,
    decode,
    encode,
)
from mocapbench.motion import MocapbenchError


def obj(type_id: int, payload: bytes) -> bytes:
    return struct.pack("<II", type_id, len(payload)) + payload


def packet(*objects: bytes) -> bytes:
    body = b"".join(objects)
    return struct.pack("<II", 0x1A2B0001, len(body)) + body


def test_frame_info_packet_is_header_object_header_and_uint32() -> None:
    expected = bytes.fromhex("01002b1a0c000000050000000400000039300000")
    assert encode([FrameInfo(12345)]) == expected
    assert decode(expected) == [FrameInfo(12345)]


def test_the_wire_dump_numbers_packets_as_the_sdk_does() -> None:
    """``decode --vendor vicon``: the FrameInfo row keeps m_FrameID, the packet and the summary
    give the SDK's frame number, m_FrameID + 1 (CoreClient.cpp GetFrameNumber)."""
    from mocapbench.adapters.mocap.vicon import WireDecoder

    decoder = WireDecoder()
    frame_info = bytes.fromhex("0500000004000000") + struct.pack("<I", 41)
    (first,) = decoder.feed(packet(frame_info))
    (second,) = decoder.feed(
        packet(frame_info.replace(struct.pack("<I", 41), struct.pack("<I", 42)))
    )
    assert (first["frame_number"], second["frame_number"]) == (42, 43)
    assert first["objects"][0]["frame_number"] == 41
    summary = decoder.summary()
    assert (summary["first_frame"], summary["last_frame"]) == (42, 43)


def test_global_segment_is_id_then_three_and_nine_doubles() -> None:
    rotation = np.arange(9.0).reshape(3, 3)
    payload = struct.pack("<II", 7, 1) + struct.pack("<I3d9d", 3, 10.0, 20.0, 30.0, *range(9))
    wire = packet(obj(9, payload))
    (seg,) = decode(wire)
    assert isinstance(seg, GlobalSegments)
    assert seg.subject_id == 7
    assert seg.segment_ids.tolist() == [3]
    np.testing.assert_array_equal(seg.translation, [[10.0, 20.0, 30.0]])
    np.testing.assert_array_equal(seg.rotation[0], rotation)  # row-major
    assert encode([seg]) == wire


def test_timecode_sends_the_standard_before_the_user_bits() -> None:
    payload = struct.pack("<BBBBHHIIB", 1, 2, 3, 4, 5, 8, 0, 0xDEADBEEF, 1)
    assert len(payload) == 17
    (tc,) = decode(packet(obj(23, payload)))
    assert tc == Timecode(1, 2, 3, 4, 5, 8, standard=0, user_bits=0xDEADBEEF, field_flag=1)
    assert encode([tc]) == packet(obj(23, payload))


def test_subject_info_strings_are_length_prefixed_and_vectors_counted() -> None:
    payload = (
        struct.pack("<I", 1)
        + struct.pack("<I", 6)
        + b"Walker"
        + struct.pack("<I", 2)
        + struct.pack("<II6f", 0, 1, *([0.0] * 6))
        + struct.pack("<I", 4)
        + b"Hips"
        + struct.pack("<II6f", 1, 2, -1, -2, -3, 1, 2, 3)
        + struct.pack("<I", 5)
        + b"Spine"
        + struct.pack("<I", 1)
        + struct.pack("<I", 9)
        + struct.pack("<I", 4)
        + b"LASI"
        + struct.pack("<I", 1)
        + struct.pack("<II", 9, 1)
    )
    (info,) = decode(packet(obj(2, payload)))
    assert info == SubjectInfo(
        1,
        "Walker",
        (
            SubjectSegment(0, 1, "Hips"),
            SubjectSegment(1, 2, "Spine", (-1.0, -2.0, -3.0, 1.0, 2.0, 3.0)),
        ),
        (SubjectMarker(9, "LASI"),),
        ((9, 1),),
    )
    assert encode([info]) == packet(obj(2, payload))


def test_stream_info_frame_period_is_in_135_mhz_ticks() -> None:
    info = StreamInfo.for_rate(100.0)
    assert info.frame_period_ticks == 1_350_000
    assert decode(encode([info]))[0].rate_hz == pytest.approx(100.0)  # type: ignore[attr-defined]


def test_client_requests_as_the_sdk_writes_them() -> None:
    assert encode([RequestFrame(True)]) == packet(obj(100002, b"\x01"))
    assert encode([KeepAlive()]) == packet(obj(100003, b""))
    assert encode([RequestNextFrame(1)]) == packet(obj(100008, struct.pack("<I", 1)))
    enums = ObjectEnums(frozenset({9, 1, 100004}))
    assert encode([enums]) == packet(obj(100001, struct.pack("<4I", 3, 1, 9, 100004)))
    assert decode(encode([RequestFrame(False), enums])) == [RequestFrame(False), enums]


def test_every_object_round_trips() -> None:
    rng = np.random.default_rng(5)
    labeled = np.zeros(3, codec.LABELED_DTYPE)
    labeled["subject_id"], labeled["marker_id"], labeled["radius"] = 1, [4, 5, 6], 7.0
    labeled["position"] = rng.normal(size=(3, 3))
    unlabeled = np.zeros(2, codec.UNLABELED_DTYPE)
    unlabeled["position"] = rng.normal(size=(2, 3))
    unlabeled["trajectory_id"] = [11, 12]
    simple = [
        StreamInfo(1_350_000),
        FrameInfo(9),
        Timecode(10, 11, 12, 13, 1, 4, 1, 7, 0),
        LatencyInfo((("Tracker", 0.004), ("Network", 0.001))),
        FrameRateInfo((("Frame", 100.0),)),
        Ping(2**40 + 3),
        Contents(((5, 1), (9, 1)), frozenset({1, 2})),
        UnknownObject(4242, b"\x01\x02\x03"),
    ]
    assert decode(encode(simple)) == simple
    arrays = [
        GlobalSegments.from_arrays(1, [1, 2], rng.normal(size=(2, 3)), rng.normal(size=(2, 9))),
        LocalSegments.from_arrays(2, [], np.zeros((0, 3)), np.zeros((0, 9))),
        SubjectTopology.from_arrays(1, [3], [[1, 2, 3]], np.eye(3)),
    ]
    for sent, got in zip(arrays, decode(encode(arrays)), strict=True):
        assert sent.same_as(got)  # type: ignore[attr-defined]
    recons = [LabeledRecons(labeled), UnlabeledRecons(unlabeled)]
    for sent_r, got_r in zip(recons, decode(encode(recons)), strict=True):
        assert sent_r.same_as(got_r)  # type: ignore[attr-defined]
    assert len(encode([recons[0]])) == 8 + 8 + 4 + 3 * 116


def test_an_unknown_object_is_kept_and_the_rest_still_decodes() -> None:
    wire = packet(obj(777, b"\xff" * 13), obj(5, struct.pack("<I", 3)))
    assert decode(wire) == [UnknownObject(777, b"\xff" * 13), FrameInfo(3)]


def test_a_longer_object_from_a_newer_server_is_accepted() -> None:
    wire = packet(obj(5, struct.pack("<IQ", 3, 99)), obj(5, struct.pack("<I", 4)))
    assert decode(wire) == [FrameInfo(3), FrameInfo(4)]


@pytest.mark.parametrize(
    ("wire", "cause"),
    [
        (b"\x00" * 8, "packet id"),
        (packet(obj(5, b"\x01\x02")), "FrameInfo"),
        (packet(obj(5, struct.pack("<I", 3)))[:-1], "announces"),
        (packet(obj(5, struct.pack("<I", 3))) + b"\x00", "announces"),
        (packet(b"\x05\x00\x00\x00\xff\x00\x00\x00"), "claims"),
        (packet(obj(9, struct.pack("<II", 1, 2**31))), "cannot fit"),
        (packet(obj(2, struct.pack("<II", 1, 50) + b"abc")), "subject name"),
        (packet(b"\x01\x02"), "stray"),
        (struct.pack("<II", 0x1A2B0001, 2**31), "exceeds"),
    ],
)
def test_malformed_packets_name_the_cause(wire: bytes, cause: str) -> None:
    with pytest.raises(ViconDecodeError, match=cause) as info:
        decode(wire)
    assert isinstance(info.value, MocapbenchError)


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_raise_only_the_codec_error(data: bytes) -> None:
    for wire in (data, packet(data), packet(obj(2, data)), packet(obj(9, data))):
        with contextlib.suppress(ViconDecodeError):
            decode(wire)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_mutated_frame_packets_raise_only_the_codec_error(data: st.DataObject) -> None:
    seed = bytearray(
        encode(
            [
                Contents(((5, 1),), frozenset({2})),
                SubjectInfo(1, "W", (SubjectSegment(0, 1, "Hips"), SubjectSegment(1, 2, "L"))),
                FrameInfo(1),
                GlobalSegments.from_arrays(1, [1, 2], np.ones((2, 3)), np.ones((2, 9))),
                LatencyInfo((("a", 1.0),)),
            ]
        )
    )
    for _ in range(data.draw(st.integers(1, 6))):
        pos = data.draw(st.integers(0, len(seed) - 1))
        seed[pos] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(seed)))
    source = ViconSource()  # what decodes goes on through the client's packet path
    for wire in (bytes(seed), bytes(seed[:cut])):
        with contextlib.suppress(ViconDecodeError):
            source._handle_packet(decode(wire), 0)
