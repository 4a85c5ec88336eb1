"""The QTM RT codec against packets laid out by hand from the protocol's struct formats."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from qualisys_testing import hand_packet

from mocapbench.adapters.mocap.qualisys import codec
from mocapbench.adapters.mocap.qualisys.codec import (
    ComponentType,
    DataPacket,
    PacketSplitter,
    PacketType,
    QtmDecodeError,
    RawComponent,
    SixDComponent,
    SkeletonComponent,
    SkeletonSegments,
)
from mocapbench.motion import MocapbenchError


def test_decodes_a_hand_made_data_packet():
    packet = codec.decode_packet(hand_packet())
    assert packet.type == PacketType.DATA
    data = codec.decode_data(packet.body)
    assert (data.timestamp_us, data.frame_number) == (123_456_789, 17)
    six_d, six_d_res, raw, skeletons = data.components
    assert isinstance(six_d, SixDComponent) and six_d.residuals is None
    assert (six_d.drop_rate, six_d.out_of_sync_rate) == (3, 4)
    np.testing.assert_array_equal(six_d.positions, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(six_d.rotations[1], [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert isinstance(six_d_res, SixDComponent)
    assert six_d_res.type == ComponentType.SIX_D_RESIDUAL
    np.testing.assert_array_equal(six_d_res.residuals, [0.25])
    assert raw == RawComponent(1, struct.pack("<IHH3f", 1, 0, 0, 1.5, 2.5, 3.5))
    assert isinstance(skeletons, SkeletonComponent)
    first, empty = skeletons.skeletons
    np.testing.assert_array_equal(first.ids, [1, 2])
    np.testing.assert_array_equal(first.positions, [[10, 20, 30], [11, 21, 31]])
    np.testing.assert_array_equal(first.rotations, [[0, 0, 0, 1], [0, 0, 1, 0]])
    assert len(empty.ids) == 0
    assert data.first(SixDComponent, ComponentType.SIX_D_RESIDUAL) is six_d_res


def test_encoding_reproduces_the_hand_made_bytes():
    data = codec.decode_data(codec.decode_packet(hand_packet()).body)
    assert codec.encode_data(data) == hand_packet()


def test_round_trip_keeps_nan_for_untracked_bodies():
    rotations = np.full((2, 3, 3), np.nan)
    rotations[0] = np.eye(3)
    positions = np.array([[1.0, 2.0, 3.0], [np.nan] * 3])
    sent = DataPacket(5, 9, (SixDComponent(positions, rotations, np.array([0.5, np.nan])),))
    (back,) = codec.decode_data(codec.decode_packet(codec.encode_data(sent)).body).components
    assert isinstance(back, SixDComponent)
    np.testing.assert_array_equal(back.positions, positions)
    np.testing.assert_array_equal(back.rotations, rotations)
    assert back.residuals is not None and math.isnan(back.residuals[1])


def test_text_event_and_packet_framing():
    assert codec.encode_text(PacketType.COMMAND, "Version 1.25") == (
        struct.pack("<II", 21, 1) + b"Version 1.25\0"
    )
    assert codec.decode_text(b"Version set to 1.25\0") == "Version set to 1.25"
    assert codec.decode_text(b"no terminator") == "no terminator"
    assert codec.encode_event(codec.QtmEvent.CONNECTED) == struct.pack("<IIB", 9, 6, 1)
    assert codec.decode_event(b"\x01") == 1


def test_splitter_joins_packets_cut_anywhere():
    stream = codec.encode_text(PacketType.COMMAND, "QTM RT Interface connected") + hand_packet()
    stream += codec.encode_text(PacketType.XML, "<x/>")
    for cut in (1, 7, 8, 9, 30, len(stream) - 1):
        splitter = PacketSplitter()
        packets = splitter.feed(stream[:cut]) + splitter.feed(stream[cut:])
        assert [p.type for p in packets] == [1, 3, 2]
        assert splitter.pending == 0
    one_byte_at_a_time = PacketSplitter()
    packets = [p for b in stream for p in one_byte_at_a_time.feed(bytes([b]))]
    assert codec.decode_data(packets[1].body).frame_number == 17


@pytest.mark.parametrize(
    ("damage", "cause"),
    [
        (lambda b: b[:12], "shorter than its header"),
        (lambda b: b[:24] + struct.pack("<I", 99999) + b[28:], "component 0"),
        (lambda b: b[:8] + struct.pack("<qII", 0, 0, 9) + b[24:], "beyond the end"),
        (lambda b: b[:32] + struct.pack("<i", 100) + b[36:], "6D component: 100 records"),
        (lambda b: b[:32] + struct.pack("<i", -1) + b[36:], "negative count"),
    ],
)
def test_malformed_data_names_the_cause(damage, cause):
    body = damage(hand_packet())[8:]
    with pytest.raises(QtmDecodeError, match=cause) as raised:
        codec.decode_data(body)
    assert isinstance(raised.value, MocapbenchError)


def test_bad_headers_are_refused():
    with pytest.raises(QtmDecodeError, match="smaller than its 8-byte header"):
        PacketSplitter().feed(struct.pack("<II", 4, 1))
    with pytest.raises(QtmDecodeError, match="beyond"):
        PacketSplitter().feed(struct.pack("<II", codec.MAX_PACKET_SIZE + 1, 3))
    with pytest.raises(QtmDecodeError, match="says 30 bytes but 8 arrived"):
        codec.decode_packet(struct.pack("<II", 30, 3))
    with pytest.raises(QtmDecodeError, match="not UTF-8"):
        codec.decode_text(b"\xff\xfe\0")
    with pytest.raises(QtmDecodeError, match="expected 1"):
        codec.decode_event(b"")


def test_skeleton_segments_with_unknown_extra_skeleton_count_fail_cleanly():
    payload = struct.pack("<i", 3) + struct.pack("<i", 1) + struct.pack("<I3f4f", 1, *[0.0] * 7)
    body = struct.pack("<qII", 0, 1, 1) + struct.pack("<II", 8 + len(payload), 18) + payload
    with pytest.raises(QtmDecodeError, match="skeleton 1: segment count beyond"):
        codec.decode_data(body)


def test_encoded_skeleton_is_what_the_struct_layout_says():
    segments = SkeletonSegments(
        np.array([4]), np.array([[1.0, 2.0, 3.0]]), np.array([[0.0, 0.0, 0.0, 1.0]])
    )
    raw = codec.encode_component(SkeletonComponent((segments,)))
    assert raw == struct.pack("<IIii I3f4f", 8 + 4 + 4 + 32, 18, 1, 1, 4, 1, 2, 3, 0, 0, 0, 1)


def test_a_bad_header_after_good_packets_hands_the_good_ones_over():
    good = codec.encode_text(PacketType.COMMAND, "Version set to 1.25") + hand_packet()
    with pytest.raises(codec.StreamDesyncError) as raised:
        PacketSplitter().feed(good + struct.pack("<II", 2, 3) + b"rest")
    assert [p.type for p in raised.value.packets] == [PacketType.COMMAND, PacketType.DATA]
