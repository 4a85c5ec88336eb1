"""The emulated server spoken to at the packet level (no ViconSource): greeting, object
selection, statics once then listed as unchanged, push, pull and pull with pre-fetch."""

from __future__ import annotations

import asyncio
import contextlib
import socket
from collections.abc import AsyncIterator

from mocapbench.adapters.mocap.vicon import ViconEmulator
from mocapbench.adapters.mocap.vicon.codec import (
    HEADER,
    Contents,
    FrameInfo,
    GlobalSegments,
    LocalSegments,
    ObjectEnums,
    ObjectType,
    RequestFrame,
    RequestNextFrame,
    SubjectInfo,
    VObject,
    decode_body,
    encode,
    packet_length,
)


@contextlib.asynccontextmanager
async def connected(
    rate_hz: float = 100.0,
) -> AsyncIterator[tuple[asyncio.StreamReader, asyncio.StreamWriter]]:
    from mocapbench.motion.walker import skeleton_template, stream_frames

    frames = stream_frames(4.0, skeleton="vicon", rate_hz=rate_hz)
    emulator = ViconEmulator(skeleton_template("vicon"), frames, port=0, rate_hz=rate_hz)
    await emulator.start()
    task = asyncio.create_task(emulator.run())
    reader, writer = await asyncio.open_connection(*emulator.address)
    try:
        yield reader, writer
    finally:
        writer.close()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def read_packet(reader: asyncio.StreamReader, timeout: float = 2.0) -> list[VObject]:
    header = await asyncio.wait_for(reader.readexactly(HEADER.size), timeout)
    return decode_body(await reader.readexactly(packet_length(header)))


def types(objects: list[VObject]) -> list[type]:
    return [type(o) for o in objects]


def test_greeting_then_statics_once_then_listed_as_unchanged() -> None:
    async def main() -> list[list[VObject]]:
        async with connected() as (reader, writer):
            greeting = await read_packet(reader)
            writer.write(encode([ObjectEnums(frozenset({2, 5, 9, 100004})), RequestFrame(True)]))
            return [greeting, await read_packet(reader), await read_packet(reader)]

    greeting, first, second = asyncio.run(main())
    (offer,) = greeting
    assert isinstance(offer, ObjectEnums)
    assert {ObjectType.SUBJECT_INFO, ObjectType.GLOBAL_SEGMENTS, ObjectType.CONTENTS} <= offer.enums
    assert types(first) == [Contents, SubjectInfo, FrameInfo, GlobalSegments]  # only what we chose
    assert types(second) == [Contents, FrameInfo, GlobalSegments]
    contents = second[0]
    assert isinstance(contents, Contents) and contents.unchanged == {ObjectType.SUBJECT_INFO}
    assert second[1].frame_number == first[2].frame_number + 1  # type: ignore[attr-defined]


def test_client_pull_answers_each_request_and_prefetch_sends_n_frames() -> None:
    async def main() -> tuple[list[list[VObject]], bool]:
        async with connected(rate_hz=200.0) as (reader, writer):
            await read_packet(reader)
            writer.write(encode([ObjectEnums(frozenset({5, 8, 100004}))]))
            await asyncio.sleep(0.05)  # the emulator has frames by now
            writer.write(encode([RequestFrame(False)]))
            pulled = [await read_packet(reader)]
            writer.write(encode([RequestNextFrame(3)]))
            pulled += [await read_packet(reader) for _ in range(3)]
            try:
                await read_packet(reader, timeout=0.1)
                more = True
            except TimeoutError:
                more = False
            return pulled, more

    pulled, more = asyncio.run(main())
    assert not more  # nothing unasked for
    numbers = [p[1].frame_number for p in pulled]  # type: ignore[attr-defined]
    assert numbers[1:] == list(range(numbers[1], numbers[1] + 3)) and numbers[1] > numbers[0]
    assert all(types(p) == [Contents, FrameInfo, LocalSegments] for p in pulled)


def test_a_client_that_stops_reading_loses_frames_and_does_not_stall_the_server() -> None:
    from mocapbench.motion.walker import skeleton_template, stream_frames

    async def main() -> tuple[int, int]:
        frames = stream_frames(4.0, skeleton="vicon", rate_hz=500.0)
        emulator = ViconEmulator(
            skeleton_template("vicon"), frames, port=0, rate_hz=500.0, max_client_buffer=64_000
        )
        await emulator.start()
        task = asyncio.create_task(emulator.run(max_frames=400))
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # so the kernel buffers little
        sock.setblocking(False)
        await asyncio.get_running_loop().sock_connect(sock, emulator.address)
        reader, writer = await asyncio.open_connection(sock=sock)
        await read_packet(reader)
        writer.write(encode([RequestFrame(True)]))  # then never read again
        started = asyncio.get_running_loop().time()
        while emulator.dropped_for_slow_clients == 0 and not task.done():
            await asyncio.sleep(0.05)
        dropped = emulator.dropped_for_slow_clients
        produced = await task
        elapsed = asyncio.get_running_loop().time() - started
        writer.close()
        assert elapsed < 3.0  # 400 frames at 500 Hz: about 0.8 s, not held up by the client
        return dropped, produced

    dropped, produced = asyncio.run(main())
    assert dropped > 0 and produced == 400
