"""The NatNet codec against real Motive 2.1 / NatNet 3.0 captures and across bitstream versions."""

from __future__ import annotations

import dataclasses
import struct

import numpy as np
import pytest
from natnet_testing import full_frame, model_definitions

from mocapbench.adapters.mocap.natnet import codec
from mocapbench.adapters.mocap.natnet.codec import (
    EchoRequest,
    EchoResponse,
    FrameOfData,
    MarkerSetDescription,
    MessageId,
    ModelDefinitions,
    NatNetError,
    Request,
    Response,
    RigidBodyDescription,
    SenderInfo,
    ServerInfo,
    SkeletonDescription,
    UnknownDescription,
    Version,
)
from mocapbench.motion import MocapbenchError

V3 = Version(3, 0)
F32 = np.float32


def assert_as_printed(values, printed: str) -> None:
    """Each float equals the recorded decimal when rounded to as many significant digits."""
    for value, text in zip(np.asarray(values).tolist(), printed.split(), strict=True):
        digits = len(text.lstrip("-").replace(".", "").lstrip("0"))
        assert float(f"{value:.{digits}g}") == float(text), (value, text)


def test_real_frame_decodes_to_the_recorded_values(natnet_packet):
    frame = codec.decode(natnet_packet("mocapframe_packet_v3.bin"), V3)
    assert isinstance(frame, FrameOfData)
    assert frame.frame_number == 162734
    assert frame.marker_sets == []
    assert frame.unlabeled_markers.shape == (5, 3)
    (rb,) = frame.rigid_bodies
    assert rb["id"] == 2
    assert_as_printed(rb["position"], "0.1744466 1.4471314 -0.7343040")
    assert_as_printed(rb["rotation"], "-0.05459423 0.5099482 0.04370357 -0.8573577")
    assert_as_printed([rb["mean_error"]], "0.0005152203")
    assert rb["params"] == 1
    assert frame.skeletons == []
    markers = frame.labeled_markers
    assert len(markers) == 6
    assert (markers[0]["id"] >> 16, markers[0]["id"] & 0xFFFF, markers[0]["params"]) == (2, 1, 10)
    assert (markers[5]["id"] >> 16, markers[5]["id"] & 0xFFFF, markers[5]["params"]) == (
        0,
        50007,
        18,
    )
    assert_as_printed([frame.timestamp], "1356.117")
    assert frame.end_of_data_tag == 0
    assert frame.camera_mid_exposure == 1416497730518
    assert frame.camera_data_received == 1416497745808
    assert frame.transmit_timestamp == 1416497748722
    assert frame.force_plates == [] and frame.devices == []
    assert not frame.is_recording and not frame.tracked_models_changed


def test_real_occluded_frame_has_its_marker_sets_and_flags(natnet_packet):
    frame = codec.decode(natnet_packet("mocapframe_packet_occluded_v3.bin"), V3)
    assert isinstance(frame, FrameOfData)
    assert [ms.name for ms in frame.marker_sets] == ["FakeTree", "all"]
    assert all(ms.positions.shape == (5, 3) for ms in frame.marker_sets)
    assert frame.rigid_bodies["id"].tolist() == [7]
    flags = frame.labeled_markers["params"].tolist()
    assert flags[0] & codec.OCCLUDED and not any(f & codec.OCCLUDED for f in flags[1:])


def test_real_frames_and_model_definitions_re_encode_byte_for_byte(natnet_packet):
    for name in ("mocapframe_packet_v3.bin", "mocapframe_packet_occluded_v3.bin"):
        raw = natnet_packet(name)
        assert codec.encode(codec.decode(raw, V3), V3) == raw
    raw = natnet_packet("modeldef_packet_v3.bin")
    assert codec.encode(codec.decode(raw, V3), V3) == raw


def test_real_model_definitions(natnet_packet):
    defs = codec.decode(natnet_packet("modeldef_packet_v3.bin"), V3)
    assert isinstance(defs, ModelDefinitions)
    rb, quad, everything = defs.descriptions
    assert isinstance(rb, RigidBodyDescription)
    assert (rb.name, rb.id, rb.parent_id, rb.offset) == ("RaceQuad", 2, -1, (0.0, 0.0, 0.0))
    assert len(rb.markers) == 5 and all(m.active_label == 0 for m in rb.markers)
    assert quad == MarkerSetDescription("RaceQuad", tuple(f"Marker{i}" for i in range(1, 6)))
    assert everything == MarkerSetDescription("all", tuple(f"RaceQuad_{i}" for i in range(1, 6)))


