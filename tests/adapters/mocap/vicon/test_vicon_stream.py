"""Emulated server -> client on real loopback TCP: push and pull, errors a user meets
(refused, wrong port, silent or foreign servers), malformed packets, reconnection."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import socket
import struct
from collections.abc import AsyncIterator, Awaitable, Callable

import numpy as np
import pytest

from mocapbench.adapters.mocap.source import SourceError, open_source
from mocapbench.adapters.mocap.vicon import ViconEmulator, ViconSource
from mocapbench.adapters.mocap.vicon.codec import (
    FrameInfo,
    ObjectEnums,
    StreamInfo,
    encode,
)
from mocapbench.motion import Frame


def walker(rate_hz: float, seed: int = 1):  # type: ignore[no-untyped-def]
    from mocapbench.motion.walker import skeleton_template, stream_frames

    skeleton = skeleton_template("vicon")
    return skeleton, stream_frames(4.0, skeleton="vicon", rate_hz=rate_hz, seed=seed)


async def take(source: ViconSource, n: int, timeout: float = 10.0) -> list[Frame]:
    async def gather() -> list[Frame]:
        out = []
        async for frame in source.frames():
            out.append(frame)
            if len(out) == n:
                break
        return out

    return await asyncio.wait_for(gather(), timeout)


@contextlib.asynccontextmanager
async def serving(
    rate_hz: float = 200.0, port: int = 0, **kw: object
) -> AsyncIterator[ViconEmulator]:
    skeleton, frames = walker(rate_hz)
    emulator = ViconEmulator(skeleton, frames, port=port, rate_hz=rate_hz, **kw)  # type: ignore[arg-type]
    await emulator.start()
    task = asyncio.create_task(emulator.run())
    try:
        yield emulator
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


@contextlib.asynccontextmanager
async def fake_server(
    handler: Callable[[asyncio.StreamReader, asyncio.StreamWriter], Awaitable[None]],
) -> AsyncIterator[int]:
    server = await asyncio.start_server(handler, "127.0.0.1", 0)
    try:
        yield server.sockets[0].getsockname()[1]
    finally:
        server.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.parametrize("mode", ["server-push", "client-pull", "client-pull-prefetch"])
def test_client_receives_the_walker_with_its_skeleton(mode: str) -> None:
    async def main() -> tuple[ViconSource, list[Frame]]:
        async with (
            serving(200.0, subject_name="Walker") as emulator,
            ViconSource(*emulator.address, mode=mode, markers=True) as source,  # type: ignore[arg-type]
        ):
            return source, await take(source, 100)

    source, frames = asyncio.run(main())
    skeleton, expected_stream = walker(200.0)
    assert source.skeleton is not None and source.skeleton.names == skeleton.names
    np.testing.assert_allclose(source.skeleton.offsets, skeleton.offsets, atol=1e-12)
    assert source.subjects == ["Walker"] and source.rate_hz == pytest.approx(200.0)
    expected = {f.frame_number + 1: f for f in itertools.islice(expected_stream, 2000)}
    for frame in frames:  # the emulator's frame numbers start at 1
        np.testing.assert_allclose(frame.position, expected[frame.frame_number].position, atol=1e-9)
        # walker frame k is m_FrameID k on the wire: SDK number k + 1, time k periods
        assert frame.source_time == pytest.approx(expected[frame.frame_number].source_time)
        assert frame.valid.all()
    numbers = [f.frame_number for f in frames]
    assert numbers == sorted(set(numbers))
    health = source.health.snapshot()
    assert health.latency_s == pytest.approx(0.0025) and health.malformed == 0
    if mode == "server-push":
        assert numbers == list(range(numbers[0], numbers[0] + 100)) and health.dropped == 0
    assert source.last_packet is not None and source.last_packet.timecode is not None
    assert source.last_packet.timecode.subframes_per_frame == 8  # 200 Hz over 25 fps PAL
    labeled = source.last_packet.labeled  # asked for with markers=True
    assert labeled is not None and labeled.records["marker_id"].tolist() == list(range(1, 25))
    segments = source.last_packet.global_segments[1]  # the markers sit on the joints
    np.testing.assert_allclose(labeled.records["position"], segments.translation, atol=1e-9)


def test_host_colon_port_and_registry_name_open_the_same_source() -> None:
    source = open_source("vicon", host="10.0.0.5:802", subject="Bob")
    assert isinstance(source, ViconSource)
    assert (source.host, source.port, source.subject_name) == ("10.0.0.5", 802, "Bob")


def test_a_port_that_is_not_a_number_is_a_source_error() -> None:
    with pytest.raises(SourceError, match="port must be a number"):
        ViconSource("vicon-pc:eight")


def test_a_refused_connection_says_what_to_check() -> None:
    async def main() -> None:
        async with ViconSource("127.0.0.1", free_port()):
            pass

    with pytest.raises(SourceError, match=r"refused.*801.*51001"):
        asyncio.run(main())


def test_a_server_that_is_not_datastream_is_named_as_the_wrong_port() -> None:
    async def http(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(b"HTTP/1.1 400 Bad Request\r\n\r\n")
        await writer.drain()

    async def main() -> None:
        async with fake_server(http) as port, ViconSource("127.0.0.1", port):
            pass

    with pytest.raises(SourceError, match=r"does not speak Vicon DataStream.*wrong port"):
        asyncio.run(main())


def test_a_silent_server_times_out_with_a_clear_error() -> None:
    async def silent(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await asyncio.sleep(5)

    async def main() -> None:
        async with (
            fake_server(silent) as port,
            ViconSource("127.0.0.1", port, connect_timeout_s=0.3),
        ):
            pass

    with pytest.raises(SourceError, match=r"no answer within 0.3 s"):
        asyncio.run(main())


def test_a_server_without_segment_data_is_a_version_error() -> None:
    async def old(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(encode([ObjectEnums(frozenset({1, 5, 6}))]))
        await asyncio.sleep(1)

    async def main() -> None:
        async with fake_server(old) as port, ViconSource("127.0.0.1", port):
            pass

    with pytest.raises(SourceError, match="does not offer SUBJECT_INFO, GLOBAL_SEGMENTS"):
        asyncio.run(main())


def test_an_unknown_subject_name_times_out_naming_it() -> None:
    async def main() -> None:
        async with (
            serving() as emulator,
            ViconSource(*emulator.address, subject="Nobody", connect_timeout_s=0.4),
        ):
            pass

    with pytest.raises(SourceError, match="'Nobody'"):
        asyncio.run(main())


def test_a_malformed_packet_is_counted_and_the_client_reconnects() -> None:
    connections = 0

    async def flaky(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        nonlocal connections
        connections += 1
        from mocapbench.adapters.mocap.vicon.frames import frame_to_segments, subject_objects

        skeleton, frames = walker(100.0)
        info, topology = subject_objects(skeleton, 1, "W")
        writer.write(encode([ObjectEnums(frozenset({2, 5, 9, 28, 100004}))]))
        for k, frame in enumerate(itertools.islice(frames, 5)):
            glob, _ = frame_to_segments(frame, skeleton, 1)
            number = (connections - 1) * 5 + k
            statics = [info, topology] if k == 0 else []
            writer.write(encode([*statics, FrameInfo(number), glob]))
        if connections == 1:  # then a packet whose object overruns it: framing is gone
            writer.write(struct.pack("<IIII", 0x1A2B0001, 8, 9, 500))
        await writer.drain()
        await asyncio.sleep(2)

    async def main() -> tuple[ViconSource, list[Frame]]:
        async with fake_server(flaky) as port, ViconSource("127.0.0.1", port) as source:
            return source, await take(source, 10)

    source, frames = asyncio.run(main())
    assert [f.frame_number for f in frames] == list(range(1, 11))  # m_FrameID + 1, as the SDK
    assert source.health.malformed == 1 and source.reconnects == 1 and connections == 2


def test_frame_numbers_are_the_sdks_m_frame_id_plus_one_and_times_m_frame_id_periods() -> None:
    """Vicon's SDK: GetFrameNumber() = m_FrameID + 1 (CoreClient.cpp); the frame period starts
    at m_FrameID frame periods. Found by running the SDK's own test client on our emulator."""

    async def server(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        from mocapbench.adapters.mocap.vicon.frames import frame_to_segments, subject_objects

        skeleton, frames = walker(100.0)
        info, topology = subject_objects(skeleton, 1, "W")
        writer.write(encode([ObjectEnums(frozenset({1, 2, 5, 9, 28, 100004}))]))
        writer.write(encode([StreamInfo.for_rate(100.0), info, topology]))
        for frame_id, frame in zip((41, 42, 43), frames, strict=False):
            glob, _ = frame_to_segments(frame, skeleton, 1)
            writer.write(encode([FrameInfo(frame_id), glob]))
        await writer.drain()
        await asyncio.sleep(2)

    async def main() -> list[Frame]:
        async with fake_server(server) as port, ViconSource("127.0.0.1", port) as source:
            return await take(source, 3)

    frames = asyncio.run(main())
    assert [f.frame_number for f in frames] == [42, 43, 44]
    assert [f.source_time for f in frames] == pytest.approx([0.41, 0.42, 0.43])


def test_the_client_reconnects_when_the_server_comes_back() -> None:
    port = free_port()

    async def main() -> tuple[ViconSource, list[Frame], list[Frame]]:
        async with serving(200.0, port=port) as emulator:
            source = ViconSource("127.0.0.1", port, max_backoff_s=0.2)
            await source.__aenter__()
            before = await take(source, 20)
            await emulator.close()
        async with serving(200.0, port=port):
            after = await take(source, 20)
        await source.__aexit__(None, None, None)
        return source, before, after

    source, before, after = asyncio.run(main())
    assert source.reconnects == 1
    assert len(before) == len(after) == 20


def test_without_reconnect_the_stream_ends_when_the_server_goes() -> None:
    async def main() -> list[Frame]:
        async with (
            serving(200.0) as emulator,
            ViconSource(*emulator.address, reconnect=False) as source,
        ):
            await take(source, 5)
            await emulator.close()
            return [f async for f in source.frames()]

    rest = asyncio.run(main())
    assert len(rest) < 400  # ended instead of waiting for ever


def test_a_subject_neither_resent_nor_unchanged_is_gone_as_the_sdk_reads_contents() -> None:
    from mocapbench.adapters.mocap.vicon.codec import Contents, SubjectInfo, SubjectSegment

    source = ViconSource()
    info = SubjectInfo(3, "Ann", (SubjectSegment(0, 1, "Hips"),))
    source.merge_packet([Contents(), info, FrameInfo(1)])
    source.merge_packet([Contents(unchanged=frozenset({2})), FrameInfo(2)])
    assert source.subjects == ["Ann"]
    source.merge_packet([Contents(), FrameInfo(3)])
    assert source.subjects == [] and source.skeleton is not None  # the followed skeleton stays
