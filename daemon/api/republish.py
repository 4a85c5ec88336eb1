"""The station's stream on the ZeroMQ frame bus: what ``mocapbench serve`` receives from its
source, republished for other programs (a recorder, a visualiser, a second station).

Topics and message format as ``mocapbench adapter`` publishes them (adapters/mocap/zmq/,
docs/zeromq.md): ``frames.<source>`` for every frame the station's source delivers,
``skeleton.<source>`` on change and every second, ``status.<source>`` (the stream health)
every ``status_every_s``, and the session's events (transitions, stages, steps, running
quality, sessions created/started/finished) on ``events``. It is one-way: commands go to the
HTTP API only.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Sequence
from typing import Any

from mocapbench.adapters.mocap.zmq import BusError, FramePublisher, check_source_name
from mocapbench.motion import Frame, Skeleton

from .state import Daemon

logger = logging.getLogger(__name__)

#: the event kinds that go on the bus (progress and the decimated pose are the page's)
BUS_EVENT_KINDS = frozenset({"transition", "stage", "step", "quality", "session"})


def bus_name(source: str) -> str:
    """The name the station's source goes by on the bus: its registry name, or for a
    ``zmq://HOST:PORT/NAME`` source the name it had on the adapter's bus."""
    if "://" not in source:
        return source
    tail = source.split("://", 1)[1].rsplit("/", 1)
    return tail[1] if len(tail) == 2 and tail[1] else "station"


class StationRepublisher:
    """``daemon``'s frames, health and session events on ``publisher`` as ``name``."""

    def __init__(
        self,
        daemon: Daemon,
        publisher: FramePublisher,
        name: str | None = None,
        *,
        status_every_s: float = 1.0,
    ) -> None:
        self.daemon = daemon
        self.publisher = publisher
        self.name = check_source_name(name or bus_name(daemon.settings.source.name))
        self.status_every_s = status_every_s
        self.frames = 0
        self._skeleton: Skeleton | None = None
        self._failed = False
        self._status_task: asyncio.Task[None] | None = None

    def start(self) -> None:
        self.daemon.hub.add_listener(self._on_frames)
        self.daemon.bus.add_relay(self._on_event)
        self._status_task = asyncio.create_task(self._publish_status(), name="bus-status")
        logger.info("frame bus: %s published on %s", self.name, self.publisher.endpoint)

    async def stop(self) -> None:
        self.daemon.hub.remove_listener(self._on_frames)
        task, self._status_task = self._status_task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._send(self.publisher.send_event, {"kind": "source_ended", "source": self.name})
        self.publisher.close()

    def _on_frames(self, batch: Sequence[Frame]) -> None:
        source = self.daemon.hub.source
        skeleton = source.skeleton if source is not None else None
        if skeleton is None:
            return
        if skeleton is not self._skeleton:
            self._skeleton = skeleton
            rate = source.rate_hz if source is not None else None
            self._send(self.publisher.send_skeleton, self.name, skeleton, rate_hz=rate)
        for frame in batch:
            if self._send(self.publisher.send_frame, self.name, frame):
                self.frames += 1

    def _on_event(self, message: dict[str, Any]) -> None:
        if message["kind"] in BUS_EVENT_KINDS:
            self._send(self.publisher.send_event, message)

    async def _publish_status(self) -> None:
        while True:
            await asyncio.sleep(self.status_every_s)
            status = self.daemon.hub.status(self.daemon.time_scale)
            self._send(self.publisher.send_status, self.name, status)

    def _send(self, send: Any, *args: Any, **kwargs: Any) -> bool:
        """A bus that fails is logged once; the session never notices."""
        try:
            send(*args, **kwargs)
        except BusError as exc:
            if not self._failed:
                self._failed = True
                logger.error("frame bus: %s (the session goes on)", exc)
            return False
        return True
