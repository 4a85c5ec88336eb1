"""WireDecoder: the JSON objects `mocapbench decode` prints for NatNet, and its summary."""

from __future__ import annotations

import json

import pytest

from mocapbench.adapters.mocap.natnet import NatNetError, WireDecoder, codec
from mocapbench.adapters.mocap.natnet.codec import FrameOfData, Response, Version

FRAME_KEYS = {
    "frame",
    "timestamp",
    "rigid_bodies",
    "skeletons",
    "labeled_markers",
    "unlabeled_markers",
    "camera_mid_exposure",
    "camera_data_received",
    "transmit_timestamp",
}


def test_a_session_decodes_with_latencies_from_the_server_clock(natnet_packet):
    decoder = WireDecoder()
    (info,) = decoder.feed(natnet_packet("serverinfo_packet_v3.bin"))
    assert info["type"] == "server_info" and info["clock_frequency"] == 3312787
    (frame,) = decoder.feed(natnet_packet("mocapframe_packet_v3.bin"))
    assert frame.keys() >= FRAME_KEYS
    json.dumps(frame)  # JSON-ready: plain ints, floats, lists
    assert frame["frame"] == 162734
    (rb,) = frame["rigid_bodies"]
    assert set(rb) >= {"id", "position", "rotation", "mean_error", "tracking_valid"}
    assert rb["id"] == 2 and rb["tracking_valid"] is True
    marker = frame["labeled_markers"][5]
    assert (marker["model_id"], marker["marker_id"]) == (0, 50007)
    assert marker["params"] == 18 and marker["point_cloud_solved"] and marker["unlabeled"]
    assert not marker["occluded"] and not marker["model_solved"]
    assert len(frame["unlabeled_markers"]) == 5
    assert frame["software_latency_ms"] == pytest.approx(
        (1416497748722 - 1416497745808) * 1000 / 3312787
    )
    assert frame["system_latency_ms"] == pytest.approx(
        (1416497748722 - 1416497730518) * 1000 / 3312787
    )
    assert "bitstream_inferred" not in frame


def test_a_lone_frame_infers_its_version_and_has_no_latency(natnet_packet):
    decoder = WireDecoder()
    (frame,) = decoder.feed(natnet_packet("mocapframe_packet_v3.bin"))
    assert frame["bitstream_inferred"] is True
    assert "software_latency_ms" not in frame
    assert frame["rigid_bodies"][0]["id"] == 2


def test_summary_counts_types_gaps_and_malformed(natnet_packet):
    decoder = WireDecoder(Version(4, 1))
    for number in (10, 11, 11, 14, 12):
        decoder.feed(codec.encode(FrameOfData(number), Version(4, 1)))
    decoder.feed(codec.encode(Response.of_text("Bitstream,3.0")))
    with pytest.raises(NatNetError):
        decoder.feed(b"\x07\x00\xff\x00truncated")
    summary = decoder.summary()
    assert summary["messages"] == {"frame_of_data": 5, "response": 1}
    assert (summary["frames"], summary["gaps"], summary["dropped"]) == (5, 1, 2)
    assert (summary["duplicates"], summary["out_of_order"], summary["malformed"]) == (1, 1, 1)
    assert summary["bitstream"] == "3.0"  # the server confirmed a bitstream change


def test_skeleton_bones_carry_their_bone_id():
    bones = codec.rigid_body_records(
        [(3 << 16) | 1, (3 << 16) | 2], [[0, 1, 0]] * 2, [[0, 0, 0, 1]] * 2
    )
    frame = FrameOfData(1, skeletons=[codec.SkeletonData(3, bones)])
    (obj,) = WireDecoder(Version(3, 0)).feed(codec.encode(frame, Version(3, 0)))
    assert [b["bone_id"] for b in obj["skeletons"][0]["bones"]] == [1, 2]
    assert obj["skeletons"][0]["id"] == 3


def test_2x_frames_say_what_the_version_does_not_carry():
    markers = codec.labeled_marker_records([1], [1], [[0, 0, 0]])
    frame = FrameOfData(1, labeled_markers=markers)
    (obj,) = WireDecoder(Version(2, 10)).feed(codec.encode(frame, Version(2, 10)))
    assert obj["labeled_markers"][0]["residual"] is None  # residual arrived with 3.0
    assert obj["transmit_timestamp"] is None
