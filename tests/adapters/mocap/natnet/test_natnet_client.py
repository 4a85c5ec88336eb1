"""Client against the emulated Motive over real loopback sockets (multicast and unicast)."""

from __future__ import annotations

import asyncio
import itertools
import socket

import numpy as np
import pytest
from natnet_testing import toy_frames, toy_skeleton
from scipy.spatial.transform import Rotation

from mocapbench.adapters.mocap import source
from mocapbench.adapters.mocap.natnet import codec
from mocapbench.adapters.mocap.natnet.axes import (
    points_y_up_to_z_up,
    points_z_up_to_y_up,
    quats_y_up_to_z_up,
)
from mocapbench.adapters.mocap.natnet.client import NatNetSource, skeleton_from_description
from mocapbench.adapters.mocap.natnet.emulator import NatNetEmulator, server_ticks
from mocapbench.adapters.mocap.source import SourceError
from mocapbench.motion import Frame, Take
from mocapbench.motion.rotations import Y_UP_TO_Z_UP, conjugate_by

TIMEOUT_S = 10.0


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, TIMEOUT_S))


async def collect(src: NatNetSource, n: int) -> list[Frame]:
    frames = []
    async for frame in src.frames():
        frames.append(frame)
        if len(frames) == n:
            break
    return frames


def test_axis_mapping_is_the_documented_rotation():
    rng = np.random.default_rng(3)
    points = rng.normal(size=(10, 3))
    np.testing.assert_allclose(points_y_up_to_z_up(points), Y_UP_TO_Z_UP.apply(points))
    np.testing.assert_allclose(points_z_up_to_y_up(points_y_up_to_z_up(points)), points)
    quats = Rotation.random(10, random_state=4).as_quat()
    np.testing.assert_allclose(quats_y_up_to_z_up(quats), conjugate_by(quats, Y_UP_TO_Z_UP))


@pytest.mark.parametrize(
    ("bitstream", "multicast"),
    [("4.1", True), ("4.1", False), ("4.0", True), ("3.1", False), ("3.0", True), ("2.10", True)],
)
def test_frames_arrive_as_sent_in_the_canonical_frame(bitstream, multicast):
    sent: dict[int, Frame] = {}
    frames = toy_frames()

    def remember():
        for frame in frames:
            sent[frame.frame_number] = frame
            yield frame

    async def main() -> None:
        emulator = NatNetEmulator(
            toy_skeleton(),
            remember(),
            bitstream=bitstream,
            rate_hz=400,
            command_port=0,
            data_port=0,
            multicast_group="239.255.42.99" if multicast else None,
        )
        await emulator.start()
        # a 2.x server info does not say the data port: the client must be told
        client = NatNetSource(command_port=emulator.command_port, data_port=emulator.data_port)
        async with emulator, client as src:
            assert src.version == codec.Version.parse(bitstream)
            assert src.multicast is multicast
            assert src.skeleton is not None
            assert src.skeleton.same_structure(toy_skeleton())
            np.testing.assert_allclose(src.skeleton.offsets, toy_skeleton().offsets, atol=1e-7)
            got = await collect(src, 30)
            for frame in got:
                original = sent[frame.frame_number]
                np.testing.assert_allclose(frame.position, original.position, atol=1e-6)
                np.testing.assert_allclose(frame.orientation, original.orientation, atol=1e-6)
                np.testing.assert_array_equal(frame.valid, original.valid)
                assert frame.source_time == pytest.approx(original.source_time, abs=1e-4)
            assert not all(f.valid.all() for f in got)  # the occlusions made it through
            take = Take.from_frames(src.skeleton, got)  # Frames become a Take without loss
            np.testing.assert_array_equal(take.frame, [f.frame_number for f in got])
            health = src.health.snapshot()
            assert health.frames >= 30 and health.malformed == 0
            assert health.dropped == 0
            assert await src.frame_rate() == 400.0

    run(main())


def test_malformed_datagrams_are_counted_and_the_stream_goes_on():
    async def main() -> None:
        emulator = NatNetEmulator(
            toy_skeleton(), toy_frames(), rate_hz=200, command_port=0, multicast_group=None
        )
        async with emulator, NatNetSource(command_port=emulator.command_port) as src:
            await collect(src, 3)
            client_address = next(iter(emulator.unicast_clients))
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rogue:
                for junk in (b"\x07\x00\x50\x00" + b"\xff" * 80, b"\x07", b"\x05\x00\x02\x00ab"):
                    rogue.sendto(junk, client_address)
            await collect(src, 10)
            assert src.health.snapshot().malformed == 3

    run(main())


