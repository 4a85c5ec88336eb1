"""The event bus: asyncio fan-out of live events to WebSocket and SSE clients.

Every client has a bounded queue of its own. A client that does not keep up loses events
(counted per client and in total); publishing never waits, so a slow browser can never hold up
the session engine that publishes.

A message is ``{"kind", "session", "at", "data"}``: ``kind`` one of transition, progress, step,
health, quality, stage (the session engine's), skeleton (the live pose, decimated), session
(a session was created, started or finished), ``session`` the session id or None, ``at`` the
wall-clock time (ISO 8601, UTC), ``data`` plain JSON (non-finite numbers as null).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from mocapbench.motion.jsonable import to_jsonable

logger = logging.getLogger(__name__)

KINDS = ("transition", "progress", "step", "health", "quality", "stage", "skeleton", "session")
CLIENT_QUEUE = 256
STORED_KINDS = frozenset({"transition", "stage", "session"})


@dataclass(eq=False)
class Subscription:
    """One client's queue; ``kinds`` empty means every kind."""

    queue: asyncio.Queue[dict[str, Any] | None]
    kinds: frozenset[str] = frozenset()
    dropped: int = 0
    delivered: int = 0
    closed: bool = False

    async def next(self) -> dict[str, Any] | None:
        """The next message, or None when the bus closed."""
        if self.closed and self.queue.empty():
            return None
        message = await self.queue.get()
        if message is None:
            self.closed = True
        return message


@dataclass
class EventBus:
    queue_size: int = CLIENT_QUEUE
    published: int = 0
    dropped: int = 0
    #: counts the events that change what is stored (transitions, stages, sessions)
    revision: int = 0
    _subscriptions: set[Subscription] = field(default_factory=set)
    #: called with every message published (the relay to the HTTP process of ``serve``)
    _relays: list[Callable[[dict[str, Any]], None]] = field(default_factory=list)
    _closed: bool = False

    @property
    def clients(self) -> int:
        return len(self._subscriptions)

    def wants(self, kind: str) -> bool:
        """Whether any client listens to ``kind`` (the skeleton is only built then)."""
        if self._relays:
            return True  # the other side of a relay decides
        return any(not s.kinds or kind in s.kinds for s in self._subscriptions)

    def add_relay(self, relay: Callable[[dict[str, Any]], None]) -> None:
        """``relay(message)`` for every message from now on (it must not block)."""
        self._relays.append(relay)

    def subscribe(self, kinds: Collection[str] = ()) -> Subscription:
        subscription = Subscription(asyncio.Queue(maxsize=self.queue_size), frozenset(kinds))
        if self._closed:
            subscription.queue.put_nowait(None)
        else:
            self._subscriptions.add(subscription)
        return subscription

    def unsubscribe(self, subscription: Subscription) -> None:
        self._subscriptions.discard(subscription)

    def publish(self, kind: str, data: Any, session: int | None = None) -> None:
        if self._closed:
            if kind in STORED_KINDS:
                self.revision += 1
            return
        message = {
            "kind": kind,
            "session": session,
            "at": datetime.now(UTC).isoformat(),
            "data": to_jsonable(data),
        }
        for relay in self._relays:
            relay(message)
        self.deliver(message)

    def deliver(self, message: dict[str, Any]) -> None:
        """Fan out a message already made (by :meth:`publish`, here or in another process)."""
        kind = message["kind"]
        if kind in STORED_KINDS:
            self.revision += 1
        if self._closed:
            return
        self.published += 1
        for subscription in list(self._subscriptions):
            if subscription.kinds and kind not in subscription.kinds:
                continue
            try:
                subscription.queue.put_nowait(message)
                subscription.delivered += 1
            except asyncio.QueueFull:
                subscription.dropped += 1
                self.dropped += 1
                if subscription.dropped == 1:
                    logger.warning("an event client is behind: dropping its events (counted)")

    def close(self) -> None:
        """End every client's stream (shutdown)."""
        self._closed = True
        for subscription in list(self._subscriptions):
            with contextlib.suppress(asyncio.QueueEmpty):
                while subscription.queue.full():
                    subscription.queue.get_nowait()
            subscription.queue.put_nowait(None)
        self._subscriptions.clear()
