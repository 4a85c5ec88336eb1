"""Emulated CapturyLive -> CapturySource on real loopback sockets: values, health, TCP
streaming, bad packets, clear connection errors, reconnection, registry."""

from __future__ import annotations

import asyncio
import socket
import struct

import numpy as np
import pytest
from captury_testing import take, walker
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mocapbench.adapters.mocap.captury import CapturyEmulator, CapturySource, codec
from mocapbench.adapters.mocap.captury.codec import Actor, ActorContinued, ActorCount, Pose
from mocapbench.adapters.mocap.captury.frames import actor_from_skeleton, pose_values
from mocapbench.adapters.mocap.source import SourceError, open_source


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (Rotation.from_quat(a).inv() * Rotation.from_quat(b)).magnitude()


def run(coro):  # type: ignore[no-untyped-def]
    return asyncio.run(asyncio.wait_for(coro, 30))


@pytest.mark.parametrize("tcp_stream", [False, True])
@pytest.mark.parametrize("layout", [1, 3])
def test_client_receives_the_actor_and_every_pose_as_sent(tcp_stream: bool, layout: int) -> None:
    skeleton, sent = walker()

    async def main() -> tuple[list, CapturySource]:
        async with CapturyEmulator(
            skeleton, iter(sent), port=0, rate_hz=200, joint_layout=layout
        ) as emulator:
            streaming = asyncio.create_task(emulator.run())
            async with CapturySource(
                "127.0.0.1", emulator.address[1], tcp_stream=tcp_stream
            ) as source:
                frames = await take(source, 100)
            streaming.cancel()
            return frames, source

    frames, source = run(main())
    assert source.skeleton is not None and source.skeleton.names == skeleton.names
    assert source.skeleton.parents == skeleton.parents
    np.testing.assert_allclose(source.skeleton.offsets, skeleton.offsets, atol=1e-6)
    assert source.rate_hz == 200  # from capturyFramerate
    numbers = [f.frame_number for f in frames]
    assert numbers == list(range(numbers[0], numbers[0] + 100))
    for frame in frames:
        original = sent[frame.frame_number]  # the emulator's timestamp counts frame periods
        np.testing.assert_allclose(frame.position, original.position, atol=1e-6)  # float32 mm
        assert angle_between(frame.orientation, original.orientation).max() < 1e-5
        assert frame.source_time == pytest.approx(frame.frame_number / 200, abs=1e-6)
    health = source.health.snapshot()
    assert (health.dropped, health.malformed, health.duplicates) == (0, 0, 0)
    # from the clock sync: poses are stamped when sent, loopback delivers them at once
    assert health.latency_s is not None and -0.005 < health.latency_s < 0.1


def test_compressed_poses_arrive_within_the_packings_precision() -> None:
    skeleton, sent = walker()

    async def main() -> list:
        async with CapturyEmulator(skeleton, iter(sent), port=0, rate_hz=200) as emulator:
            streaming = asyncio.create_task(emulator.run())
            async with CapturySource("127.0.0.1", emulator.address[1], compressed=True) as source:
                frames = await take(source, 50)
            streaming.cancel()
            assert source.health.snapshot().malformed == 0
            return frames

    for frame in run(main()):
        original = sent[frame.frame_number]
        # 1/32 mm rounding per joint, plus float32 mm along the chain
        np.testing.assert_allclose(frame.position, original.position, atol=1e-4)
        assert angle_between(frame.orientation, original.orientation).max() < np.radians(0.2)


class _Server:
    """A hand-written RemoteCaptury server: sends ``script`` on accept, then poses on request."""

    def __init__(self, script: bytes, poses: list[bytes] | None = None) -> None:
        self.script = script
        self.poses = poses or []
        self.server: asyncio.Server | None = None
        self.udp: asyncio.DatagramTransport | None = None

    async def __aenter__(self) -> _Server:
        self.server = await asyncio.start_server(self._serve, "127.0.0.1", 0)
        loop = asyncio.get_running_loop()
        self.udp, _ = await loop.create_datagram_endpoint(
            asyncio.DatagramProtocol, local_addr=self.port_address
        )
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self.server is not None and self.udp is not None
        self.server.close()
        self.udp.close()

    @property
    def port_address(self) -> tuple[str, int]:
        assert self.server is not None
        return self.server.sockets[0].getsockname()[:2]

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(self.script)
        buffer = bytearray()
        while chunk := await reader.read(4096):
            buffer += chunk
            for packet in codec.split_packets(buffer):
                message = codec.decode(packet)
                if isinstance(message, codec.StreamRequest) and message.address:
                    assert self.udp is not None
                    for datagram in self.poses:
                        self.udp.sendto(datagram, message.address)


def test_actor_in_continuation_packets_and_bad_datagrams_are_counted() -> None:
    skeleton, sent = walker()
    actor = actor_from_skeleton(skeleton, 7, "split", version=2)
    first = Actor(7, "split", actor.joints[:10], actor.num_joints, 2)
    rest = ActorContinued(7, 10, actor.joints[10:], 2)
    script = b"".join(
        codec.encode(m) for m in (ActorCount(1), first, rest, codec.Framerate(100, 1))
    )
    good = [codec.encode(Pose(7, k * 10_000, pose_values(sent[k]))) for k in (1, 2, 5)]
    bad = [
        b"\x36\x00\x00\x00garbage",  # wrong size field
        codec.encode(Pose(7, 30_000, (1.0, 2.0))),  # too few values for 29 joints
        codec.encode(Pose(99, 40_000, pose_values(sent[4]))),  # another actor
    ]
    datagrams = [good[0], good[1], *bad, good[2]]

    async def main() -> tuple[list, CapturySource]:
        async with (
            _Server(script, datagrams) as server,
            CapturySource(*server.port_address) as source,
        ):
            return await take(source, 3), source

    frames, source = run(main())
    assert [f.frame_number for f in frames] == [1, 2, 5]
    assert source.skeleton is not None and source.skeleton.names == skeleton.names
    health = source.health.snapshot()
    assert (health.malformed, health.dropped) == (2, 2)  # frames 3 and 4 never came for us
    assert source.other_actor_poses == 1


