"""The daemon's source fan-out: one reader of the configured source, any number of listeners.

The daemon keeps its source open from start to stop, so stream health is visible before and
between sessions. One task reads ``source.frames()``; every frame goes to the frame listeners
(the live skeleton events) and to each open :class:`HubSourceView`. A session consumes the
stream through a view, a :class:`~mocapbench.adapters.mocap.source.FrameStream` like any
vendor client, so the session engine and the recorder are the same code as on the terminal.
When the stream ends or cannot be opened, the hub tells the views (their ``frames()`` end: a
running session aborts) and opens the source again after ``retry_s``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from typing import Any

from mocapbench.adapters.mocap.source import (
    Batch,
    DatagramTap,
    FrameQueue,
    MocapSource,
    StreamHealth,
    StreamTemplate,
    TakeControl,
)
from mocapbench.motion import Frame, Skeleton
from mocapbench.protocol.sanity import check_coordinates

logger = logging.getLogger(__name__)

#: called with each batch of frames the source delivered (never empty)
FrameListener = Callable[[Sequence[Frame]], None]
#: a source whose last frame is older than this (wall seconds) is shown as not connected
STALE_AFTER_S = 2.0
#: frames a view holds for a consumer that is behind (10 s at 250 Hz, scaled 4x: ~2.5 s)
VIEW_QUEUE_FRAMES = 10_000
#: the newest frames the coordinate checks look at (2 s at 250 Hz), judged at most this often
COORDINATE_FRAMES = 500
COORDINATE_EVERY_S = 2.0
#: of those, about this many, evenly spread, are judged (enough for means and percentiles)
COORDINATE_JUDGED_FRAMES = 125


class HubSourceView(StreamTemplate):
    """The hub's stream as a :class:`FrameStream`: ``async with`` attaches, leaving detaches.

    Name, skeleton, nominal rate, health and the datagram tap are those of the hub's source
    (the recorder's tap therefore sees the datagrams of the one reader). Frames the consumer
    does not take fast enough are counted in ``overflow`` and dropped, never blocking the hub.
    """

    on_note: Callable[[str], None] | None = None

    def __init__(self, hub: SourceHub, queue_frames: int = VIEW_QUEUE_FRAMES) -> None:
        self._hub = hub
        self._fallback_health = StreamHealth()
        # the view's own queue: what this consumer could not take is counted here, not in
        # the stream's health (the stream delivered it)
        self._delivery = FrameQueue(StreamHealth(), queue_frames)
        self._attached = False

    @property
    def name(self) -> str:
        return self._hub.name

    @property
    def overflow(self) -> int:
        """Frames dropped because this view's consumer fell behind."""
        return self._delivery.overflows

    @property
    def skeleton(self) -> Skeleton | None:
        source = self._hub.source
        return source.skeleton if source is not None else None

    @property
    def health(self) -> StreamHealth:
        source = self._hub.source
        return source.health if source is not None else self._fallback_health

    @property
    def rate_hz(self) -> float | None:
        source = self._hub.source
        return source.rate_hz if source is not None else None

    @property
    def take_control(self) -> TakeControl | None:
        source = self._hub.source
        return source.take_control if source is not None else None

    @property
    def no_take_control(self) -> str:
        source = self._hub.source
        return source.no_take_control if source is not None else "the source is not open"

    @property
    def datagram_tap(self) -> DatagramTap | None:
        return self._hub.datagram_tap

    @datagram_tap.setter
    def datagram_tap(self, tap: DatagramTap | None) -> None:
        self._hub.datagram_tap = tap

    def offer(self, batch: Sequence[Frame]) -> None:
        """A batch from the hub."""
        self._delivery.put_batch_in_order(batch)

    def end(self) -> None:
        """The hub's stream ended: what was offered is still delivered, then the end."""
        self._delivery.end()

    async def _next_batch(self) -> Batch | None:
        return await self._delivery.get_batch()

    async def _connect(self) -> None:
        self._attached = True
        self._hub.attach(self)

    async def _close(self) -> None:
        self._attached = False
        self._hub.detach(self)
        if self.overflow:
            logger.warning(
                "%s view: %d frame(s) dropped (consumer behind)", self.name, self.overflow
            )


class SourceHub:
    """One reader of the configured source (``opener()`` makes a new, unconnected source)."""

    def __init__(
        self,
        name: str,
        opener: Callable[[], MocapSource],
        *,
        retry_s: float = 2.0,
        stale_after_s: float = STALE_AFTER_S,
    ) -> None:
        self.name = name
        self._opener = opener
        self.retry_s = retry_s
        self.source: MocapSource | None = None
        self.connected = False
        self.error: str | None = None
        self.frames = 0
        self.connects = 0
        self.last_frame_monotonic: float | None = None
        #: wall-clock time (ISO 8601, UTC) of the last frame, for the operator
        self.last_frame_at: str | None = None
        self.stale_after_s = stale_after_s
        self._views: set[HubSourceView] = set()
        self._listeners: list[FrameListener] = []
        self._tap: DatagramTap | None = None
        self._task: asyncio.Task[None] | None = None
        self._stopping = False
        self._recent: deque[Frame] = deque(maxlen=COORDINATE_FRAMES)
        self._coordinates: list[dict[str, Any]] | None = None
        self._coordinates_at = -COORDINATE_EVERY_S
        self._judging = False

    # -- listeners ----------------------------------------------------------------------------

    def add_listener(self, listener: FrameListener) -> None:
        self._listeners.append(listener)

    def remove_listener(self, listener: FrameListener) -> None:
        with contextlib.suppress(ValueError):
            self._listeners.remove(listener)

    def view(self) -> HubSourceView:
        """A FrameStream over this hub for one consumer (a session)."""
        return HubSourceView(self)

    def attach(self, view: HubSourceView) -> None:
        self._views.add(view)

    def detach(self, view: HubSourceView) -> None:
        self._views.discard(view)

    @property
    def datagram_tap(self) -> DatagramTap | None:
        return self._tap

    @datagram_tap.setter
    def datagram_tap(self, tap: DatagramTap | None) -> None:
        self._tap = tap
        if self.source is not None:
            self.source.datagram_tap = tap

    def _forward_note(self, text: str) -> None:
        """What the source noted (it reconnected, the server answers another version) goes
        to each attached view's consumer, so a session under `serve` journals it too."""
        for view in list(self._views):
            hook = view.on_note
            if hook is None:
                continue
            try:
                hook(text)
            except Exception:
                logger.exception("source %s: note listener failed", self.name)

    # -- running ------------------------------------------------------------------------------

    def start(self) -> None:
        if self._task is None:
            self._stopping = False
            self._task = asyncio.create_task(self._run(), name=f"source-hub-{self.name}")

    async def stop(self) -> None:
        self._stopping = True
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._end_views()

    async def _run(self) -> None:
        while not self._stopping:
            try:
                await self._read_once()
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                self.error = f"{type(exc).__name__}: {exc}" if not str(exc) else str(exc)
                logger.warning(
                    "source %s: %s; opening it again in %g s", self.name, exc, self.retry_s
                )
            else:
                self.error = "stream ended"
                logger.warning("source %s: stream ended; opening it again", self.name)
            finally:
                self.connected = False
                self._end_views()
            await asyncio.sleep(self.retry_s)

    async def _read_once(self) -> None:
        source = self._opener()
        source.datagram_tap = self._tap
        source.on_note = self._forward_note
        self.source = source
        self._recent.clear()
        self._coordinates = None
        self._coordinates_at = -COORDINATE_EVERY_S
        async with source:
            self.connected = True
            self.connects += 1
            self.error = None
            logger.info("source %s connected", self.name)
            async for batch in source.frame_batches():
                self.last_frame_monotonic = time.monotonic()
                self.last_frame_at = datetime.now(UTC).isoformat(timespec="milliseconds")
                self.frames += len(batch)
                self._recent.extend(batch)
                for view in list(self._views):
                    view.offer(batch)
                for listener in list(self._listeners):
                    try:
                        listener(batch)
                    except Exception:
                        logger.exception("source hub listener %r failed", listener)
                await asyncio.sleep(0)  # a backlog of batches must not starve the other tasks

    def _end_views(self) -> None:
        for view in list(self._views):
            view.end()

    # -- status -------------------------------------------------------------------------------

    def silent_s(self) -> float | None:
        last = self.last_frame_monotonic
        return None if last is None else time.monotonic() - last

    def is_connected(self) -> bool:
        """The source is open and its last frame is recent (a client that says it reconnected
        but delivers nothing is not connected)."""
        silent = self.silent_s()
        return self.connected and silent is not None and silent <= self.stale_after_s

    def coordinates(self) -> list[dict[str, Any]] | None:
        """The coordinate and anatomy checks of the newest frames (protocol/sanity.py), for
        the pre-flight list; None until a skeleton and enough frames have come. They are
        judged in a worker thread (a few hundred ms on a loaded PC: the belt's heartbeat
        shares this loop), so a call returns the last verdict and starts the next when due."""
        source = self.source
        skeleton = source.skeleton if source is not None else None
        now = time.monotonic()
        due = now - self._coordinates_at >= COORDINATE_EVERY_S
        if skeleton is None or len(self._recent) < 2 or not due or self._judging:
            return self._coordinates
        self._coordinates_at = now
        frames = list(self._recent)[:: max(1, len(self._recent) // COORDINATE_JUDGED_FRAMES)]

        def judge() -> list[dict[str, Any]]:
            return [item.as_dict() for item in check_coordinates(skeleton, frames)]

        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # no loop: judge here
            self._coordinates = judge()
            return self._coordinates
        self._judging = True
        future = loop.run_in_executor(None, judge)

        def done(result: asyncio.Future[list[dict[str, Any]]]) -> None:
            self._judging = False
            if not result.cancelled() and result.exception() is None:
                self._coordinates = result.result()
            elif not result.cancelled():
                logger.error("coordinate checks failed: %s", result.exception())

        future.add_done_callback(done)
        return self._coordinates

    def status(self, time_scale: float = 1.0) -> dict[str, Any]:
        """What GET /sources shows: connection, last frame, skeleton, stream health."""
        source = self.source
        skeleton = source.skeleton if source is not None else None
        health: dict[str, Any] | None = None
        if source is not None:
            snap = source.health.snapshot()
            health = snap.as_dict()
            health["rate_hz"] = snap.session_rate_hz(time_scale)
            health["nominal_rate_hz"] = source.rate_hz
            health["silent_s"] = self.silent_s()
        return {
            "name": self.name,
            "connected": self.is_connected(),
            "open": self.connected,
            "last_frame_at": self.last_frame_at,
            "error": self.error,
            "sender": getattr(source, "last_sender", None),
            "skeleton": None
            if skeleton is None
            else {"joints": list(skeleton.names), "parents": list(skeleton.parents)},
            "health": health,
            "coordinates": self.coordinates(),
        }
