"""Tracker UDP object stream: the documented byte offsets, round trips, bad datagrams, and
emulator -> client on loopback UDP with frames split over datagrams."""

from __future__ import annotations

import asyncio
import functools
import itertools
import socket
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapbench.adapters.mocap.source import open_source
from mocapbench.adapters.mocap.vicon import (
    TrackerDecodeError,
    ViconTrackerEmulator,
    ViconTrackerSource,
)
from mocapbench.adapters.mocap.vicon.tracker import (
    OBJECTS_PER_DATAGRAM,
    TrackerObject,
    TrackerPacket,
    decode,
    encode,
    split_frame,
)
from mocapbench.motion import Frame, MocapbenchError


def walker(rate_hz: float = 100.0):  # type: ignore[no-untyped-def]
    from mocapbench.motion.walker import skeleton_template, stream_frames

    return skeleton_template("vicon"), stream_frames(4.0, skeleton="vicon", rate_hz=rate_hz)


def test_first_name_is_at_byte_8_and_its_x_translation_at_byte_32() -> None:
    obj = TrackerObject("Wand", (1.5, -2.0, 3.25), (0.1, 0.2, 0.3))
    wire = encode(TrackerPacket(77, (obj,)))
    assert len(wire) == 5 + 75
    assert struct.unpack_from("<IBBH", wire, 0) == (77, 1, 0, 72)
    assert wire[8:32] == b"Wand" + b"\0" * 20
    assert struct.unpack_from("<6d", wire, 32) == (1.5, -2.0, 3.25, 0.1, 0.2, 0.3)
    assert decode(wire) == TrackerPacket(77, (obj,))


def test_a_long_name_keeps_its_terminating_nul() -> None:
    wire = encode(TrackerPacket(1, (TrackerObject("x" * 40, (0, 0, 0), (0, 0, 0)),)))
    assert decode(wire).objects[0].name == "x" * 23


def test_an_item_that_is_not_an_object_is_skipped_by_its_size() -> None:
    other = struct.pack("<BH", 9, 5) + b"abcde"
    obj = encode(TrackerPacket(3, (TrackerObject("A", (1, 2, 3), (0, 0, 0)),)))[5:]
    wire = struct.pack("<IB", 3, 2) + other + obj
    packet = decode(wire)
    assert packet.skipped_items == 1 and [o.name for o in packet.objects] == ["A"]


@pytest.mark.parametrize(
    ("wire", "cause"),
    [
        (b"\x01\x02", "shorter than its header"),
        (struct.pack("<IB", 1, 1), "header beyond"),
        (struct.pack("<IBBH", 1, 1, 0, 72) + b"\0" * 10, "72 bytes claimed"),
        (struct.pack("<IBBH", 1, 1, 0, 8) + b"\0" * 8, "needs 72"),
    ],
)
def test_bad_datagrams_name_the_cause(wire: bytes, cause: str) -> None:
    with pytest.raises(TrackerDecodeError, match=cause) as info:
        decode(wire)
    assert isinstance(info.value, MocapbenchError)


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=400))
def test_random_bytes_raise_only_the_codec_error(data: bytes) -> None:
    for wire in (data, struct.pack("<IB", 1, 3) + data):
        try:
            decode(wire)
        except TrackerDecodeError:
            continue


def test_a_frame_of_24_objects_is_split_into_datagrams_under_1024_bytes() -> None:
    objects = tuple(TrackerObject(f"o{k}", (k, 0, 0), (0, 0, 0)) for k in range(24))
    datagrams = split_frame(5, objects)
    assert len(datagrams) == -(-24 // OBJECTS_PER_DATAGRAM) and all(
        len(d) <= 1024 for d in datagrams
    )
    merged = [o for d in datagrams for o in decode(d).objects]
    assert merged == list(objects) and {decode(d).frame_number for d in datagrams} == {5}


def test_emulator_to_client_on_loopback_rebuilds_the_walker_frames() -> None:
    skeleton, frames = walker()
    sent = list(itertools.islice(frames, 40))

    async def main() -> tuple[ViconTrackerSource, list[Frame]]:
        source = ViconTrackerSource("udp://127.0.0.1:0", skeleton=skeleton)
        async with source:
            emulator = ViconTrackerEmulator(
                skeleton, iter(sent), target=source.local_address, rate_hz=200.0
            )
            sender = asyncio.create_task(emulator.run())
            got: list[Frame] = []

            async def gather() -> None:
                async for frame in source.frames():
                    got.append(frame)
                    if frame.frame_number == sent[-1].frame_number:
                        return

            await asyncio.wait_for(gather(), 10)
            await sender
        return source, got

    source, got = asyncio.run(main())
    assert [f.frame_number for f in got] == [f.frame_number for f in sent]
    for frame, expected in zip(got, sent, strict=True):
        np.testing.assert_allclose(frame.position, expected.position, atol=1e-9)
        dots = np.abs(np.sum(frame.orientation * expected.orientation, axis=1))
        np.testing.assert_allclose(dots, 1.0, atol=1e-9)
        assert frame.valid.all()
    assert source.health.snapshot().dropped == 0


def test_client_counts_bad_datagrams_and_unknown_objects_and_marks_zeros_occluded() -> None:
    skeleton, _ = walker()

    async def main() -> tuple[ViconTrackerSource, list[Frame]]:
        source = ViconTrackerSource("udp://127.0.0.1:0", skeleton=skeleton)
        async with source:
            out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            hips = TrackerObject(skeleton.names[0], (100.0, 200.0, 900.0), (0.0, 0.0, np.pi / 2))
            spine = TrackerObject(skeleton.names[1], (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
            stray = TrackerObject("Wand", (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
            for number in (1, 2):
                out.sendto(b"\x00\x01", source.local_address)
                out.sendto(
                    encode(TrackerPacket(number, (hips, spine, stray))), source.local_address
                )
            out.close()
            got: list[Frame] = []

            async def gather() -> None:
                async for frame in source.frames():
                    got.append(frame)
                    if len(got) == 2:
                        return

            await asyncio.wait_for(gather(), 5)
        return source, got

    source, got = asyncio.run(main())
    first = got[0]
    np.testing.assert_allclose(first.position[0], [0.1, 0.2, 0.9])
    np.testing.assert_allclose(first.orientation[0], [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    assert first.valid[0] and not first.valid[1] and np.isnan(first.position[1]).all()
    assert source.health.malformed == 2 and source.unmatched_objects == {"Wand"}


def test_registry_name_opens_the_tracker_source() -> None:
    source = open_source("vicon-tracker", listen="udp://127.0.0.1:0", skeleton="vicon")
    assert isinstance(source, ViconTrackerSource) and source.skeleton is not None


@functools.cache
def first_walker_datagram():  # type: ignore[no-untyped-def]
    skeleton, frames = walker()
    return skeleton, ViconTrackerEmulator(skeleton, frames).datagrams(next(frames))[0]


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_mutated_datagrams_are_counted_or_used_by_the_client_never_raised(
    data: st.DataObject,
) -> None:
    skeleton, datagram = first_walker_datagram()
    source = ViconTrackerSource("udp://127.0.0.1:0", skeleton=skeleton)
    seed = bytearray(datagram)
    for _ in range(data.draw(st.integers(1, 6))):
        seed[data.draw(st.integers(0, len(seed) - 1))] = data.draw(st.integers(0, 255))
    source.on_datagram(bytes(seed[: data.draw(st.integers(0, len(seed)))]), 0)
    source.on_datagram(bytes(seed), 0)
    snapshot = source.health.snapshot()
    assert snapshot.malformed + source._delivery.qsize() + (source._pending is not None) >= 1