def test_real_server_info_is_cut_at_the_nul(natnet_packet):
    info = codec.decode(natnet_packet("serverinfo_packet_v3.bin"), None)
    assert info == ServerInfo("Motive", (2, 1, 0, 0), V3, 3312787, 1511, True, "239.255.42.99")
    # encoding writes a clean name buffer; decoding it again gives the same values
    assert codec.decode(codec.encode(info), None) == info


def test_real_handshake_and_clock_sync_packets(natnet_packet):
    hello = SenderInfo(MessageId.CONNECT, "NatNetLib", (3, 0, 0, 0), (3, 0, 0, 0))
    assert codec.decode(natnet_packet("connect_packet_v3.bin"), None) == hello
    discovery = codec.decode(natnet_packet("discovery_packet_v3.bin"), None)
    assert isinstance(discovery, SenderInfo) and discovery.message_id == MessageId.DISCOVERY
    assert codec.encode(hello) == natnet_packet("connect_packet_v3.bin")
    request = codec.decode(natnet_packet("echorequest_packet_v3.bin"), None)
    response = codec.decode(natnet_packet("echoresponse_packet_v3.bin"), None)
    assert isinstance(request, EchoRequest) and isinstance(response, EchoResponse)
    assert response.client_timestamp == request.client_timestamp
    assert response.server_ticks > 0
    assert codec.encode(response) == natnet_packet("echoresponse_packet_v3.bin")
    bare = codec.decode(natnet_packet("requestmodeldef_packet_v3.bin"), None)
    assert bare == codec.Bare(MessageId.REQUEST_MODELDEF)


def test_optitrack_python_sample_connect_is_read_with_its_offset_version():
    payload = bytearray(270)
    payload[0:4] = b"Ping"
    payload[265:269] = bytes([4, 1, 0, 0])
    datagram = struct.pack("<HH", 0, 271) + bytes(payload) + b"\0"
    hello = codec.decode(datagram, None)
    assert isinstance(hello, SenderInfo)
    assert (hello.name, hello.natnet_version) == ("Ping", (4, 1, 0, 0))


VERSIONS = [
    Version(2, 5),
    Version(2, 6),
    Version(2, 7),
    Version(2, 10),
    Version(2, 11),
    Version(3, 0),
    Version(3, 1),
    Version(4, 0),
    Version(4, 1),
]


@pytest.mark.parametrize("version", VERSIONS, ids=str)
def test_frame_round_trips_in_every_version(version):
    sent = full_frame()
    got = codec.decode(codec.encode(sent, version), version)
    assert isinstance(got, FrameOfData)
    layout = codec.frame_layout(version)
    assert got.frame_number == sent.frame_number
    assert [ms.name for ms in got.marker_sets] == ["Walker", "all"]
    np.testing.assert_array_equal(got.marker_sets[0].positions, sent.marker_sets[0].positions)
    np.testing.assert_array_equal(got.unlabeled_markers, sent.unlabeled_markers)
    for field in ("id", "position", "rotation", "mean_error"):
        np.testing.assert_array_equal(got.rigid_bodies[field], sent.rigid_bodies[field])
    if layout.rigid_body_params:
        np.testing.assert_array_equal(got.rigid_bodies["params"], [1, 0])
    np.testing.assert_array_equal(
        got.skeletons[0].bones["position"], sent.skeletons[0].bones["position"]
    )
    np.testing.assert_array_equal(got.labeled_markers["position"], sent.labeled_markers["position"])
    assert ("residual" in got.labeled_markers.dtype.names) == (version >= (3, 0))
    assert len(got.assets) == (1 if layout.assets else 0)
    assert len(got.force_plates) == (1 if layout.force_plates else 0)
    assert len(got.devices) == (1 if layout.devices else 0)
    if layout.force_plates:
        np.testing.assert_array_equal(
            got.force_plates[0].channels[1], sent.force_plates[0].channels[1]
        )
    assert got.timestamp == 12.5
    assert (got.transmit_timestamp is not None) == layout.hires_timestamps
    assert (got.precision_timestamp_seconds == 1700000000) == layout.precision_timestamps
    assert got.is_recording and got.tracked_models_changed


@pytest.mark.parametrize("version", VERSIONS, ids=str)
def test_the_version_of_a_lone_frame_is_inferred_from_its_size(version):
    payload = codec.encode_frame(full_frame(), version)
    inferred = codec.infer_frame_version(payload)
    # versions that share a layout are indistinguishable on the wire: same layout is enough
    same = dataclasses.replace(codec.frame_layout(inferred), version=version)
    assert same == codec.frame_layout(version)
    assert codec.encode_frame(codec.decode_frame(payload, inferred), version) == payload


