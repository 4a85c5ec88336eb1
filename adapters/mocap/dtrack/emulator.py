"""Emulated DTrack: sends the ASCII UDP output of one ART-Human body, as DTrack does, from any
stream of Frames (the synthetic walker, a recorded take, ...)."""

from __future__ import annotations

import asyncio
import datetime as dt
import logging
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
    the Unix time of the first datagram plus (datagrams sent) / ``rate_hz``; ``time_scale`` k
    sends them k times faster than that (frame n at wall offset n / (rate_hz * k)).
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
    ) -> None:
        if rate_hz <= 0:
            raise ValueError("rate_hz must be positive")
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
        message = dtrack_message(
            frame, self.body, self.frame_counter, unix_time, human_id=self.human_id
        )
        self.frame_counter += 1
        self._messages += 1
        return encode(message)

    async def run(self, max_frames: int | None = None) -> int:
        """Stream until ``frames`` ends, ``max_frames`` were sent or the task is cancelled."""
        loop = asyncio.get_running_loop()
        sock = open_udp_sender(self.target, self.interface)
        transport, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, sock=sock)
        period_ns = wall_period_ns(self.rate_hz, self.time_scale)
        start = time.monotonic_ns()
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
                transport.sendto(datagram, self.target)
                self.sent += 1
                delay_ns = start + self.sent * period_ns - time.monotonic_ns()
                await asyncio.sleep(max(delay_ns, 0) * 1e-9)
        finally:
            transport.close()
        return self.sent
