"""Stream health measured from the source, on real loopback sockets: a lossy relay between a
DTrack emulator and its client, a backlog delivered at once, a Vicon server restarted
mid-stream. The oracle is what the relay or the emulator did, read from the datagrams
themselves (DTrack's ``fr`` line), not from the client's code."""

from __future__ import annotations

import asyncio
import itertools
import random
import re
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import pytest
from dtrack_motion import swinging_frames

from mocapbench.adapters.mocap.dtrack import DTrackEmulator, DTrackSource, load_body
from mocapbench.adapters.mocap.source import MocapSource
from mocapbench.adapters.mocap.vicon import ViconEmulator, ViconSource
from mocapbench.motion import Frame

BODY = load_body()
FRAME_LINE = re.compile(rb"^fr (\d+)", re.MULTILINE)


def frame_counter(datagram: bytes) -> int:
    match = FRAME_LINE.search(datagram)
    assert match is not None, datagram[:40]
    return int(match.group(1))


@dataclass
class LossyRelay(asyncio.DatagramProtocol):
    """Forwards datagrams to ``target``, dropping, duplicating and swapping (an earlier
    datagram sent after the next one) with a seeded RNG; ``forwarded`` is what left, in
    order. The first ``untouched`` datagrams pass as they are (the stream's start is known).
    ``stalled`` holds everything back until :meth:`flush` (a sender that stopped, then sent
    its backlog at once)."""

    target: tuple[str, int]
    seed: int
    drop: float = 0.0
    duplicate: float = 0.0
    swap: float = 0.0
    untouched: int = 5
    stalled: bool = False
    forwarded: list[int] = field(default_factory=list)
    dropped: list[int] = field(default_factory=list)
    received: int = 0

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed)
        self._held: bytes | None = None
        self._backlog: list[bytes] = []
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def _send(self, datagram: bytes) -> None:
        assert self.transport is not None
        self.forwarded.append(frame_counter(datagram))
        self.transport.sendto(datagram, self.target)

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.received += 1
        if self.stalled:
            self._backlog.append(data)
            return
        if self._held is not None:  # the swap completes: the later one went first
            held, self._held = self._held, None
            self._send(data)
            self._send(held)
            return
        roll = self.rng.random()
        if self.received <= self.untouched or roll >= self.drop + self.duplicate + self.swap:
            self._send(data)
        elif roll < self.drop:
            self.dropped.append(frame_counter(data))
        elif roll < self.drop + self.duplicate:
            self._send(data)
            self._send(data)
        else:
            self._held = data

    def flush(self) -> None:
        """The stall ends: the backlog leaves at once."""
        self.stalled = False
        backlog, self._backlog = self._backlog, []
        for datagram in backlog:
            self._send(datagram)

    def finish(self) -> None:
        if self._held is not None:
            held, self._held = self._held, None
            self._send(held)


@dataclass(frozen=True)
class Expected:
    """What a client must count, computed from the sequence the relay forwarded."""

    unique: int
    dropped: int
    duplicates: int
    out_of_order: int

    @classmethod
    def of(cls, forwarded: list[int]) -> Expected:
        seen: set[int] = set()
        newest = None
        duplicates = out_of_order = 0
        for number in forwarded:
            if number in seen:
                duplicates += 1
                continue
            if newest is not None and number < newest:
                out_of_order += 1
            seen.add(number)
            newest = number if newest is None else max(newest, number)
        span = max(seen) - min(seen) + 1
        return cls(len(seen), span - len(seen), duplicates, out_of_order)


async def relayed_stream(
    relay_options: dict[str, Any],
    frames: int,
    rate_hz: float,
    time_scale: float,
    during: Callable[[LossyRelay, DTrackSource], Any] | None = None,
) -> tuple[list[Frame], LossyRelay, DTrackSource]:
    """``frames`` DTrack frames from the emulator through a :class:`LossyRelay` to the client;
    everything the client delivered (it is drained until the stream has been quiet)."""
    loop = asyncio.get_running_loop()
    async with DTrackSource("udp://127.0.0.1:0") as source:
        relay = LossyRelay(source.local_address, **relay_options)
        transport, _ = await loop.create_datagram_endpoint(
            lambda: relay, local_addr=("127.0.0.1", 0)
        )
        relay_address = transport.get_extra_info("sockname")[:2]
        # a few poses over and over: the emulator numbers the frames itself, and computing
        # poses would take the CPU the client needs on a loaded machine
        motion = itertools.cycle(list(itertools.islice(swinging_frames(BODY.skeleton), 25)))
        emulator = DTrackEmulator(
            relay_address, BODY, motion, rate_hz=rate_hz, time_scale=time_scale
        )
        got: list[Frame] = []

        async def drain() -> None:
            async for frame in source.frames():
                got.append(frame)

        reader = asyncio.create_task(drain())
        sender = asyncio.create_task(emulator.run(max_frames=frames))
        if during is not None:
            await during(relay, source)
        await sender
        await asyncio.sleep(0.05)
        relay.finish()
        delivered = -1
        while delivered != len(got):  # quiet for half a second: everything is in
            delivered = len(got)
            await asyncio.sleep(0.5)
        reader.cancel()
        transport.close()
        return got, relay, source


