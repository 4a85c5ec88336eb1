"""Emulated DTrack: sends the ASCII UDP output of one ART-Human body, as DTrack does, from any
stream of Frames (the synthetic walker, a recorded take, ...)."""

from __future__ import annotations

import asyncio
import datetime as dt
import logging
import random
import time
from collections.abc import Iterator

from mocapbench.adapters.mocap.pacing import check_time_scale, wall_period_ns
from mocapbench.adapters.net import open_udp_sender
from mocapbench.motion import Frame

from .body import BodyDescription
from .codec import DTrackDecodeError, DTrackFrame, Timestamp2, encode
from .frames import frame_to_human

logger = logging.getLogger(__name__)


def seconds_since_midnight_utc(unix_time: float) -> float:
    """DTrack's ``ts``: seconds since midnight UTC (wraps at midnight)."""
    midnight = dt.datetime.fromtimestamp(unix_time, dt.UTC).replace(
        hour=0, minute=0, second=0, microsecond=0
    )
    return unix_time - midnight.timestamp()


def dtrack_message(
    frame: Frame,
    body: BodyDescription,
    frame_counter: int,
    unix_time: float,
    *,
    human_id: int = 0,
    latency_us: int = 0,
) -> DTrackFrame:
    """The datagram content DTrack3 would send for ``frame``."""
    seconds = int(unix_time)
    return DTrackFrame(
        frame_counter=frame_counter,
        timestamp=seconds_since_midnight_utc(unix_time),
        timestamp2=Timestamp2(seconds, round((unix_time - seconds) * 1e6) % 1_000_000, latency_us),
        bodies_calibrated=0,
        bodies=(),
        humans_calibrated=human_id + 1,
        humans=(frame_to_human(frame, body, human_id),),
        markers=(),
    )


class DTrackEmulator:
    """Sends one datagram per Frame of ``frames`` to ``target`` at ``rate_hz``.

    Frames are paced against the monotonic clock from the start (no drift from sleep overshoot);
    a frame that is late by more than one period is sent at once rather than skipped, and the
    frame counter still counts up by one, as DTrack does. The timestamps are session time:
    the Unix time the first datagram was due plus (datagrams sent) / ``rate_hz``; ``time_scale`` k
    sends them k times faster than that (frame n at wall offset n / (rate_hz * k)).

    Known clock faults, for measuring the timing back (docs/timing.md): ``clock_drift_ppm``
    makes the emulated controller's clock run that much fast against the host's (frames go
    out every period / (1 + ppm), stamped at the nominal period); ``clock_jump_s`` adds a
    step to every timestamp from datagram ``clock_jump_at`` on (the frame counter goes on);
    ``delay_s`` holds each datagram that long after its time, plus a uniform random
    ``delay_jitter_s`` (seeded by ``seed``), as a controller's processing and a network would.
    """

    def __init__(
        self,
        target: tuple[str, int],
        body: BodyDescription,
        frames: Iterator[Frame],
        *,
        rate_hz: float = 60.0,
        human_id: int = 0,
        first_frame_counter: int = 1,
        interface: str | None = None,
        time_scale: float = 1.0,
        clock_drift_ppm: float = 0.0,
        clock_jump_s: float = 0.0,
        clock_jump_at: int | None = None,
        delay_s: float = 0.0,
        delay_jitter_s: float = 0.0,
        seed: int = 0,
        log_sends: bool = False,
    ) -> None:
        if rate_hz <= 0:
            raise ValueError("rate_hz must be positive")
        if not -1e5 < clock_drift_ppm < 1e5:
            raise ValueError("clock_drift_ppm must be within +-100000")
        if delay_s < 0 or delay_jitter_s < 0:
            raise ValueError("delay_s and delay_jitter_s must be >= 0")
        self.clock_drift_ppm = clock_drift_ppm
        self.clock_jump_s = clock_jump_s
        self.clock_jump_at = clock_jump_at
        self.delay_s = delay_s
        self.delay_jitter_s = delay_jitter_s
        self._random = random.Random(seed)
        #: with ``log_sends``: (due, sent) monotonic ns of each datagram, due = its frame's time
        self.send_log: list[tuple[int, int]] | None = [] if log_sends else None
        self.time_scale = check_time_scale(time_scale, DTrackDecodeError, "DTrack emulator")
        self.target = target
        self.body = body
        self.frames = frames
        self.rate_hz = rate_hz
        self.human_id = human_id
        self.interface = interface
        self.frame_counter = first_frame_counter
        self.sent = 0
        self._messages = 0
        self._epoch_unix: float | None = None  # session time 0 (the first datagram)

    def next_datagram(self) -> bytes | None:
        frame = next(self.frames, None)
        if frame is None:
            return None
        if self._epoch_unix is None:
            self._epoch_unix = time.time()
        unix_time = self._epoch_unix + self._messages / self.rate_hz
        if self.clock_jump_at is not None and self._messages >= self.clock_jump_at:
            unix_time += self.clock_jump_s
        message = dtrack_message(
            frame, self.body, self.frame_counter, unix_time, human_id=self.human_id
        )
        self.frame_counter += 1
        self._messages += 1
        return encode(message)

    def _send(self, transport: asyncio.DatagramTransport, datagram: bytes, due: int) -> None:
        transport.sendto(datagram, self.target)
        if self.send_log is not None:
            self.send_log.append((due, time.monotonic_ns()))

    async def run(self, max_frames: int | None = None) -> int:
        """Stream until ``frames`` ends, ``max_frames`` were sent or the task is cancelled."""
        loop = asyncio.get_running_loop()
        sock = open_udp_sender(self.target, self.interface)
        transport, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, sock=sock)
        period_ns: float = wall_period_ns(self.rate_hz, self.time_scale)
        if self.clock_drift_ppm:
            period_ns = 1e9 / (self.rate_hz * self.time_scale * (1 + self.clock_drift_ppm * 1e-6))
        start = time.monotonic_ns()
        if self._epoch_unix is None:  # session time 0 is when the first datagram is due, not
            # when it was built (the walker's first frame can take tens of ms to generate)
            self._epoch_unix = time.time() - (time.monotonic_ns() - start) * 1e-9
        logger.info(
            "DTrack emulator: %g Hz (time scale %g) to udp://%s:%d",
            self.rate_hz,
            self.time_scale,
            *self.target,
        )
        try:
            while max_frames is None or self.sent < max_frames:
                datagram = self.next_datagram()
                if datagram is None:
                    break
                due = round(start + self.sent * period_ns)
                if self.delay_s or self.delay_jitter_s:
                    hold = self.delay_s + self._random.uniform(0.0, self.delay_jitter_s)
                    loop.call_at(due * 1e-9 + hold, self._send, transport, datagram, due)
                else:
                    self._send(transport, datagram, due)
                self.sent += 1
                delay_ns = start + self.sent * period_ns - time.monotonic_ns()
                await asyncio.sleep(max(delay_ns, 0) * 1e-9)
            if self.delay_s or self.delay_jitter_s:  # the datagrams still held go out first
                await asyncio.sleep(self.delay_s + self.delay_jitter_s + 0.01)
        finally:
            transport.close()
        return self.sent