def test_refused_connection_is_a_clear_error() -> None:
    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]

    async def main() -> None:
        async with CapturySource("127.0.0.1", port):
            pass

    with pytest.raises(SourceError, match=r"connection refused by 127\.0\.0\.1:\d+ .*CapturyLive"):
        run(main())


def test_a_silent_port_is_not_mistaken_for_capturylive() -> None:
    async def main() -> None:
        async with (
            _Server(b"") as server,
            CapturySource(*server.port_address, connect_timeout_s=0.3),
        ):
            pass

    with pytest.raises(SourceError, match=r"no actor description within 0\.3 s"):
        run(main())


def test_another_protocol_on_the_port_is_a_clear_error() -> None:
    async def main() -> None:
        async with (
            _Server(b"HTTP/1.1 400 Bad Request\r\n\r\n") as server,
            CapturySource(*server.port_address),
        ):
            pass

    with pytest.raises(SourceError, match="does not speak RemoteCaptury"):
        run(main())


@pytest.mark.parametrize("clock_restarts", [False, True])
def test_client_reconnects_when_capturylive_comes_back(
    clock_restarts: bool, caplog: pytest.LogCaptureFixture
) -> None:
    skeleton, sent = walker()

    async def main() -> tuple[list, list, CapturySource]:
        first = CapturyEmulator(skeleton, iter(sent), port=0, rate_hz=100)
        first.frame_index = 360_000  # CapturyLive had been up for an hour
        await first.start()
        port = first.address[1]
        streaming = asyncio.create_task(first.run())
        async with CapturySource("127.0.0.1", port) as source:
            before = await take(source, 10)
            streaming.cancel()
            await first.close()
            await asyncio.sleep(0.3)  # the client now backs off and retries
            second = CapturyEmulator(skeleton, iter(sent), port=port, rate_hz=100)
            await second.start()
            if not clock_restarts:  # the same CapturyLive: its time went on meanwhile
                second.frame_index = before[-1].frame_number + 50
            streaming = asyncio.create_task(second.run())
            after = await take(source, 10)
            streaming.cancel()
            await second.close()
        return before, after, source

    before, after, source = run(main())
    assert source.reconnects == 1
    # frames still queued from the first session may come first, then one gap: the outage
    steps = np.diff([before[-1].frame_number] + [f.frame_number for f in after])
    assert sorted(steps)[:-1] == [1] * (len(steps) - 1)
    assert steps.max() >= 30  # >= 0.3 s at 100 Hz, whether or not the server's clock restarted
    health = source.health.snapshot()
    assert health.dropped >= 29 and health.out_of_order == 0
    assert ("clock restarted" in caplog.text) == clock_restarts


def test_no_reconnect_ends_the_stream() -> None:
    skeleton, sent = walker()

    async def main() -> list:
        emulator = CapturyEmulator(skeleton, iter(sent), port=0, rate_hz=100)
        await emulator.start()
        streaming = asyncio.create_task(emulator.run())
        async with CapturySource("127.0.0.1", emulator.address[1], reconnect=False) as source:
            await take(source, 5)
            streaming.cancel()
            await emulator.close()
            return [f async for f in source.frames()]

    assert isinstance(run(main()), list)  # the iterator ends instead of hanging


def test_registry_opens_the_captury_source() -> None:
    source = open_source("captury", host="10.1.2.3", port=2102)
    assert isinstance(source, CapturySource) and (source.host, source.port) == ("10.1.2.3", 2102)


def test_emulator_answers_time_requests() -> None:
    skeleton, sent = walker()

    async def main() -> list[codec.Message]:
        async with CapturyEmulator(skeleton, iter(sent), port=0) as emulator:
            reader, writer = await asyncio.open_connection(*emulator.address)
            writer.write(codec.encode(codec.Time(0, 31, codec.PacketType.GET_TIME2)))
            writer.write(struct.pack("<ii", codec.PacketType.GET_TIME, 8))
            buffer, replies = bytearray(), []
            while len(replies) < 4:  # actor count, actor, then the two answers
                buffer += await reader.read(4096)
                replies += [codec.decode(p) for p in codec.split_packets(buffer)]
            writer.close()
            return replies

    replies = run(main())
    time2, time1 = replies[2], replies[3]
    assert isinstance(time2, codec.Time) and time2.time_id == 31
    assert time2.type == codec.PacketType.TIME2
    assert isinstance(time1, codec.Time) and time1.type == codec.PacketType.TIME


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=120), max_size=8), st.integers(0, 60))
def test_the_clients_packet_path_counts_garbage_and_never_raises(
    garbage: list[bytes], cut: int
) -> None:
    skeleton, sent = walker()
    source = CapturySource()
    source._on_packet(codec.encode(actor_from_skeleton(skeleton, 1, "a")), 0)
    source._on_packet(codec.encode(codec.Framerate(100, 1)), 0)
    good = codec.encode(Pose(1, 10_000, pose_values(sent[1])))
    for data in [*garbage, good[:cut], good]:
        source._on_packet(data, 1)
    health = source.health.snapshot()
    assert health.frames == 1 and source._delivery.qsize() == 1
