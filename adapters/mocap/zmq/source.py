"""The bus's subscribing side: a MocapSource of one source published on the bus."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Mapping
from typing import Any
from urllib.parse import urlsplit

import zmq
import zmq.asyncio

from mocapbench.adapters.mocap.source import MocapSource, SourceError, StreamHealth
from mocapbench.motion import Frame, MocapbenchError, Skeleton

from .codec import (
    DEFAULT_PORT,
    EVENTS_TOPIC,
    FRAMES_PREFIX,
    SCHEMA_VERSION,
    SKELETON_PREFIX,
    SOURCE_ENDED,
    STATUS_PREFIX,
    BusDecodeError,
    check_source_name,
    decode_frame_message,
    topic,
)

logger = logging.getLogger(__name__)


class _BusHealth(StreamHealth):
    """Stream health counted on the publisher's sequence numbers (gaps = lost on the bus)."""

    def restart(self) -> None:
        """A new publisher: its sequence starts again at 0."""
        self._last_frame = None


class ZmqSource(MocapSource):
    """Frames of one source from a :class:`FramePublisher` (``mocapbench adapter`` elsewhere).

    ``endpoint`` is the publisher (``tcp://HOST:PORT``); ``source`` the name it publishes
    under (None: the first source whose skeleton arrives). Connecting waits up to
    ``connect_timeout_s`` for the skeleton. Sequence gaps count as dropped frames in
    ``health`` (source frame numbers stay in the Frames); ``silence_s`` (wall seconds)
    without a frame raises SourceError once frames flow (the first frame may take up to
    ``connect_timeout_s`` after the skeleton: a publisher often starts before its vendor
    server streams); a ``source_ended`` event ends the stream.
    ``remote_status`` is the publisher's latest status (the real source's health).
    """

    name = "zmq"
    rate_hz: float | None = None

    def __init__(
        self,
        endpoint: str = f"tcp://127.0.0.1:{DEFAULT_PORT}",
        source: str | None = None,
        *,
        silence_s: float = 2.0,
        connect_timeout_s: float = 5.0,
        hwm: int = 1000,
        context: zmq.asyncio.Context | None = None,
    ) -> None:
        super().__init__()
        if silence_s <= 0 or connect_timeout_s <= 0:
            raise SourceError("silence_s and connect_timeout_s must be positive")
        if hwm < 1:
            raise SourceError(f"hwm must be at least 1, got {hwm}")
        self.endpoint = endpoint
        self.source = None if source is None else check_source_name(source)
        self.silence_s = silence_s
        self.connect_timeout_s = connect_timeout_s
        self.hwm = hwm
        self.health: _BusHealth = _BusHealth()
        self.skeleton_id: str | None = None
        self.skeleton_info: dict[str, Any] = {}
        self.skeleton_changes = 0
        self.publisher_id: str | None = None
        self.publisher_restarts = 0
        self.last_sequence: int | None = None
        self.awaiting_skeleton = 0  # frames received under a skeleton id not yet described
        self.remote_status: dict[str, Any] | None = None
        self._context = context
        self._socket: zmq.asyncio.Socket | None = None
        self._last_frame_at = 0.0
        self._frames_flowing = False
        self._warned_malformed = False
        self._ended = False

    @classmethod
    def from_url(cls, url: str, **options: Any) -> ZmqSource:
        """``zmq://HOST:PORT`` or ``zmq://HOST:PORT/<source>``."""
        endpoint, source = parse_zmq_url(url)
        if source is not None:
            options.setdefault("source", source)
        return cls(endpoint, **options)

    # -- MocapSource -------------------------------------------------------------------------

    async def _connect(self) -> None:
        ctx = self._context or zmq.asyncio.Context.instance()
        sock = ctx.socket(zmq.SUB)
        sock.setsockopt(zmq.RCVHWM, self.hwm)
        sock.setsockopt(zmq.LINGER, 0)
        try:
            sock.connect(self.endpoint)
        except zmq.ZMQError as exc:
            sock.close(0)
            raise SourceError(f"cannot subscribe to {self.endpoint}: {exc.strerror}") from None
        self._socket = sock
        if self.source is None:
            sock.setsockopt(zmq.SUBSCRIBE, SKELETON_PREFIX.encode())
        else:
            self._subscribe(self.source)
        deadline = time.monotonic() + self.connect_timeout_s
        while self.skeleton is None:
            parts = await self._receive(deadline)
            if parts is None:
                await self._close()
                which = "any source" if self.source is None else f"source {self.source!r}"
                raise SourceError(
                    f"no skeleton for {which} from {self.endpoint} within "
                    f"{self.connect_timeout_s:g} s (is `mocapbench adapter` publishing there?)"
                )
            if parts[0].startswith(SKELETON_PREFIX.encode()):
                self._on_skeleton(parts)
            elif parts[0].startswith(STATUS_PREFIX.encode()):
                self._on_status(parts)
            # frames before the skeleton cannot be read: they are not counted
        self._last_frame_at = time.monotonic()
        logger.info("bus: receiving %s from %s", self.source, self.endpoint)

    async def _close(self) -> None:
        if self._socket is not None:
            self._socket.close(0)
            self._socket = None

    async def _next_batch(self) -> list[Frame] | None:
        """One frame per message of the bus (each is its own ZeroMQ message)."""
        if self._ended or self._socket is None:
            return None
        assert self.source is not None
        frames_topic = topic(FRAMES_PREFIX, self.source)
        while True:
            wait_s = self.silence_s if self._frames_flowing else self.connect_timeout_s
            parts = await self._receive(self._last_frame_at + wait_s)
            if parts is None:
                if not self._frames_flowing:
                    raise SourceError(
                        f"publisher {self.endpoint} sent the skeleton of {self.source!r} but no "
                        f"frame within {wait_s:g} s (is its vendor server streaming?)"
                    )
                raise SourceError(
                    f"publisher {self.endpoint} went silent: no frame of {self.source!r} for "
                    f"{self.silence_s:g} s"
                )
            kind = parts[0]
            if kind == frames_topic:
                frame = self._on_frame(parts)
                if frame is not None:
                    return [frame]
            elif kind == topic(SKELETON_PREFIX, self.source):
                self._on_skeleton(parts)
            elif kind == topic(STATUS_PREFIX, self.source):
                self._on_status(parts)
            elif kind == EVENTS_TOPIC and self._on_event(parts):
                self._ended = True
                return None
            # anything else: another source whose name shares our prefix

    # -- message handling --------------------------------------------------------------------

    def _subscribe(self, source: str) -> None:
        assert self._socket is not None
        for prefix in (SKELETON_PREFIX, FRAMES_PREFIX, STATUS_PREFIX):
            self._socket.setsockopt(zmq.SUBSCRIBE, topic(prefix, source))
        self._socket.setsockopt(zmq.SUBSCRIBE, EVENTS_TOPIC)

    async def _receive(self, deadline: float) -> list[bytes] | None:
        """The next message, or None once ``deadline`` (monotonic seconds) passed."""
        assert self._socket is not None
        # a message already waiting is taken even past the deadline (a consumer that paused)
        remaining_ms = max(0, int((deadline - time.monotonic()) * 1000))
        if not await self._socket.poll(remaining_ms):
            return None
        return list(await self._socket.recv_multipart())

    def _malformed(self, reason: str) -> None:
        self.health.observe_malformed()
        if not self._warned_malformed:
            logger.warning("bus: malformed message from %s skipped (%s)", self.endpoint, reason)
            self._warned_malformed = True

    def _document(self, parts: list[bytes], kind: str) -> dict[str, Any] | None:
        try:
            document = json.loads(parts[1])
            if not isinstance(document, dict) or document.get("kind") != kind:
                raise ValueError(f"not a {kind} message")
        except (IndexError, ValueError) as exc:
            self._malformed(str(exc))
            return None
        if document.get("v") != SCHEMA_VERSION:
            self._malformed(f"schema version {document.get('v')!r}, expected {SCHEMA_VERSION}")
            return None
        return document

    def _on_skeleton(self, parts: list[bytes]) -> None:
        document = self._document(parts, "skeleton")
        if document is None:
            return
        source = str(document.get("source"))
        if self.source is None:  # lock on to the first source heard
            self.source = check_source_name(source)
            assert self._socket is not None
            self._socket.setsockopt(zmq.UNSUBSCRIBE, SKELETON_PREFIX.encode())
            self._subscribe(self.source)
        elif source != self.source:
            return
        ident = document.get("skeleton")
        if ident == self.skeleton_id:
            return
        try:
            skeleton = Skeleton.from_dict(document)
        except (KeyError, ValueError, TypeError, MocapbenchError) as exc:
            self._malformed(f"skeleton: {exc}")
            return
        if self.skeleton is not None:
            self.skeleton_changes += 1
            logger.warning("bus: the skeleton of %s changed to %s", self.source, ident)
        self.skeleton, self.skeleton_id = skeleton, str(ident)
        rate = document.get("rate_hz")
        self.rate_hz = float(rate) if isinstance(rate, int | float) else None
        self.skeleton_info = dict(document.get("info") or {})

    def _on_status(self, parts: list[bytes]) -> None:
        document = self._document(parts, "status")
        if document is not None and isinstance(document.get("status"), dict):
            self.remote_status = document["status"]

    def _on_event(self, parts: list[bytes]) -> bool:
        """True when the event ends our stream (our publisher's source stopped)."""
        document = self._document(parts, "event")
        if document is None:
            return False
        event = document.get("event") or {}
        return (
            isinstance(event, dict)
            and event.get("kind") == SOURCE_ENDED
            and event.get("source") == self.source
            and document.get("publisher") == self.publisher_id
        )

    def _on_frame(self, parts: list[bytes]) -> Frame | None:
        recv_ns = time.monotonic_ns()
        try:
            header, frame = decode_frame_message(parts, recv_ns)
        except BusDecodeError as exc:
            self._malformed(str(exc))
            return None
        if header.get("v") != SCHEMA_VERSION:
            self._malformed(f"schema version {header.get('v')!r}, expected {SCHEMA_VERSION}")
            return None
        if header.get("skeleton") != self.skeleton_id:
            self.awaiting_skeleton += 1
            return None
        assert self.skeleton is not None
        if len(frame.valid) != self.skeleton.n_joints:
            self._malformed(f"{len(frame.valid)} joints, the skeleton has {self.skeleton.n_joints}")
            return None
        publisher = header.get("publisher")
        if publisher != self.publisher_id:
            if self.publisher_id is not None:
                self.publisher_restarts += 1
                self.health.restart()
                logger.warning("bus: %s is published by a new publisher now", self.source)
            self.publisher_id = str(publisher)
        sequence = int(header["seq"])
        latency = _transit_latency_s(header)
        if not self.health.observe_frame(sequence, recv_ns, latency):
            return None
        self.last_sequence = sequence
        self._last_frame_at = time.monotonic()
        self._frames_flowing = True
        return frame


