"""uvicorn as ``mocapbench serve`` runs it, with the connection limits uvicorn lacks.

uvicorn offers an idle timeout between requests (``timeout_keep_alive``), a bound on a request
head's size (``h11_max_incomplete_event_size``) and ``limit_concurrency`` (a 503 for every
request beyond N connections, half-open ones included, so it would hand a slow-loris client
the whole server). It has no timeout for a request head that trickles in: a connection that
sends nothing, or one byte every few seconds, is held for ever (any byte also cancels the
keep-alive timer). :class:`GuardedH11Protocol` adds that timeout, and a cap on connections
waiting for a request: past it, the one waiting longest is closed, so a flood of half-open
sockets cannot keep a real client out even before their timeouts run out.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from ..settings import ApiSettings

logger = logging.getLogger(__name__)

TIMEOUT_RESPONSE = (
    b"HTTP/1.1 408 Request Timeout\r\ncontent-type: text/plain; charset=utf-8\r\n"
    b"content-length: 25\r\nconnection: close\r\n\r\nrequest head not complete"
)


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a request-head timeout and a cap on waiting connections
    (set on a subclass by :func:`guarded_protocol`)."""

    header_timeout_s: float = 10.0
    max_waiting: int = 256

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.waiting_since: float | None = time.monotonic()
        self.head_timer: asyncio.TimerHandle | None = None
        super().connection_made(transport)  # type: ignore[arg-type]
        self._close_the_longest_waiting()
        self._arm_head_timer()

    def data_received(self, data: bytes) -> None:
        if self.head_timer is None and self.conn.their_state is h11.IDLE:
            self._arm_head_timer()  # the first bytes of a next request on a kept-alive connection
        super().data_received(data)
        if self.conn.their_state is not h11.IDLE:  # the head is complete
            self.waiting_since = None
            self._disarm_head_timer()

    def on_response_complete(self) -> None:
        self.waiting_since = time.monotonic()
        super().on_response_complete()
        if self.conn.their_state is not h11.IDLE:  # a pipelined request is under way
            self.waiting_since = None

    def connection_lost(self, exc: Exception | None) -> None:
        self.waiting_since = None
        self._disarm_head_timer()
        super().connection_lost(exc)

    def _arm_head_timer(self) -> None:
        self._disarm_head_timer()
        self.head_timer = self.loop.call_later(self.header_timeout_s, self._head_timed_out)

    def _disarm_head_timer(self) -> None:
        if self.head_timer is not None:
            self.head_timer.cancel()
            self.head_timer = None

    def _head_timed_out(self) -> None:
        self.head_timer = None
        if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
            self._close(b"no complete request head in %g s" % self.header_timeout_s)

    def _close(self, why: bytes) -> None:
        logger.info("closing the connection of %s: %s", self.client, why.decode())
        self.transport.write(TIMEOUT_RESPONSE)
        self.transport.close()

    def _close_the_longest_waiting(self) -> None:
        waiting = [
            c
            for c in self.connections
            if isinstance(c, GuardedH11Protocol) and c.waiting_since is not None and c is not self
        ]
        if len(waiting) < self.max_waiting:
            return
        longest = min(waiting, key=lambda c: c.waiting_since or 0.0)
        longest.waiting_since = None
        longest._disarm_head_timer()
        if not longest.transport.is_closing():
            longest._close(b"too many connections waiting for a request")


def guarded_protocol(api: ApiSettings) -> type[GuardedH11Protocol]:
    """The protocol class with this station's limits."""
    return type(
        "StationH11Protocol",
        (GuardedH11Protocol,),
        {"header_timeout_s": api.header_timeout_s, "max_waiting": api.max_waiting_connections},
    )


def uvicorn_config(app: Any, api: ApiSettings, **options: Any) -> uvicorn.Config:
    """uvicorn's configuration for the API: our protocol and limits, then ``options``."""
    return uvicorn.Config(
        app,
        http=guarded_protocol(api),
        timeout_keep_alive=api.keep_alive_s,
        h11_max_incomplete_event_size=api.max_header_bytes,
        ws="websockets",
        lifespan="on",
        **options,
    )