@pytest.mark.parametrize(
    ("drop", "duplicate", "swap", "seed"),
    [(0.05, 0.03, 0.03, 14), (0.0, 0.0, 0.02, 5)],
    ids=["drop5-dup3-swap3", "swap2-no-loss"],
)
def test_a_lossy_relay_is_counted_exactly_and_swapped_frames_are_put_in_place(
    drop: float, duplicate: float, swap: float, seed: int
) -> None:
    options = {"seed": seed, "drop": drop, "duplicate": duplicate, "swap": swap}
    got, relay, source = asyncio.run(relayed_stream(options, 1500, 250.0, 8.0))
    expected = Expected.of(relay.forwarded)
    assert expected.dropped == len(relay.dropped)  # the oracle agrees with the relay's log
    health = source.health.snapshot()
    assert health.dropped == expected.dropped
    assert health.duplicates == expected.duplicates
    assert health.out_of_order == expected.out_of_order > 0
    numbers = [f.frame_number for f in got]
    assert numbers == sorted(set(numbers))  # in order, each once
    # every frame that arrived was delivered, except any that came after its hold ran out:
    # the relay sends a swapped datagram after the next one, so a sender stalled for longer
    # than the hold (20 ms, a loaded machine) makes it late; counted as late, never dropped
    assert len(numbers) == expected.unique - health.late
    assert health.late < expected.out_of_order / 2
    if drop == 0:
        assert health.drop_fraction == 0.0


def test_a_backlog_delivered_at_once_does_not_change_the_rate_or_count_drops() -> None:
    """The sender stalls while 250 frames are due (2.5 s at 100 Hz), then sends its backlog
    at once: the rate is the source clock's (right after the burst too), nothing is lost."""
    after_burst = []

    async def stall(relay: LossyRelay, source: DTrackSource) -> None:
        await asyncio.sleep(0.3)
        relay.stalled = True
        while len(relay._backlog) < 250:
            await asyncio.sleep(0.01)
        before = source.health.snapshot()
        relay.flush()
        while source.health.frames < before.frames + 250:  # the backlog is decoded
            await asyncio.sleep(0.001)
        after_burst.append((before, source.health.snapshot()))

    got, relay, source = asyncio.run(relayed_stream({"seed": 1}, 700, 100.0, 1.0, during=stall))
    assert len(got) == 700 and len(relay.forwarded) == 700
    ((before, snapshot),) = after_burst
    assert snapshot.rate_hz == pytest.approx(100.0, rel=1e-3)
    health = source.health.snapshot()
    assert (health.dropped, health.out_of_order, health.late) == (0, 0, 0)
    burst = snapshot.since(before)
    # receive times now say whatever pace this host decoded the backlog at; the source's
    # clock still says 100 Hz
    assert burst.frames >= 250
    assert burst.rate_hz == pytest.approx(100.0, rel=1e-3)
    assert burst.drop_fraction == 0.0


def free_tcp_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


async def take(source: MocapSource, n: int, timeout: float = 10.0) -> list[Frame]:
    frames: list[Frame] = []

    async def run() -> None:
        async for frame in source.frames():
            frames.append(frame)
            if len(frames) == n:
                return

    await asyncio.wait_for(run(), timeout)
    return frames


def test_a_restarted_vicon_server_starts_a_new_segment_and_frames_keep_coming() -> None:
    """Issue 14 item 4: the client said "reconnected" and delivered nothing more, because the
    restarted server numbers from 1 again."""
    skeleton = BODY.skeleton
    port = free_tcp_port()

    def server(first: int) -> ViconEmulator:
        return ViconEmulator(
            skeleton,
            swinging_frames(skeleton),
            port=port,
            rate_hz=200.0,
            first_frame_number=first,
        )

    async def main() -> tuple[list[Frame], list[Frame], ViconSource]:
        first = server(5000)
        running = asyncio.create_task(first.run())
        await asyncio.sleep(0.2)
        async with ViconSource("127.0.0.1", port, max_backoff_s=0.2) as source:
            before = await take(source, 100)
            running.cancel()
            await asyncio.gather(running, return_exceptions=True)
            await first.close()
            second = server(1)  # a restart: numbering from 1 again
            running = asyncio.create_task(second.run())
            try:
                after = await take(source, 100)
            finally:
                running.cancel()
                await asyncio.gather(running, return_exceptions=True)
                await second.close()
            return before, after, source

    before, after, source = asyncio.run(main())
    assert before[-1].frame_number > 5000
    # frames of the old server still queued may come first; then the new numbering
    restarted = [f for f in after if f.frame_number < 5000]
    assert len(restarted) > 50 and restarted[0].frame_number < 100
    health = source.health.snapshot()
    assert health.segments == 2
    assert source.reconnects == 1
