"""Bad input: nothing but NatNetError leaves the codec, whatever the bytes."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from natnet_testing import full_frame, mutate

from mocapbench.adapters.mocap.natnet import NatNetError, WireDecoder, codec
from mocapbench.adapters.mocap.natnet.codec import FrameOfData, MessageId, Version

VERSIONS = [Version(2, 5), Version(2, 10), Version(3, 0), Version(4, 0), Version(4, 1)]
SEED_FILES = [
    "mocapframe_packet_v3.bin",
    "mocapframe_packet_occluded_v3.bin",
    "modeldef_packet_v3.bin",
    "serverinfo_packet_v3.bin",
    "echoresponse_packet_v3.bin",
    "connect_packet_v3.bin",
]


def decode_or_natnet_error(datagram: bytes, version: Version | None) -> None:
    with contextlib.suppress(NatNetError):
        codec.decode(datagram, version)


@settings(max_examples=300, deadline=None)
@given(
    message_id=st.sampled_from([int(m) for m in MessageId] + [99]),
    payload=st.binary(max_size=400),
    version=st.sampled_from(VERSIONS),
)
def test_arbitrary_payloads_raise_only_natnet_error(message_id, payload, version):
    datagram = message_id.to_bytes(2, "little") + len(payload).to_bytes(2, "little") + payload
    decode_or_natnet_error(datagram, version)


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=64))
def test_arbitrary_datagrams_raise_only_natnet_error(data):
    decode_or_natnet_error(data, Version(4, 1))
    decode_or_natnet_error(data, None)


def test_mutated_real_and_synthetic_packets_raise_only_natnet_error(natnet_packet):
    seeds = [natnet_packet(name) for name in SEED_FILES]
    seeds += [codec.encode(full_frame(), v) for v in VERSIONS]
    rng = np.random.default_rng(2016)
    decoded = rejected = 0
    for i in range(3000):
        datagram = mutate(seeds[i % len(seeds)], rng)
        for version in (Version(3, 0), Version(4, 1)):
            try:
                codec.decode(datagram, version)
                decoded += 1
            except NatNetError:
                rejected += 1
    assert decoded > 0 and rejected > 0  # the mutations hit both sides of the line


def test_wire_decoder_counts_malformed_and_goes_on(natnet_packet):
    decoder = WireDecoder()
    decoder.feed(natnet_packet("serverinfo_packet_v3.bin"))
    rng = np.random.default_rng(7)
    frame = natnet_packet("mocapframe_packet_v3.bin")
    failures = 0
    for _ in range(500):
        try:
            decoder.feed(mutate(frame, rng))
        except NatNetError:
            failures += 1
    decoder.feed(frame)
    assert decoder.summary()["malformed"] == failures > 0


@settings(max_examples=60, deadline=None)
@given(
    n_bodies=st.integers(0, 5),
    n_bones=st.integers(0, 30),
    n_markers=st.integers(0, 60),
    number=st.integers(0, 2**31 - 1),
    version=st.sampled_from(VERSIONS),
)
def test_frames_of_any_size_round_trip(n_bodies, n_bones, n_markers, number, version):
    rng = np.random.default_rng(number)
    bodies = codec.rigid_body_records(
        range(n_bodies), rng.normal(size=(n_bodies, 3)), rng.normal(size=(n_bodies, 4))
    )
    bones = codec.rigid_body_records(
        range(n_bones), rng.normal(size=(n_bones, 3)), rng.normal(size=(n_bones, 4))
    )
    markers = codec.labeled_marker_records(
        [1] * n_markers, range(n_markers), rng.normal(size=(n_markers, 3))
    )
    sent = FrameOfData(
        number,
        rigid_bodies=bodies,
        skeletons=[codec.SkeletonData(1, bones)],
        labeled_markers=markers,
        timestamp=float(number) / 120,
    )
    got = codec.decode_frame(codec.encode_frame(sent, version), version)
    assert got.frame_number == number
    np.testing.assert_array_equal(got.rigid_bodies["position"], bodies["position"])
    np.testing.assert_array_equal(got.skeletons[0].bones["rotation"], bones["rotation"])
    np.testing.assert_array_equal(got.labeled_markers["position"], markers["position"])
    assert got.timestamp == pytest.approx(sent.timestamp, rel=1e-6)


def test_a_huge_2x_bone_count_is_refused_before_any_allocation():
    # found by the fuzz benchmark: a 2.x skeleton claiming ~1e9 bones tried to allocate 37 GiB
    frame = FrameOfData(1, skeletons=[codec.SkeletonData(1, full_frame().rigid_bodies)])
    payload = bytearray(codec.encode_frame(frame, Version(2, 10)))
    bones_at = 4 + 4 + 4 + 4 + 4 + 4  # frame, 3 empty counts, skeleton count, skeleton id
    payload[bones_at : bones_at + 4] = (1_049_681_444).to_bytes(4, "little")
    with pytest.raises(NatNetError, match="do not fit"):
        codec.decode_frame(bytes(payload), Version(2, 10))