def test_a_model_change_is_followed_by_a_new_skeleton():
    async def main() -> None:
        emulator = NatNetEmulator(
            toy_skeleton(), toy_frames(), rate_hz=200, command_port=0, data_port=0
        )
        async with emulator, NatNetSource(command_port=emulator.command_port) as src:
            await collect(src, 2)
            assert src.skeleton is not None and src.skeleton.n_joints == 6
            smaller = toy_skeleton()
            from mocapbench.motion import Skeleton

            three = Skeleton(smaller.names[:3], smaller.parents[:3], smaller.offsets[:3])
            emulator._frames = toy_frames(n_joints=3, first=10_000)
            emulator.set_skeleton(three, "Small", skeleton_id=2)
            async for frame in src.frames():
                if frame.position.shape == (3, 3):
                    break
            assert src.skeleton.names == three.names and src.skeleton_id == 2

    run(main())


def test_unicast_client_can_switch_the_bitstream_and_keeps_streaming():
    async def main() -> None:
        emulator = NatNetEmulator(
            toy_skeleton(), toy_frames(), rate_hz=200, command_port=0, multicast_group=None
        )
        async with emulator:
            src = NatNetSource(
                command_port=emulator.command_port, bitstream="3.0", keepalive_interval_s=0.05
            )
            async with src:
                assert src.version == codec.Version(3, 0) == emulator.bitstream
                frames = await collect(src, 20)
                assert len(frames) == 20
            await asyncio.sleep(0.05)  # let the emulator read the client's NAT_DISCONNECT
            assert not emulator.unicast_clients

    run(main())


def test_clock_sync_gives_an_offset_and_a_latency_estimate():
    async def main() -> None:
        emulator = NatNetEmulator(toy_skeleton(), toy_frames(), rate_hz=200, command_port=0)
        async with (
            emulator,
            NatNetSource(command_port=emulator.command_port, clock_sync_interval_s=0.02) as src,
        ):
            await collect(src, 40)
            # the emulator's clock is the host's monotonic clock in 10 MHz ticks: offset ~ 0
            assert src.clock_offset_ns is not None and abs(src.clock_offset_ns) < 2_000_000
            latency = src.health.snapshot().latency_s
            # the emulated camera exposure is 4 ms before transmit, loopback adds little
            assert latency is not None and 0.0035 < latency < 0.05

    run(main())


def test_no_server_is_a_clear_source_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as unused:
        unused.bind(("127.0.0.1", 0))
        port = unused.getsockname()[1]

    async def main() -> None:
        with pytest.raises(SourceError, match="no server info"):
            async with NatNetSource(command_port=port, timeout_s=0.3):
                pass

    run(main())


def test_registered_as_natnet():
    assert "natnet" in source.source_names()
    assert isinstance(source.open_source("natnet", command_port=1), NatNetSource)


def test_skeleton_hierarchy_is_ordered_parents_first():
    bones = (
        codec.RigidBodyDescription("LShin", 4, 3, (0.0, -0.4, 0.0)),
        codec.RigidBodyDescription("Hip", 1, 0, (0.0, 1.0, 0.0)),
        codec.RigidBodyDescription("LThigh", 3, 1, (0.1, 0.0, 0.0)),
    )
    skeleton, order = skeleton_from_description(codec.SkeletonDescription("S", 1, bones))
    assert skeleton.names == ("Hip", "LThigh", "LShin") and order == [1, 3, 4]
    assert skeleton.parents == (-1, 0, 1)
    np.testing.assert_allclose(skeleton.offsets[0], [0.0, 0.0, 1.0])  # Y up -> Z up
    looped = (*bones[:2], codec.RigidBodyDescription("X", 5, 5, (0, 0, 0)))
    with pytest.raises(SourceError):
        skeleton_from_description(codec.SkeletonDescription("S", 1, looped))


def test_emulator_answers_commands_like_motive():
    async def main() -> None:
        frames = itertools.islice(toy_frames(), 10_000)
        emulator = NatNetEmulator(toy_skeleton(), frames, rate_hz=100, command_port=0)
        async with emulator, NatNetSource(command_port=emulator.command_port) as src:
            assert (await src.send_command("Bitstream")).text == "Bitstream,4.1"
            assert (await src.send_command("TimelineStop")).as_int() == 0
            assert not emulator.playing
            assert (await src.send_command("TimelinePlay")).as_int() == 0
            assert (await src.send_command("NoSuchCommand")).as_int() == -1
            # multicast servers keep their bitstream
            assert (await src.send_command("Bitstream,3.0")).as_int() == -1

    run(main())


