"""Emulator -> client on real loopback sockets; bad datagrams, health, multicast, registry."""

from __future__ import annotations

import asyncio
import itertools
import socket

import numpy as np
from dtrack_motion import swinging_frames

from mocapbench.adapters.mocap.dtrack import DTrackEmulator, DTrackSource, load_body
from mocapbench.adapters.mocap.dtrack.codec import DTrackFrame, encode
from mocapbench.adapters.mocap.dtrack.emulator import dtrack_message
from mocapbench.adapters.mocap.source import open_source
from mocapbench.motion import Frame

BODY = load_body()


async def collect(source: DTrackSource, n: int, timeout: float = 5.0) -> list[Frame]:
    async def take() -> list[Frame]:
        return [f async for f in _first(source, n)]

    return await asyncio.wait_for(take(), timeout)


async def _first(source: DTrackSource, n: int):  # type: ignore[no-untyped-def]
    count = 0
    async for frame in source.frames():
        yield frame
        count += 1
        if count == n:
            return


def test_emulator_to_client_on_loopback_delivers_every_frame() -> None:
    sent = list(itertools.islice(swinging_frames(BODY.skeleton), 60))

    async def main() -> tuple[list[Frame], DTrackSource]:
        async with DTrackSource("udp://127.0.0.1:0") as source:
            emulator = DTrackEmulator(source.local_address, BODY, iter(sent), rate_hz=300)
            sender = asyncio.create_task(emulator.run())
            frames = await collect(source, len(sent))
            await sender
            return frames, source

    frames, source = asyncio.run(main())
    assert [f.frame_number for f in frames] == list(range(1, 61))
    for original, got in zip(sent, frames, strict=True):
        np.testing.assert_allclose(got.position, original.position, atol=2e-6)
        assert got.valid.all()
    times = np.array([f.source_time for f in frames])
    assert np.all(np.diff(times) > 0)  # ts2 (epoch seconds) is used as the source time
    health = source.health.snapshot()
    assert (health.frames, health.dropped, health.malformed) == (60, 0, 0)
    assert 100 < health.rate_hz < 1000  # sent at 300 Hz; bursts on a loaded machine


def send_all(address: tuple[str, int], datagrams: list[bytes]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for datagram in datagrams:
            sock.sendto(datagram, address)


def wire(counter: int) -> bytes:
    frame = next(swinging_frames(BODY.skeleton))
    return encode(dtrack_message(frame, BODY, counter, 1_765_000_000.0 + counter))


def test_malformed_and_duplicate_datagrams_are_skipped_and_a_late_one_put_in_place() -> None:
    datagrams = [
        wire(1),
        b"6d 1 [0 1.0][oops",  # malformed
        wire(2),
        wire(2),  # duplicate
        wire(5),  # 3 dropped
        wire(4),  # overtaken by 5: put back before it
        encode(DTrackFrame(frame_counter=6, markers=())),  # no human: not a Frame
        wire(7),
    ]

    async def main() -> tuple[list[int], DTrackSource]:
        async with DTrackSource("udp://127.0.0.1:0") as source:
            send_all(source.local_address, datagrams)
            frames = await collect(source, 5)
            return [f.frame_number for f in frames], source

    numbers, source = asyncio.run(main())
    assert numbers == [1, 2, 4, 5, 7]
    h = source.health.snapshot()
    # 3 never came; 6 carried no human, so no frame of it either
    assert (h.malformed, h.duplicates, h.out_of_order, h.late, h.dropped) == (1, 1, 1, 0, 2)
    assert source.without_human == 1


def test_multicast_group_on_the_loopback_interface() -> None:
    group = "239.255.42.77"
    sent = list(itertools.islice(swinging_frames(BODY.skeleton), 10))

    async def main() -> list[Frame]:
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("", 0))
        port = probe.getsockname()[1]
        probe.close()
        async with DTrackSource(f"udp://{group}:{port}", interface="127.0.0.1") as source:
            emulator = DTrackEmulator(
                (group, port), BODY, iter(sent), rate_hz=200, interface="127.0.0.1"
            )
            sender = asyncio.create_task(emulator.run())
            frames = await collect(source, len(sent))
            await sender
            return frames

    assert len(asyncio.run(main())) == 10


def test_registry_opens_the_dtrack_source() -> None:
    source = open_source("dtrack", listen="udp://127.0.0.1:0")
    assert isinstance(source, DTrackSource)
    assert source.skeleton is BODY.skeleton or source.skeleton == BODY.skeleton


def test_the_synthetic_walker_arrives_as_sent() -> None:
    from mocapbench.motion.walker import skeleton_template, stream_frames

    assert BODY.skeleton.same_structure(skeleton_template("art"))
    sent = list(itertools.islice(stream_frames(4.0, skeleton="art", rate_hz=120, seed=3), 48))

    async def main() -> list[Frame]:
        async with DTrackSource("udp://127.0.0.1:0") as source:
            emulator = DTrackEmulator(source.local_address, BODY, iter(sent), rate_hz=240)
            sender = asyncio.create_task(emulator.run())
            frames = await collect(source, len(sent))
            await sender
            return frames

    frames = asyncio.run(main())
    for original, got in zip(sent, frames, strict=True):
        assert np.array_equal(got.valid, original.valid)
        np.testing.assert_allclose(got.position[got.valid], original.position[got.valid], atol=2e-6)
        dots = np.abs(np.sum(got.orientation[got.valid] * original.orientation[got.valid], axis=1))
        assert dots.min() > 1 - 1e-9  # the same rotation (q and -q alike)


def test_firewall_message_goes_from_the_data_port_to_the_controller() -> None:
    async def main() -> tuple[bytes, tuple[str, int], tuple[str, int]]:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as controller:
            controller.bind(("127.0.0.1", 0))
            controller.settimeout(5)
            where = f"127.0.0.1:{controller.getsockname()[1]}"
            async with DTrackSource("udp://127.0.0.1:0", controller=where) as source:
                await asyncio.sleep(0.05)
                message, sender = await asyncio.to_thread(controller.recvfrom, 64)
                return message, sender, source.local_address

    message, sender, data_address = asyncio.run(main())
    assert message == b"fw4dtsdkc\0"
    assert sender == data_address  # from the data port, so the firewall opens for it


def test_client_survives_a_flood_of_mutated_datagrams() -> None:
    import random

    from mocapbench.adapters.mocap.dtrack.codec import DTrackDecodeError, decode

    rng = random.Random(7)
    good = wire(1)
    mutated = []
    for _ in range(400):
        data = bytearray(good)
        for _ in range(rng.randint(1, 5)):
            pos = rng.randrange(len(data))
            data[pos : pos + rng.randint(0, 6)] = bytes(rng.randrange(256) for _ in range(2))
        mutated.append(bytes(data))
    expected_malformed = 0
    for datagram in mutated:
        try:
            decode(datagram)
        except DTrackDecodeError:
            expected_malformed += 1

    async def main() -> tuple[list[int], DTrackSource]:
        async with DTrackSource("udp://127.0.0.1:0") as source:
            for start in range(0, len(mutated), 40):  # in batches: never overflow the buffer
                send_all(source.local_address, mutated[start : start + 40])
                await asyncio.sleep(0.02)
            send_all(source.local_address, [wire(10**6)])
            numbers = []
            async for frame in source.frames():
                numbers.append(frame.frame_number)
                if frame.frame_number == 10**6:
                    return numbers, source
            return numbers, source

    numbers, source = asyncio.run(asyncio.wait_for(main(), 10))
    assert numbers[-1] == 10**6  # still receiving after the flood
    assert source.health.malformed == expected_malformed > 100
