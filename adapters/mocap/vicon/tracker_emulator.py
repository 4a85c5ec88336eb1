"""Emulated Vicon Tracker UDP object stream: one object per joint of any stream of Frames,
named after the joint, sent to a UDP address (unicast, broadcast or multicast)."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from mocapbench.adapters.mocap.pacing import check_time_scale, wall_period_ns
from mocapbench.adapters.net import open_udp_sender
from mocapbench.motion import Frame, Skeleton

from .tracker import DEFAULT_PORT, TrackerDecodeError, TrackerObject, split_frame
from .tracker_client import EULER_ORDER

logger = logging.getLogger(__name__)


def frame_objects(frame: Frame, skeleton: Skeleton) -> tuple[TrackerObject, ...]:
    """The objects Tracker would send for ``frame``: mm, Euler XYZ; occluded ones left out."""
    usable = (
        np.asarray(frame.valid, dtype=bool)
        & np.all(np.isfinite(frame.position), axis=1)
        & np.all(np.isfinite(frame.orientation), axis=1)
    )
    rows = np.flatnonzero(usable)
    if not len(rows):
        return ()
    euler = Rotation.from_quat(np.asarray(frame.orientation)[rows]).as_euler(EULER_ORDER)
    position = np.asarray(frame.position)[rows] * 1000.0
    return tuple(
        TrackerObject(skeleton.names[j], tuple(p.tolist()), tuple(e.tolist()))
        for j, p, e in zip(rows, position, euler, strict=True)
    )


class ViconTrackerEmulator:
    """Sends the datagrams of one frame of ``frames`` every 1/``rate_hz`` s to ``target``.

    Paced on the monotonic clock from the start, like the other emulators; Tracker's own
    ceiling for this stream is 100 Hz (Tracker 3.10), not enforced here. ``time_scale`` k
    sends frame n at wall offset n / (rate_hz * k); the frame numbers are the source's.
    """

    def __init__(
        self,
        skeleton: Skeleton,
        frames: Iterator[Frame],
        *,
        target: tuple[str, int] = ("127.0.0.1", DEFAULT_PORT),
        rate_hz: float = 100.0,
        interface: str | None = None,
        time_scale: float = 1.0,
    ) -> None:
        if rate_hz <= 0:
            raise ValueError("rate_hz must be positive")
        self.time_scale = check_time_scale(time_scale, TrackerDecodeError, "Vicon Tracker emulator")
        self.skeleton = skeleton
        self.frames = frames
        self.target = target
        self.rate_hz = rate_hz
        self.interface = interface
        self.sent_frames = 0
        self.sent_datagrams = 0

    def datagrams(self, frame: Frame) -> list[bytes]:
        return split_frame(frame.frame_number, frame_objects(frame, self.skeleton))

    async def run(self, max_frames: int | None = None) -> int:
        """Stream until ``frames`` ends, ``max_frames`` were sent or the task is cancelled."""
        loop = asyncio.get_running_loop()
        sock = open_udp_sender(self.target, self.interface)
        transport, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, sock=sock)
        period_ns = wall_period_ns(self.rate_hz, self.time_scale)
        start = time.monotonic_ns()
        logger.info("Vicon Tracker emulator: %g Hz to udp://%s:%d", self.rate_hz, *self.target)
        try:
            while max_frames is None or self.sent_frames < max_frames:
                frame = next(self.frames, None)
                if frame is None:
                    break
                for datagram in self.datagrams(frame):
                    transport.sendto(datagram, self.target)
                    self.sent_datagrams += 1
                self.sent_frames += 1
                delay_ns = start + self.sent_frames * period_ns - time.monotonic_ns()
                await asyncio.sleep(max(delay_ns, 0) * 1e-9)
        finally:
            transport.close()
        return self.sent_frames