def test_mutated_frames_are_counted_and_real_frames_keep_coming():
    from natnet_testing import mutate

    async def main() -> None:
        emulator = NatNetEmulator(
            toy_skeleton(), toy_frames(), rate_hz=200, command_port=0, multicast_group=None
        )
        async with emulator, NatNetSource(command_port=emulator.command_port) as src:
            first = await collect(src, 3)
            client_address = next(iter(emulator.unicast_clients))
            frame = emulator.frame_of_data(next(toy_frames()), server_ticks())
            real = codec.encode(frame, emulator.bitstream)
            rng = np.random.default_rng(11)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rogue:
                for _ in range(300):
                    rogue.sendto(mutate(real, rng), client_address)
                    await asyncio.sleep(0)
            later = await collect(src, 60)
            # the emulator's own numbering goes on past the barrage (mutants are frame 0)
            assert later[-1].frame_number > first[-1].frame_number + 20
            assert src.health.snapshot().malformed > 0

    run(main())


def test_a_restarted_frame_numbering_is_followed():
    async def main() -> None:
        emulator = NatNetEmulator(
            toy_skeleton(), toy_frames(first=50_000), rate_hz=300, command_port=0
        )
        async with emulator, NatNetSource(command_port=emulator.command_port) as src:
            await collect(src, 5)
            emulator._frames = toy_frames(first=0)  # Motive looping a take back to frame 0
            got = await collect(src, 20)
            assert got[-1].frame_number < 1000
            assert src.health.restarts == 1

    run(main())


def test_discovery_finds_the_emulated_server():
    from mocapbench.adapters.mocap.natnet.client import discover_servers

    async def main() -> None:
        emulator = NatNetEmulator(
            toy_skeleton(), toy_frames(), rate_hz=50, command_port=0, bitstream="3.1"
        )
        async with emulator:
            found = await discover_servers("127.0.0.1", emulator.command_port, timeout_s=0.3)
        ((address, info),) = found.items()
        assert address == ("127.0.0.1", emulator.command_port)
        assert info.app_name == "Motive" and info.natnet_version == codec.Version(3, 1)

    run(main())


@pytest.mark.parametrize("multicast", [False, True], ids=["unicast", "multicast"])
def test_a_restarted_server_is_subscribed_again_and_its_new_bitstream_is_used(multicast):
    """Motive restarted on the same ports, now streaming bitstream 3.1, its frames numbered
    from 0 again. Before: a unicast client got nothing more (the new server did not know it:
    keep-alives do not subscribe), and a multicast client decoded 3.1 frames as 4.1."""
    group = "239.255.42.99" if multicast else None

    async def main() -> None:
        first = NatNetEmulator(
            toy_skeleton(),
            toy_frames(first=5_000),
            rate_hz=200,
            command_port=0,
            data_port=0,
            multicast_group=group,
        )
        await first.start()
        port, data_port = first.command_port, first.data_port
        notes: list[str] = []
        src = NatNetSource(command_port=port, resubscribe_after_s=0.2, max_resubscribe_s=0.4)
        src.on_note = notes.append
        async with src:
            before = await collect(src, 10)
            assert src.version == codec.Version(4, 1)
            await first.stop()  # the server goes away ...
            await asyncio.sleep(0.6)
            second = NatNetEmulator(  # ... and comes back on the same ports, another version
                toy_skeleton(),
                toy_frames(first=0, seed=5),
                bitstream="3.1",
                rate_hz=200,
                command_port=port,
                data_port=data_port,
                multicast_group=group,
            )
            async with second:
                after = []
                async for frame in src.frames():
                    if frame.frame_number < 1000:
                        after.append(frame)
                    if len(after) == 20:
                        break
        assert before[-1].frame_number >= 5_009
        assert src.version == codec.Version(3, 1)
        assert src.version_changes == [(codec.Version(4, 1), codec.Version(3, 1))]
        assert src.resubscribes >= 1
        assert src.health.snapshot().segments == 2
        assert src.health.snapshot().malformed == 0  # no 3.1 frame decoded as 4.1
        assert any("came back with bitstream 3.1 (was 4.1" in note for note in notes), notes
        # the new server's frames are what it sent (poses of seed 5), in order
        expected = itertools.islice(toy_frames(first=0, seed=5), 5_000)
        by_number = {f.frame_number: f for f in expected}
        for frame in after:
            np.testing.assert_allclose(frame.position, by_number[frame.frame_number].position,
                                       atol=1e-5)  # fmt: skip
        numbers = [f.frame_number for f in after]
        assert numbers == sorted(numbers)

    run(main())
