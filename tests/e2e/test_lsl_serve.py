"""``mocapbench serve --lsl`` end to end: an emulated station, the daemon as a process, a
session started over HTTP; the station's frames and session events on LSL (pylsl inlets,
loopback only) against what the daemon publishes on the frame bus (the tested path)."""

from __future__ import annotations

import asyncio
import json
import time
import tomllib
from pathlib import Path
from typing import Any

from api_testing import Operator, daemon_process, emulated_station, lab_profile, wait_for_stream

from tests.lsl_testing import (
    assert_bus_frames_on_lsl,
    channel_columns,
    confine_lsl,
    open_inlet,
    pull,
)

confine_lsl()  # before liblsl reads its configuration; the daemon inherits it

from mocapbench.adapters.lsl.outlet import source_id  # noqa: E402
from mocapbench.daemon.lsl_publisher import EVENTS_STREAM  # noqa: E402

FRAMES = 300


async def _bus(endpoint: str, act: Any) -> dict[str, Any]:
    """FRAMES frames through ZmqSource, and the events on a raw SUB socket until the session's
    first transition."""
    import zmq
    import zmq.asyncio

    from mocapbench.adapters.mocap.zmq import ZmqSource

    context = zmq.asyncio.Context()
    raw = context.socket(zmq.SUB)
    raw.setsockopt(zmq.SUBSCRIBE, b"events")
    raw.connect(endpoint)
    seen: dict[str, Any] = {"frames": {}, "events": []}
    try:
        async with ZmqSource(endpoint, "natnet", connect_timeout_s=20.0) as source:
            assert source.skeleton is not None
            seen["names"] = source.skeleton.names
            await asyncio.sleep(0.5)  # the raw subscription reaches the publisher
            await asyncio.to_thread(act)
            async for frame in source.frames():
                seen["frames"][frame.frame_number] = frame
                if len(seen["frames"]) == FRAMES:
                    break
        deadline = time.monotonic() + 30
        while "transition" not in [e["kind"] for e in seen["events"]]:
            assert time.monotonic() < deadline, seen["events"]
            _, body = await asyncio.wait_for(raw.recv_multipart(), 10)
            seen["events"].append(json.loads(body)["event"])
    finally:
        raw.close(linger=0)
        context.term()
    return seen


def test_serve_lsl_publishes_the_stations_frames_and_session_events(tmp_path: Path) -> None:
    with emulated_station() as station:
        lab = lab_profile(tmp_path, station)
        endpoint = tomllib.loads(lab.read_text())["bus"]["serve_publish"]
        with daemon_process(lab, tmp_path, "--lsl") as daemon:
            wait_for_stream(daemon)
            mocap = open_inlet("source_id", source_id("natnet"))
            markers = open_inlet("name", EVENTS_STREAM)
            columns = channel_columns(mocap)
            operator = Operator(daemon)
            seen = asyncio.run(asyncio.wait_for(_bus(endpoint, operator.create_and_start), 120))
            samples, _ = pull(mocap, 100_000, timeout=1.0)
            texts, _ = pull(markers, 10_000, timeout=5.0)  # all that has come by then
    assert assert_bus_frames_on_lsl(samples, columns, seen["frames"], seen["names"]) >= 100
    on_lsl = [json.loads(text[0]) for text in texts]
    # the bus's events, in the same order, among the markers (the two listeners start and
    # stop at slightly different moments)
    start = on_lsl.index(seen["events"][0])
    assert on_lsl[start : start + len(seen["events"])] == seen["events"]
    assert "session" in [e["kind"] for e in on_lsl]
