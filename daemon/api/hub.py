"""The daemon's source fan-out: one reader of the configured source, any number of listeners.

The daemon keeps its source open from start to stop, so stream health is visible before and
between sessions. One task reads ``source.frames()``; every frame goes to the frame listeners
(the live skeleton events) and to each open :class:`HubSourceView`. A session consumes the
stream through a view, an ordinary :class:`MocapSource`, so the session engine and the recorder
are the same code as on the terminal. When the stream ends or cannot be opened, the hub tells
the views (their ``frames()`` end: a running session aborts) and opens the source again after
``retry_s``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any

from mocapbench.adapters.mocap.source import DatagramTap, MocapSource, StreamHealth
from mocapbench.motion import Frame, Skeleton

logger = logging.getLogger(__name__)

FrameListener = Callable[[Frame], None]
#: a source whose last frame is older than this (wall seconds) is shown as not connected
STALE_AFTER_S = 2.0
#: frames a view holds for a consumer that is behind (10 s at 250 Hz, scaled 4x: ~2.5 s)
VIEW_QUEUE_FRAMES = 10_000


class HubSourceView(MocapSource):
    """The hub's stream as a MocapSource: ``async with`` attaches, leaving detaches.

    Skeleton, nominal rate, health and the datagram tap are those of the hub's source (the
    recorder's tap therefore sees the datagrams of the one reader). Frames the consumer does
    not take fast enough are counted in ``overflow`` and dropped, never blocking the hub.
    """

    def __init__(self, hub: SourceHub, queue_frames: int = VIEW_QUEUE_FRAMES) -> None:
        self._hub = hub
        self._fallback_health = StreamHealth()
        super().__init__()
        # a MocapSource names its kind in a class variable; a view carries its source's name
        object.__setattr__(self, "name", hub.name)
        self._queue: asyncio.Queue[Frame | None] = asyncio.Queue(maxsize=queue_frames)
        self.overflow = 0
        self._attached = False

    # the base class assigns these in __init__; a view reads them from the hub's source
    @property
    def skeleton(self) -> Skeleton | None:
        source = self._hub.source
        return source.skeleton if source is not None else None

    @skeleton.setter
    def skeleton(self, value: Skeleton | None) -> None:
        pass

    @property
    def health(self) -> StreamHealth:
        source = self._hub.source
        return source.health if source is not None else self._fallback_health

    @health.setter
    def health(self, value: StreamHealth) -> None:
        pass

    @property
    def rate_hz(self) -> float | None:
        source = self._hub.source
        return source.rate_hz if source is not None else None

    @rate_hz.setter
    def rate_hz(self, value: float | None) -> None:
        pass

    @property
    def datagram_tap(self) -> DatagramTap | None:
        return self._hub.datagram_tap

    @datagram_tap.setter
    def datagram_tap(self, tap: DatagramTap | None) -> None:
        self._hub.datagram_tap = tap

    def offer(self, frame: Frame | None) -> None:
        """A frame from the hub (None: the stream ended)."""
        try:
            self._queue.put_nowait(frame)
        except asyncio.QueueFull:
            if frame is None:  # the end must arrive: make room for it
                with contextlib.suppress(asyncio.QueueEmpty):
                    self._queue.get_nowait()
                self._queue.put_nowait(None)
            else:
                self.overflow += 1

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

    async def _next_frame(self) -> Frame | None:
        return await self._queue.get()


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

    # -- listeners ----------------------------------------------------------------------------

    def add_listener(self, listener: FrameListener) -> None:
        self._listeners.append(listener)

    def remove_listener(self, listener: FrameListener) -> None:
        with contextlib.suppress(ValueError):
            self._listeners.remove(listener)

    def view(self) -> HubSourceView:
        """A MocapSource over this hub for one consumer (a session)."""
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
        self.source = source
        async with source:
            self.connected = True
            self.connects += 1
            self.error = None
            logger.info("source %s connected", self.name)
            count = 0
            async for frame in source.frames():
                self.last_frame_monotonic = time.monotonic()
                if count % 32 == 0:  # a wall-clock stamp for people; cheap enough this often
                    self.last_frame_at = datetime.now(UTC).isoformat(timespec="milliseconds")
                self.frames += 1
                for view in list(self._views):
                    view.offer(frame)
                for listener in list(self._listeners):
                    try:
                        listener(frame)
                    except Exception:
                        logger.exception("source hub listener %r failed", listener)
                count += 1
                if count % 32 == 0:
                    await asyncio.sleep(0)  # a backlog must not starve the other tasks

    def _end_views(self) -> None:
        for view in list(self._views):
            view.offer(None)

    # -- status -------------------------------------------------------------------------------

    def silent_s(self) -> float | None:
        last = self.last_frame_monotonic
        return None if last is None else time.monotonic() - last

    def is_connected(self) -> bool:
        """The source is open and its last frame is recent (a client that says it reconnected
        but delivers nothing is not connected)."""
        silent = self.silent_s()
        return self.connected and silent is not None and silent <= self.stale_after_s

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
            "skeleton": None
            if skeleton is None
            else {"joints": list(skeleton.names), "parents": list(skeleton.parents)},
            "health": health,
        }
