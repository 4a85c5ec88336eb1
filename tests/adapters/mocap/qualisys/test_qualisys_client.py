"""The ``qualisys`` source against the emulated QTM on loopback: TCP and UDP streaming, the
values the emulator sent, stream health, clear errors and reconnection."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import socket
import struct

import numpy as np
import pytest
from qualisys_testing import known_frames, running_emulator, toy_skeleton

from mocapbench.adapters.mocap.qualisys import QualisysSource, SkeletonChangedError
from mocapbench.adapters.mocap.qualisys.codec import PacketType, encode_text
from mocapbench.adapters.mocap.source import SourceError, open_source

TIMEOUT_S = 20.0
FLOAT32_MM = 1e-6  # metres: float32 millimetres of values within a few metres


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, TIMEOUT_S))


async def take(source: QualisysSource, count: int):
    frames = []
    async for frame in source.frames():
        frames.append(frame)
        if len(frames) == count:
            break
    return frames


def assert_frames_are_what_was_sent(received, sent, first_frame_number=1):
    for frame in received:
        original = sent[frame.frame_number - first_frame_number]
        np.testing.assert_array_equal(frame.valid, original.valid)
        valid = original.valid
        np.testing.assert_allclose(frame.position[valid], original.position[valid], atol=FLOAT32_MM)
        dots = np.abs(np.sum(frame.orientation[valid] * original.orientation[valid], axis=1))
        np.testing.assert_allclose(dots, 1.0, atol=1e-6)
        assert frame.source_time == pytest.approx(original.source_time, abs=1e-6)


@pytest.mark.parametrize("transport", ["tcp", "udp"])
def test_streams_the_frames_the_emulator_sent(transport):
    sent = known_frames(2000)

    async def scenario():
        async with running_emulator(sent, rate_hz=500) as qtm:
            udp_port = 0 if transport == "udp" else None
            async with QualisysSource(*qtm.address, udp_port=udp_port) as source:
                assert source.skeleton is not None and source.skeleton.same_structure(
                    toy_skeleton()
                )
                assert source.parameters is not None and source.parameters.frequency_hz == 500
                frames = await take(source, 100)
                return frames, source.health.snapshot()

    frames, health = run(scenario())
    numbers = [f.frame_number for f in frames]
    assert numbers == list(range(numbers[0], numbers[0] + 100))
    assert (health.dropped, health.malformed, health.out_of_order) == (0, 0, 0)
    assert_frames_are_what_was_sent(frames, sent)


def test_rigid_bodies_come_with_their_names_and_residuals():
    sent = known_frames(2000)

    async def scenario():
        async with (
            running_emulator(sent) as qtm,
            QualisysSource(*qtm.address, rigid_bodies=True) as source,
        ):
            await take(source, 2)
            return source.bodies

    bodies = run(scenario())
    assert bodies is not None and bodies.names == toy_skeleton().names
    original = sent[bodies.frame_number - 1]
    np.testing.assert_array_equal(bodies.valid, original.valid)
    np.testing.assert_allclose(
        bodies.position[original.valid], original.position[original.valid], atol=FLOAT32_MM
    )
    assert bodies.residual is not None and (bodies.residual[original.valid] == 0.5).all()


def test_the_registry_opens_a_qualisys_source():
    source = open_source("qualisys", host="127.0.0.1", port=1)
    assert isinstance(source, QualisysSource)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_a_refused_connection_says_what_to_check():
    port = free_port()

    async def scenario():
        async with QualisysSource("127.0.0.1", port):
            pass

    with pytest.raises(
        SourceError, match=f"connection to 127.0.0.1:{port} refused; is QTM running"
    ):
        run(scenario())


@contextlib.asynccontextmanager
async def tcp_server(greeting: bytes):
    """A server on a free port that sends ``greeting`` and then says nothing."""

    async def handle(reader, writer):
        writer.write(greeting)
        await writer.drain()
        with contextlib.suppress(ConnectionError):
            await reader.read()
        writer.close()

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    async with server:
        yield server.sockets[0].getsockname()[1]


@pytest.mark.parametrize(
    ("greeting", "cause"),
    [
        (b"HTTP/1.1 400 Bad Request\r\n\r\n", "does not speak the QTM RT protocol"),
        (b"", "no answer from .* while waiting for the welcome message"),
        (encode_text(PacketType.COMMAND, "Hello from elsewhere"), "did not greet as QTM does"),
    ],
    ids=["http", "silent", "other-greeting"],
)
def test_a_port_that_is_not_qtm_is_named_as_such(greeting, cause):
    async def scenario():
        async with tcp_server(greeting) as port, QualisysSource("127.0.0.1", port, timeout_s=0.5):
            pass

    with pytest.raises(SourceError, match=cause):
        run(scenario())


def test_a_protocol_version_the_server_refuses_is_reported():
    async def scenario():
        async with running_emulator() as qtm, QualisysSource(*qtm.address, version="1.99"):
            pass

    with pytest.raises(
        SourceError, match=r"refused protocol version 1.99 \('Version NOT supported'\)"
    ):
        run(scenario())


def test_an_unknown_skeleton_name_lists_the_ones_qtm_has():
    async def scenario():
        async with running_emulator() as qtm, QualisysSource(*qtm.address, skeleton="nobody"):
            pass

    with pytest.raises(SourceError, match="no skeleton 'nobody'; it has 'walker'"):
        run(scenario())


def test_reconnects_with_back_off_when_qtm_comes_back():
    port = free_port()

    async def scenario():
        async with running_emulator(port=port, first_frame_number=100_000):
            source = QualisysSource("127.0.0.1", port, backoff_s=(0.05, 0.2))
            await source.__aenter__()
            before = await take(source, 5)
        # QTM is gone; a new measurement (numbered from 1 again) starts on the same port
        await asyncio.sleep(0.3)
        async with running_emulator(port=port):
            after = await take(source, 200)
        await source.__aexit__(None, None, None)
        return before, after, source

    before, after, source = run(scenario())
    assert source.connections == 2
    numbers = [f.frame_number for f in before + after]
    assert all(b > a for a, b in itertools.pairwise(numbers))  # re-based, still rising
    assert numbers[-1] < 100_000 + 1000  # the second measurement is in the stream
    assert source.measurement_restarts == 1
    health = source.health.snapshot()
    assert (health.out_of_order, health.duplicates) == (0, 0)


def test_without_reconnect_the_stream_ends_when_qtm_goes_away():
    async def scenario():
        async with running_emulator() as qtm:
            source = QualisysSource(*qtm.address, reconnect=False)
            await source.__aenter__()
            await take(source, 3)
        rest = [f async for f in source.frames()]
        await source.__aexit__(None, None, None)
        return rest

    rest = run(scenario())
    assert len(rest) < 50  # what was queued before QTM stopped, then the end


def test_a_changed_skeleton_after_reconnecting_ends_the_stream_with_an_error():
    port = free_port()

    async def scenario():
        async with running_emulator(port=port):
            source = QualisysSource("127.0.0.1", port, backoff_s=(0.05, 0.2))
            await source.__aenter__()
            await take(source, 2)
        from mocapbench.motion import Skeleton

        other = Skeleton.from_edges([("Root", None, [0, 0, 1]), ("Child", "Root", [0, 0, 0.5])])
        frames = iter(known_frames(1000, seed=1))
        two_joint = (
            type(f)(
                f.frame_number, f.source_time, 0, f.position[:2], f.orientation[:2], f.valid[:2]
            )
            for f in frames
        )
        async with running_emulator(two_joint, port=port, skeleton=other):
            try:
                async for _ in source.frames():
                    pass
            finally:
                await source.__aexit__(None, None, None)

    with pytest.raises(SkeletonChangedError, match="changed while reconnecting"):
        run(scenario())


def test_malformed_udp_datagrams_are_counted_and_skipped():
    async def scenario():
        async with running_emulator() as qtm, QualisysSource(*qtm.address, udp_port=0) as source:
            await take(source, 3)
            assert source.udp_address is not None
            sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            bad = [b"\x01\x02", encode_text(PacketType.DATA, "not a data body"), b"\xff" * 40]
            for datagram in bad:
                sender.sendto(datagram, ("127.0.0.1", source.udp_address[1]))
            sender.close()
            await asyncio.sleep(0.1)
            await take(source, 10)
            return source.health.snapshot()

    health = run(scenario())
    assert health.malformed == 3
    assert health.frames >= 13


async def scripted_qtm(reader, writer, after_streaming: bytes):
    """Greets, sets the version and serves the parameters as QTM does, then sends
    ``after_streaming`` once StreamFrames arrives."""
    from mocapbench.adapters.mocap.qualisys.codec import PacketSplitter
    from mocapbench.adapters.mocap.qualisys.parameters import SkeletonDefinition, parameters_xml

    definition = SkeletonDefinition.from_skeleton("walker", toy_skeleton())
    writer.write(encode_text(PacketType.COMMAND, "QTM RT Interface connected"))
    splitter = PacketSplitter()
    while chunk := await reader.read(4096):
        for packet in splitter.feed(chunk):
            command = packet.body.rstrip(b"\0").decode().lower()
            if command.startswith("version"):
                writer.write(encode_text(PacketType.COMMAND, "Version set to 1.25"))
            elif command.startswith("getparameters"):
                xml = parameters_xml(frequency_hz=100, skeletons=[definition])
                writer.write(encode_text(PacketType.XML, xml))
            elif command.startswith("streamframes"):
                writer.write(after_streaming)
        await writer.drain()
    writer.close()


def test_a_broken_tcp_stream_is_counted_and_dropped():
    from mocapbench.adapters.mocap.qualisys.emulator import QtmEmulator

    emulator = QtmEmulator(toy_skeleton(), iter(known_frames(10)))
    emulator._advance()
    good = emulator.data_packet(("global",))
    broken = struct.pack("<II", 3, 3)  # a size smaller than the header: no way to resync

    async def scenario():
        server = await asyncio.start_server(
            lambda r, w: scripted_qtm(r, w, good + broken), "127.0.0.1", 0
        )
        async with server:
            port = server.sockets[0].getsockname()[1]
            async with QualisysSource("127.0.0.1", port, reconnect=False) as source:
                frames = [f async for f in source.frames()]
                return frames, source.health.snapshot()

    frames, health = run(scenario())
    assert [f.frame_number for f in frames] == [1]
    assert health.malformed == 1


def test_no_more_data_while_qtm_is_idle_is_counted_and_frames_follow():
    from mocapbench.adapters.mocap.qualisys.codec import encode_packet
    from mocapbench.adapters.mocap.qualisys.emulator import QtmEmulator

    emulator = QtmEmulator(toy_skeleton(), iter(known_frames(10)))
    emulator._advance()
    idle = encode_packet(PacketType.NO_MORE_DATA, b"")

    async def scenario():
        server = await asyncio.start_server(
            lambda r, w: scripted_qtm(r, w, idle + idle + emulator.data_packet(("global",))),
            "127.0.0.1",
            0,
        )
        async with server:
            port = server.sockets[0].getsockname()[1]
            async with QualisysSource("127.0.0.1", port, reconnect=False) as source:
                frames = await take(source, 1)
                return frames, source.no_more_data

    frames, idle_packets = run(scenario())
    assert [f.frame_number for f in frames] == [1]
    assert idle_packets == 2
