"""LSL outlets seen by real pylsl inlets in the same test (liblsl, loopback only: see
tests/lsl_testing.py): every frame received with its values, read through the channel
metadata as the XDF MoCap convention defines it; time stamps as the documented mapping says;
markers in order; the inlet's recording written as XDF and imported back; and
``mocapbench adapter --lsl`` against a real NatNet emulator, checked against the frame bus."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import numpy as np
import pytest

from tests.lsl_testing import (
    RESOLVE_S,
    assert_bus_frames_on_lsl,
    channel_columns,
    confine_lsl,
    open_inlet,
    pull,
)

confine_lsl()  # before liblsl reads its configuration (at the first stream)

import pylsl  # noqa: E402

from mocapbench.adapters.lsl.outlet import SourceClock, source_id  # noqa: E402
from mocapbench.adapters.lsl.xdf import read_xdf_mocap  # noqa: E402
from mocapbench.adapters.mocap.zmq import ZmqSource  # noqa: E402
from mocapbench.daemon.lsl_publisher import EVENTS_STREAM, LslFramePublisher  # noqa: E402
from mocapbench.motion import Frame, Take  # noqa: E402
from mocapbench.motion.walker import BeltSchedule, synthesize  # noqa: E402
from tests.daemon.cli.test_adapter_cli import emulator_and_adapter, processes  # noqa: E402
from tests.xdf_writing import XdfStreamData, write_xdf  # noqa: E402


@pytest.fixture(scope="module")
def walk() -> Take:
    take = synthesize(BeltSchedule.of((4.0, 6)), skeleton="optitrack", rate_hz=120.0, seed=2)
    return take.slice(0, 480)


def frames_with_gaps(walk: Take) -> list[Frame]:
    """The walk as live frames: source frames 100 and 101 dropped, one joint occluded."""
    frames = []
    for frame in walk.frames():
        if frame.frame_number in (100, 101):
            continue
        valid = frame.valid.copy()
        if frame.frame_number == 50:
            valid[3] = False
        frames.append(
            Frame(
                frame.frame_number, frame.source_time, 0, frame.position, frame.orientation, valid
            )
        )
    return frames


def test_every_frame_and_marker_reaches_an_inlet_with_its_values(
    walk: Take, tmp_path: Path
) -> None:
    rng = np.random.default_rng(0)
    frames = frames_with_gaps(walk)
    # arrivals on this host: 20 s ago plus the source time, late by 0-4 ms of "network"
    base_ns = time.monotonic_ns() - 20_000_000_000
    delays = rng.uniform(0.0, 0.004, len(frames))
    delays[200] = 0.0  # the least-delayed frame decides the offset from here on
    events = [
        {"kind": "stage", "stage": "4kmh", "phase": "start"},
        *({"kind": "step", "n": n, "side": "left" if n % 2 else "right"} for n in range(5)),
        {"kind": "stage", "stage": "4kmh", "phase": "end"},
    ]
    publisher = LslFramePublisher("tcp://127.0.0.1:*", hwm=10_000)
    try:
        publisher.send_skeleton("walker", walk.skeleton, rate_hz=120.0)
        inlet = open_inlet("source_id", source_id("walker"))
        markers = open_inlet("name", EVENTS_STREAM)
        info = inlet.info(RESOLVE_S)
        assert (info.type(), info.nominal_srate(), info.channel_format()) == (
            "MoCap",
            120.0,
            pylsl.cf_double64,
        )
        for frame, delay in zip(frames, delays, strict=True):
            arrival = base_ns + int((frame.source_time + delay) * 1e9)
            publisher.send_frame("walker", Frame(**{**frame.__dict__, "host_time_ns": arrival}))
        for event in events:
            publisher.send_event(event)
        samples, stamps = pull(inlet, len(frames))
        texts, marker_stamps = pull(markers, len(events))
        header_xml = info.as_xml()
        columns = channel_columns(inlet)
    finally:
        publisher.close()
    values = np.asarray(samples)
    assert len(values) == len(frames)  # every frame
    np.testing.assert_array_equal(
        values[:, columns[("", "FrameNumber")]], [f.frame_number for f in frames]
    )
    for j, name in enumerate(walk.skeleton.names):
        for axis, kind in enumerate(("PositionX", "PositionY", "PositionZ")):
            sent = np.array([f.position[j, axis] if f.valid[j] else np.nan for f in frames])
            np.testing.assert_array_equal(values[:, columns[(name, kind)]], sent)
        # OrientationA is the scalar part: our (x, y, z, w) is (B, C, D, A)
        for axis, kind in enumerate(
            ("OrientationB", "OrientationC", "OrientationD", "OrientationA")
        ):
            sent = np.array([f.orientation[j, axis] if f.valid[j] else np.nan for f in frames])
            np.testing.assert_array_equal(values[:, columns[(name, kind)]], sent)
        confidence = values[:, columns[(name, "Confidence")]]
        np.testing.assert_array_equal(confidence, [float(f.valid[j]) for f in frames])
    # the documented mapping: source time + the smallest (arrival - source time) so far (all
    # 4 s of frames lie within one clock window), on the LSL clock
    brackets = []
    for _ in range(20):  # the LSL clock against time.monotonic, read between two readings
        before = time.monotonic()
        lsl = pylsl.local_clock()
        after = time.monotonic()
        brackets.append((after - before, lsl - (before + after) / 2))
    lsl_minus_monotonic = min(brackets)[1]
    source = np.array([f.source_time for f in frames])
    expected = source + base_ns / 1e9 + np.minimum.accumulate(delays) + lsl_minus_monotonic
    np.testing.assert_allclose(stamps, expected, atol=2e-4)
    assert [json.loads(text[0]) for text in texts] == events  # in order
    assert marker_stamps == sorted(marker_stamps)
    # the inlet's recording, written as XDF (header as the outlet described it), imported back
    path = tmp_path / "walker.xdf"
    write_xdf(path, [XdfStreamData(1, header_xml, values, np.asarray(stamps))])
    (stream,) = read_xdf_mocap(path)
    take = stream.take
    assert take.skeleton.names == walk.skeleton.names
    assert take.skeleton.parents == walk.skeleton.parents
    np.testing.assert_allclose(take.skeleton.offsets, walk.skeleton.offsets)
    np.testing.assert_array_equal(take.frame, [f.frame_number for f in frames])  # gap kept
    kept = np.array([f.frame_number for f in frames])
    valid = take.valid
    assert not valid[list(kept).index(50), 3] and valid.sum() == valid.size - 1
    np.testing.assert_array_equal(take.position[valid], walk.global_positions()[kept][valid])
    assert take.rate_hz == 120.0


def test_the_clock_map_follows_a_jump_of_the_source_clock() -> None:
    clock = SourceClock(window_s=10.0, jump_s=1.0)
    assert clock.lsl_time(5.0, 105.002) == pytest.approx(105.002)
    assert clock.lsl_time(5.01, 105.011) == pytest.approx(105.011)  # less delayed: new offset
    assert clock.lsl_time(5.02, 105.025) == pytest.approx(105.021)  # keeps the best one
    assert clock.lsl_time(0.0, 105.033) == pytest.approx(105.033)  # source restarted at 0
    assert clock.resets == 1
    assert clock.lsl_time(float("nan"), 106.0) == 106.0  # no source clock: arrival
    # the window forgets: 11 s later a worse offset is all there is
    assert clock.lsl_time(16.0, 116.043) == pytest.approx(116.043)


def test_adapter_lsl_publishes_what_the_frame_bus_carries() -> None:
    """The adapter's LSL stream against its ZeroMQ stream (the tested frame bus), frame by
    frame; Ctrl-C ends the source, which arrives as a marker."""
    with processes() as started:
        adapter, endpoint = emulator_and_adapter("natnet", started, ("--lsl",))
        inlet = open_inlet("source_id", source_id("natnet"))
        markers = open_inlet("name", EVENTS_STREAM)

        async def from_the_bus(count: int) -> tuple[dict[int, Frame], tuple[str, ...]]:
            received: dict[int, Frame] = {}
            async with ZmqSource(endpoint, "natnet", connect_timeout_s=30.0) as source:
                async for frame in source.frames():
                    received[frame.frame_number] = frame
                    if len(received) == count:
                        break
                assert source.skeleton is not None
                return received, source.skeleton.names

        bus, names = asyncio.run(asyncio.wait_for(from_the_bus(480), 60))
        samples, _ = pull(inlet, 10_000, timeout=1.0)  # what has arrived by now
        columns = channel_columns(inlet)
        adapter.popen.send_signal(2)
        texts, _ = pull(markers, 1, timeout=15.0)
        assert adapter.popen.wait(15) == 0
    listened = assert_bus_frames_on_lsl(samples, columns, bus, names)
    assert listened >= 200, listened
    assert json.loads(texts[0][0])["kind"] == "source_ended"