def _transit_latency_s(header: Mapping[str, Any]) -> float | None:
    """Publisher arrival -> here: the age at publication plus the wall-clock transit (exact
    on one host; across hosts only as good as their clock synchronisation)."""
    sent = header.get("publish_time_ns")
    if not isinstance(sent, int):
        return None
    transit_ns = time.time_ns() - sent
    if transit_ns < 0:
        return None
    age = header.get("age_ns")
    return (transit_ns + (age if isinstance(age, int) else 0)) * 1e-9


def parse_zmq_url(url: str) -> tuple[str, str | None]:
    """``zmq://HOST:PORT[/<source>]`` as (``tcp://HOST:PORT``, source or None)."""
    parts = urlsplit(url)
    if parts.scheme != "zmq":
        raise SourceError(f"{url!r}: expected zmq://HOST:PORT[/SOURCE]")
    try:
        port = parts.port
    except ValueError:
        raise SourceError(f"{url!r}: the port is not a number from 0 to 65535") from None
    if not parts.hostname or port is None:
        raise SourceError(f"{url!r}: expected zmq://HOST:PORT[/SOURCE]")
    source = parts.path.strip("/") or None
    if source is not None:
        check_source_name(source)
    host = f"[{parts.hostname}]" if ":" in parts.hostname else parts.hostname
    return f"tcp://{host}:{port}", source
