"""Every emulator at ``time_scale`` k: frames arrive k times faster than the nominal rate while
what they carry (frame numbers, timestamps, the rate) stays in session time; and the raw
``datagram_tap`` of every UDP receive path sees exactly the datagrams the client decoded."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import socket
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from mocapbench.adapters.mocap.captury import CapturyEmulator, CapturySource
from mocapbench.adapters.mocap.captury.codec import CapturyDecodeError
from mocapbench.adapters.mocap.dtrack import DTrackEmulator, DTrackSource
from mocapbench.adapters.mocap.dtrack.body import body_for_skeleton
from mocapbench.adapters.mocap.dtrack.codec import DTrackDecodeError
from mocapbench.adapters.mocap.natnet.client import NatNetSource
from mocapbench.adapters.mocap.natnet.codec import NatNetError
from mocapbench.adapters.mocap.natnet.emulator import NatNetEmulator
from mocapbench.adapters.mocap.qualisys.client import QualisysSource
from mocapbench.adapters.mocap.qualisys.codec import QtmDecodeError
from mocapbench.adapters.mocap.qualisys.emulator import QtmEmulator
from mocapbench.adapters.mocap.source import MocapSource
from mocapbench.adapters.mocap.vicon import ViconEmulator, ViconSource, ViconTrackerEmulator
from mocapbench.adapters.mocap.vicon.codec import ViconDecodeError
from mocapbench.adapters.mocap.vicon.tracker import TrackerDecodeError
from mocapbench.adapters.mocap.vicon.tracker_client import ViconTrackerSource
from mocapbench.motion import Frame
from mocapbench.motion.walker import skeleton_template, stream_frames

# 50 Hz x 4 = 200 frames/s: within what every emulator + client pair manages in one process
# on a loaded machine (DTrack and Vicon Tracker top out near 400 frames/s there)
RATE = 50.0
K = 4.0
SESSION_S = 2.0
N = round(SESSION_S * RATE)  # frames in 2 s of session time

Tapped = tuple[bytes, tuple[str, int], tuple[str, int], int]


def walker_frames(skeleton: str) -> Any:
    return stream_frames(4.0, skeleton=skeleton, rate_hz=RATE, seed=3)


@dataclass
class Run:
    """One emulator and a client of it on loopback."""

    source: MocapSource
    # the address the client receives data on, for a rogue datagram (None: TCP only)
    data_address: Callable[[], tuple[str, int]] | None = None
    sent_datagrams: Callable[[], int] | None = None
    tasks: list[asyncio.Task[Any]] = field(default_factory=list)


@contextlib.asynccontextmanager
async def dtrack(time_scale: float) -> AsyncIterator[Run]:
    template = skeleton_template("art")
    async with DTrackSource("udp://127.0.0.1:0", rate_hz=RATE) as source:
        emulator = DTrackEmulator(
            source.local_address,
            body_for_skeleton(template),
            walker_frames("art"),
            rate_hz=RATE,
            time_scale=time_scale,
        )
        task = asyncio.create_task(emulator.run())
        yield Run(source, lambda: source.local_address, lambda: emulator.sent, [task])
        task.cancel()


@contextlib.asynccontextmanager
async def natnet(time_scale: float, multicast: bool = False) -> AsyncIterator[Run]:
    emulator = NatNetEmulator(
        skeleton_template("optitrack"),
        walker_frames("optitrack"),
        rate_hz=RATE,
        command_port=0,
        data_port=0,
        multicast_group="239.255.42.99" if multicast else None,
        time_scale=time_scale,
    )
    async with emulator:
        client = NatNetSource(command_port=emulator.command_port, data_port=emulator.data_port)
        async with client as source:
            if multicast:
                address = None  # a rogue datagram would have to go to the group
            else:

                def address() -> tuple[str, int]:
                    return next(iter(emulator.unicast_clients))

            yield Run(source, address, lambda: emulator.frames_sent)


@contextlib.asynccontextmanager
async def vicon(time_scale: float) -> AsyncIterator[Run]:
    emulator = ViconEmulator(
        skeleton_template("vicon"),
        walker_frames("vicon"),
        port=0,
        rate_hz=RATE,
        time_scale=time_scale,
    )
    await emulator.start()
    task = asyncio.create_task(emulator.run())
    async with ViconSource(*emulator.address) as source:
        yield Run(source, tasks=[task])
    task.cancel()


@contextlib.asynccontextmanager
async def vicon_tracker(time_scale: float) -> AsyncIterator[Run]:
    skeleton = skeleton_template("vicon")
    async with ViconTrackerSource("udp://127.0.0.1:0", skeleton=skeleton, rate_hz=RATE) as source:
        emulator = ViconTrackerEmulator(
            skeleton,
            walker_frames("vicon"),
            target=source.local_address,
            rate_hz=RATE,
            time_scale=time_scale,
        )
        task = asyncio.create_task(emulator.run())
        yield Run(source, lambda: source.local_address, lambda: emulator.sent_datagrams, [task])
        task.cancel()


@contextlib.asynccontextmanager
async def qualisys(time_scale: float, udp: bool = True) -> AsyncIterator[Run]:
    emulator = QtmEmulator(
        skeleton_template("vicon"),
        walker_frames("vicon"),
        rate_hz=RATE,
        port=0,
        time_scale=time_scale,
    )
    async with (
        emulator,
        QualisysSource(*emulator.address, udp_port=0 if udp else None) as source,
    ):

        def address() -> tuple[str, int]:
            assert source.udp_address is not None
            return source.udp_address

        yield Run(source, address if udp else None)


@contextlib.asynccontextmanager
async def captury(time_scale: float) -> AsyncIterator[Run]:
    emulator = CapturyEmulator(
        skeleton_template("captury"),
        walker_frames("captury"),
        port=0,
        rate_hz=RATE,
        time_scale=time_scale,
    )
    async with emulator:
        task = asyncio.create_task(emulator.run())
        async with CapturySource("127.0.0.1", emulator.address[1]) as source:
            yield Run(source, tasks=[task])
        task.cancel()


async def take(source: MocapSource, n: int, timeout: float = 10.0) -> list[Frame]:
    async def first() -> list[Frame]:
        got: list[Frame] = []
        async for frame in source.frames():
            got.append(frame)
            if len(got) == n:
                break
        return got

    return await asyncio.wait_for(first(), timeout)


def run(coro: Any) -> Any:
    return asyncio.run(asyncio.wait_for(coro, 60))


# -- time scale --------------------------------------------------------------------------

VENDORS = {
    "dtrack": dtrack,
    "natnet": natnet,
    "vicon": vicon,
    "vicon-tracker": vicon_tracker,
    "qualisys": qualisys,
    "captury": captury,
}
# vendors whose frames carry their own timestamp (the others derive it from the number)
STAMPED = {"dtrack", "natnet", "qualisys", "captury"}


@pytest.mark.parametrize("vendor", sorted(VENDORS))
def test_two_seconds_of_session_time_arrive_in_a_quarter_of_the_wall_time(vendor: str) -> None:
    async def main() -> tuple[list[Frame], MocapSource]:
        async with VENDORS[vendor](K) as harness:
            await take(harness.source, 5)  # the stream is under way
            return await take(harness.source, N + 1), harness.source

    frames, source = run(main())
    numbers = np.array([f.frame_number for f in frames])
    assert np.all(np.diff(numbers) == 1)  # an ordinary stream: nothing dropped or doubled
    session_s = (numbers[-1] - numbers[0]) / RATE
    assert session_s == pytest.approx(SESSION_S)
    times = np.array([f.source_time for f in frames])
    if vendor in STAMPED:  # the vendor's own timestamps tick at the nominal rate
        np.testing.assert_allclose(np.diff(times), 1.0 / RATE, atol=2e-6)
    else:  # Vicon's SDK numbers frames m_FrameID + 1; the time is m_FrameID periods
        periods = numbers - 1 if vendor == "vicon" else numbers
        np.testing.assert_allclose(times, periods / RATE)
    wall_s = (frames[-1].host_time_ns - frames[0].host_time_ns) * 1e-9
    # 2 s of session time in ~0.5 s of wall time (bounds for a loaded machine)
    assert SESSION_S / K * 0.5 < wall_s < 1.2
    if vendor != "dtrack":  # DTrack does not send its rate; the option gives it
        assert source.rate_hz == RATE  # the nominal rate, from the server


def test_at_time_scale_one_the_pace_is_the_nominal_rate() -> None:
    async def main() -> list[Frame]:
        async with dtrack(1.0) as harness:
            await take(harness.source, 2)
            return await take(harness.source, 26)

    frames = run(main())
    wall_s = (frames[-1].host_time_ns - frames[0].host_time_ns) * 1e-9
    assert wall_s > 0.4  # 25 periods of 20 ms; a time-scaled stream would be far quicker


@pytest.mark.parametrize(
    ("make", "error"),
    [
        (
            lambda k: DTrackEmulator(
                ("127.0.0.1", 9),
                body_for_skeleton(skeleton_template("art")),
                iter(()),
                time_scale=k,
            ),
            DTrackDecodeError,
        ),
        (
            lambda k: NatNetEmulator(skeleton_template("optitrack"), iter(()), time_scale=k),
            NatNetError,
        ),
        (
            lambda k: ViconEmulator(skeleton_template("vicon"), iter(()), time_scale=k),
            ViconDecodeError,
        ),
        (
            lambda k: ViconTrackerEmulator(skeleton_template("vicon"), iter(()), time_scale=k),
            TrackerDecodeError,
        ),
        (lambda k: QtmEmulator(skeleton_template("vicon"), iter(()), time_scale=k), QtmDecodeError),
        (
            lambda k: CapturyEmulator(skeleton_template("captury"), iter(()), time_scale=k),
            CapturyDecodeError,
        ),
    ],
)
def test_a_time_scale_must_be_positive(make: Callable[[float], Any], error: type) -> None:
    for bad in (0.0, -2.0, math.nan, math.inf):
        with pytest.raises(error, match="time_scale must be > 0"):
            make(bad)
    assert make(2.5).time_scale == 2.5


# -- raw datagram tap --------------------------------------------------------------------

TAPPED = {
    "dtrack": dtrack,
    "natnet-unicast": natnet,
    "natnet-multicast": lambda k: natnet(k, multicast=True),
    "vicon-tracker": vicon_tracker,
    "qualisys-udp": qualisys,
    "captury-udp": captury,  # its socket is connected to the server: no rogue sender gets in
}
ROGUE = {"dtrack": b"6d 1 [0 1.0][oops"}  # malformed for its codec (others: a bad header)
BAD_HEADER = b"\x07\x00not a frame of anything"


def decoded(source: MocapSource) -> int:
    """Datagrams the client has decoded or refused so far (one datagram per frame)."""
    h = source.health.snapshot()
    skipped = getattr(source, "without_human", 0) + getattr(source, "frames_without_skeleton", 0)
    return h.frames + h.duplicates + h.out_of_order + h.malformed + skipped


@pytest.mark.parametrize("vendor", sorted(TAPPED))
def test_the_tap_sees_every_data_datagram_the_client_decoded(vendor: str) -> None:
    tapped: list[Tapped] = []
    rogue = ROGUE.get(vendor, BAD_HEADER)

    async def main() -> tuple[MocapSource, int, int, int, bool]:
        async with TAPPED[vendor](K) as harness:
            source = harness.source
            source.datagram_tap = lambda *args: tapped.append(args)
            base = decoded(source)
            await take(source, 20)
            if harness.data_address is not None:  # a malformed datagram is tapped too
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
                    sender.sendto(rogue, harness.data_address())
            await take(source, 20)
            # tap and decoder run in the same callback: compare them at one instant
            n_tapped, n_decoded = len(tapped), decoded(source) - base
            n_sent = -1
            if harness.sent_datagrams is not None and vendor == "vicon-tracker":
                for task in harness.tasks:  # stop sending, let loopback drain
                    task.cancel()
                await asyncio.sleep(0.3)
                n_sent = harness.sent_datagrams() + 1  # and the rogue one
                n_tapped = len(tapped)
            source.datagram_tap = None
            seen = len(tapped)
            if vendor != "vicon-tracker":
                await take(source, 5)
                assert len(tapped) == seen  # no tap, nothing tapped
            return source, n_tapped, n_decoded, n_sent, harness.data_address is not None

    source, n_tapped, n_decoded, n_sent, rogue_sent = run(main())
    health = source.health.snapshot()
    if rogue_sent:
        assert health.malformed == 1
        assert any(payload == rogue for payload, *_ in tapped)
    if vendor == "vicon-tracker":  # a frame may take several datagrams: count datagrams
        assert n_tapped == n_sent
    else:
        assert n_tapped == n_decoded and n_tapped >= 20  # (frames queued before the tap)
    now_ns = time.time_ns()
    for payload, src, local, wall_ns in tapped:
        assert isinstance(payload, bytes) and payload
        assert isinstance(src[0], str) and isinstance(src[1], int) and src[1] > 0
        assert isinstance(local[0], str) and local[1] > 0
        assert now_ns - 60e9 < wall_ns <= now_ns  # time.time_ns(), not the monotonic clock
    assert all(t[3] <= u[3] for t, u in itertools.pairwise(tapped))


def test_a_failing_tap_is_counted_and_the_stream_goes_on() -> None:
    def broken(*_args: object) -> None:
        raise OSError("disk full")

    async def main() -> tuple[list[Frame], MocapSource]:
        async with dtrack(K) as harness:
            harness.source.datagram_tap = broken
            return await take(harness.source, 20), harness.source

    frames, source = run(main())
    assert len(frames) == 20 and source.tap_errors >= 20