def test_4_1_sizes_are_checked_and_unknown_trailing_bytes_skipped():
    version = Version(4, 1)
    frame = FrameOfData(5, rigid_bodies=full_frame().rigid_bodies)
    payload = bytearray(codec.encode_frame(frame, version))
    # layout: frame, marker sets (count, size), unlabeled (count, size), rigid bodies (count, size)
    rb_size_at = 4 + 8 + 8 + 4
    assert struct.unpack_from("<i", payload, rb_size_at)[0] == 2 * 38
    too_small = bytearray(payload)
    struct.pack_into("<i", too_small, rb_size_at, 2 * 38 - 1)
    with pytest.raises(NatNetError, match="more bytes than its size"):
        codec.decode_frame(bytes(too_small), version)
    # a newer server appending 6 bytes to the rigid-body block: skipped by size, values kept
    extended = payload[: rb_size_at + 4 + 76] + b"NEWFLD" + payload[rb_size_at + 4 + 76 :]
    struct.pack_into("<i", extended, rb_size_at, 76 + 6)
    got = codec.decode_frame(bytes(extended), version)
    assert got.skipped_bytes == 6
    np.testing.assert_array_equal(got.rigid_bodies["position"], frame.rigid_bodies["position"])


@pytest.mark.parametrize("version", [Version(3, 0), Version(4, 0), Version(4, 1)], ids=str)
def test_model_definitions_round_trip(version):
    sent = model_definitions()
    got = codec.decode(codec.encode(sent, version), version)
    assert isinstance(got, ModelDefinitions)
    assert got.descriptions[0] == sent.descriptions[0]
    skeleton = got.descriptions[2]
    assert isinstance(skeleton, SkeletonDescription)
    assert [b.name for b in skeleton.bones] == ["Hip", "Ab"]
    marker = skeleton.bones[0].markers[0]
    assert marker.offset == (0.5, 0.25, 0.0) and marker.active_label == 3
    assert marker.name == ("M1" if version >= (4, 0) else "")
    assert got.descriptions[3:] == sent.descriptions[3:]


def test_4_1_model_definitions_skip_an_unknown_dataset_by_its_size():
    version = Version(4, 1)
    known = MarkerSetDescription("Walker", ("a", "b"))
    sent = ModelDefinitions((UnknownDescription(42, b"future stuff"), known))
    got = codec.decode(codec.encode(sent, version), version)
    assert isinstance(got, ModelDefinitions)
    assert got.descriptions == (UnknownDescription(42, b"future stuff"), known)
    with pytest.raises(NatNetError, match="unknown dataset type 42"):
        codec.decode(codec.encode(sent, version), Version(4, 0))


def test_commands_responses_and_bare_messages():
    assert codec.decode(codec.encode(Request("FrameRate")), None) == Request("FrameRate")
    rate = codec.decode(codec.encode(Response.of_float(120.0)), None)
    assert isinstance(rate, Response) and rate.as_float() == 120.0
    code = codec.decode(codec.encode(Response.of_int(-1)), None)
    assert isinstance(code, Response) and code.as_int() == -1
    text = codec.decode(codec.encode(Response.of_text("Bitstream,4.1")), None)
    assert isinstance(text, Response) and text.text == "Bitstream,4.1"
    with pytest.raises(NatNetError):
        text.as_int()
    assert codec.encode(codec.Bare(MessageId.UNRECOGNIZED_REQUEST)) == b"\x64\x00\x00\x00"
    unknown = codec.decode(b"\x63\x00\x02\x00hi", None)
    assert unknown == codec.UnknownMessage(99, b"hi")


def test_bad_input_raises_the_codecs_own_error():
    assert issubclass(NatNetError, MocapbenchError)
    for bad in (b"", b"\x07", b"\x07\x00\x10\x00short", b"\x07\x00\x04\x00\xff\xff\xff\xff"):
        with pytest.raises(NatNetError):
            codec.decode(bad, V3)
    with pytest.raises(NatNetError, match="version"):
        codec.decode(b"\x07\x00\x04\x00\x00\x00\x00\x00", None)
    with pytest.raises(NatNetError):
        Version.parse("four")
    with pytest.raises(NatNetError, match=r"older than 2\.0"):
        codec.frame_layout(Version(1, 9))
    with pytest.raises(NatNetError, match="NUL"):
        codec.encode(ModelDefinitions((MarkerSetDescription("a\0b"),)), V3)


def test_a_frame_over_64_kib_is_refused_rather_than_cut():
    many = np.zeros((6000, 3), np.float32)
    with pytest.raises(NatNetError, match="64 KiB"):
        codec.encode(FrameOfData(1, unlabeled_markers=many), V3)


def test_version_parse_and_order():
    assert Version.parse("2.10") == Version(2, 10) > Version(2, 9)
    assert str(Version.parse("3.0.0.0")) == "3.0"
    assert Version(4, 1).has_block_sizes and not Version(4, 0).has_block_sizes
