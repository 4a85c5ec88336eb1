"""The ZeroMQ frame bus: a publisher of canonical Frames and a MocapSource that subscribes to it.

One PUB-side socket carries every source of a host (``mocapbench adapter`` on the mocap PC, or
the daemon's own fan-out) as multipart messages on four kinds of topic (docs/zeromq.md):

* ``frames.<source>`` — ``[topic, JSON header, position (J,3) <f8, orientation (J,4) <f8,
  valid (J,) u1]``; the header carries a per-source sequence number starting at 0, so a
  subscriber tells a message lost on the bus (a sequence gap) from a frame the mocap system
  skipped (a source frame number gap, which the Frames keep).
* ``skeleton.<source>`` — the joint hierarchy, sent when first given, on change, every
  ``skeleton_every_s`` and whenever a subscriber joins (the socket is an XPUB, which sees
  subscriptions arrive: no PUB/SUB slow-joiner wait for a late subscriber).
* ``status.<source>`` — the publisher's view (stream health of the real source).
* ``events`` — session events, and ``source_ended`` when a publisher's source stops.

Sends never block: at the high-water mark ZeroMQ drops messages for the slow subscriber
only, and the subscriber sees the drop as a sequence gap. Commands never travel over this bus:
PUB/SUB is one-way and lossy by design; control is an HTTP API call.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import enum
import hashlib
import json
import logging
import math
import os
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import zmq
import zmq.asyncio

from mocapbench.adapters.mocap.source import MocapSource, SourceError, StreamHealth
from mocapbench.motion import Frame, MocapbenchError, Skeleton

logger = logging.getLogger(__name__)

SCHEMA_VERSION = 1
FRAMES_PREFIX = "frames."
SKELETON_PREFIX = "skeleton."
STATUS_PREFIX = "status."
EVENTS_TOPIC = b"events"
SOURCE_ENDED = "source_ended"  # the event kind a publisher sends when its source stops
DEFAULT_PORT = 5556
SUBSCRIPTION_CHECK_S = 0.005  # a joining subscriber gets its skeleton within this (plus a frame)
# plain ints: pyzmq's enum flags cost microseconds per message in `|`
_NOBLOCK, _SNDMORE = int(zmq.NOBLOCK), int(zmq.SNDMORE)
_EVENTS, _POLLIN = int(zmq.EVENTS), int(zmq.POLLIN)
_SOURCE_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")
_ARRAYS = (("position", 3, "<f8"), ("orientation", 4, "<f8"), ("valid", None, "|u1"))


class BusError(MocapbenchError):
    """An endpoint that cannot be bound or connected, or a message that cannot be sent."""


class BusDecodeError(ValueError):
    """A bus message that does not follow the format (counted as malformed, skipped)."""


def topic(prefix: str, source: str) -> bytes:
    return f"{prefix}{source}".encode()


def check_source_name(source: str) -> str:
    if not _SOURCE_NAME.fullmatch(source):
        raise BusError(f"source name {source!r}: use 1-64 letters, digits, '-' or '_'")
    return source


def skeleton_document(skeleton: Skeleton) -> dict[str, Any]:
    """The skeleton as JSON-ready lists (floats survive JSON exactly: repr round-trips)."""
    return {
        "names": list(skeleton.names),
        "parents": list(skeleton.parents),
        "offsets": skeleton.offsets.tolist(),
        "end_site_parents": list(skeleton.end_site_parents),
        "end_site_offsets": skeleton.end_site_offsets.tolist(),
    }


def skeleton_id(skeleton: Skeleton) -> str:
    """A content hash: equal skeletons have equal ids across publishers and restarts."""
    text = json.dumps(skeleton_document(skeleton), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def skeleton_from_document(doc: Mapping[str, Any]) -> Skeleton:
    return Skeleton(
        names=tuple(doc["names"]),
        parents=tuple(doc["parents"]),
        offsets=np.asarray(doc["offsets"], dtype=np.float64).reshape(-1, 3),
        end_site_parents=tuple(doc.get("end_site_parents", ())),
        end_site_offsets=np.asarray(doc.get("end_site_offsets", []), dtype=np.float64).reshape(
            -1, 3
        ),
    )


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, dt.datetime | dt.date):
        return value.isoformat()
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, Path):
        return str(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _dumps(document: Mapping[str, Any]) -> bytes:
    try:
        return json.dumps(document, default=_json_default, separators=(",", ":")).encode()
    except (TypeError, ValueError) as exc:
        raise BusError(f"cannot encode a bus message: {exc}") from None


@dataclass
class _SourceState:
    skeleton: Skeleton
    skeleton_id: str
    message: list[bytes]  # the skeleton message, ready to send again
    sent_at: float  # monotonic seconds of the last send
    frame_topic: bytes
    header_tail: bytes  # the constant fields of a frame header, ending the JSON object
    next_sequence: int = 0


def _frame_header_tail(source: str, publisher: str, ident: str, n_joints: int) -> bytes:
    constant = {
        "v": SCHEMA_VERSION,
        "kind": "frame",
        "source": source,
        "publisher": publisher,
        "skeleton": ident,
        "arrays": [
            {"name": "position", "shape": [n_joints, 3], "dtype": "<f8"},
            {"name": "orientation", "shape": [n_joints, 4], "dtype": "<f8"},
            {"name": "valid", "shape": [n_joints], "dtype": "|u1"},
        ],
    }
    return b"," + _dumps(constant)[1:]


def _json_number(value: float) -> bytes:
    # repr is JSON for finite floats (shortest round-trip form); JSON has no NaN or infinity
    return repr(value).encode() if math.isfinite(value) else b"null"


class FramePublisher:
    """Publishes Frames, skeletons, status and events on ``endpoint`` (bound: ``tcp://*:5556``,
    ``tcp://127.0.0.1:*`` for a free port; :attr:`endpoint` is the bound address).

    ``hwm`` is the send high-water mark in messages per subscriber; beyond it the slow
    subscriber loses messages (seen there as sequence gaps) and the publisher never waits.
    """

    def __init__(
        self,
        endpoint: str,
        *,
        hwm: int = 1000,
        context: zmq.asyncio.Context | None = None,
        skeleton_every_s: float = 1.0,
        linger_ms: int = 500,
    ) -> None:
        if hwm < 1:
            raise BusError(f"hwm must be at least 1, got {hwm}")
        # A PUB send never blocks, so a synchronous socket (on the caller's context when one is
        # given, for inproc) sends at once: ``send_*`` from any callback, ``publish_*`` awaited.
        ctx: zmq.Context[zmq.Socket[bytes]] = (
            zmq.Context.shadow(context.underlying) if context else zmq.Context.instance()
        )
        self._socket: zmq.Socket[bytes] = ctx.socket(zmq.XPUB)
        self._socket.setsockopt(zmq.XPUB_VERBOSE, 1)  # every subscription, not only the first
        self._socket.setsockopt(zmq.SNDHWM, hwm)
        self._socket.setsockopt(zmq.LINGER, linger_ms)
        try:
            self._socket.bind(endpoint)
        except zmq.ZMQError as exc:
            self._socket.close(0)
            raise BusError(f"cannot publish on {endpoint}: {exc.strerror}") from None
        last = self._socket.getsockopt(zmq.LAST_ENDPOINT)
        self.endpoint: str = last.decode() if isinstance(last, bytes) else str(last)
        self.hwm = hwm
        self.skeleton_every_s = skeleton_every_s
        self.publisher_id = os.urandom(6).hex()  # tells a restarted publisher's sequence apart
        self.frames_sent: dict[str, int] = {}
        self._sources: dict[str, _SourceState] = {}
        self._subscriptions_due = 0.0  # when to look for new subscribers next (monotonic s)
        self._closed = False

    # -- publishing ------------------------------------------------------------------------

    def send_skeleton(
        self,
        source: str,
        skeleton: Skeleton,
        *,
        rate_hz: float | None = None,
        info: Mapping[str, Any] | None = None,
    ) -> None:
        """Announce (or change) the skeleton of ``source``; its frames need one first."""
        check_source_name(source)
        ident = skeleton_id(skeleton)
        state = self._sources.get(source)
        document = {
            "v": SCHEMA_VERSION,
            "kind": "skeleton",
            "source": source,
            "publisher": self.publisher_id,
            "skeleton": ident,
            "rate_hz": rate_hz,
            "info": dict(info or {}),
            **skeleton_document(skeleton),
        }
        message = [topic(SKELETON_PREFIX, source), _dumps(document)]
        tail = _frame_header_tail(source, self.publisher_id, ident, skeleton.n_joints)
        if state is None:
            state = _SourceState(skeleton, ident, message, 0.0, topic(FRAMES_PREFIX, source), tail)
            self._sources[source] = state
        else:
            if ident != state.skeleton_id:
                logger.info("bus: skeleton of %s is now %s", source, ident)
            state.skeleton, state.skeleton_id, state.message = skeleton, ident, message
            state.header_tail = tail
        self._send_skeleton(state)

    def send_frame(self, source: str, frame: Frame) -> None:
        """One Frame on ``frames.<source>`` with the next sequence number of that source."""
        state = self._sources.get(source)
        if state is None:
            raise BusError(f"publish the skeleton of {source!r} before its frames")
        n_joints = state.skeleton.n_joints
        position = np.ascontiguousarray(frame.position, dtype="<f8")
        orientation = np.ascontiguousarray(frame.orientation, dtype="<f8")
        valid = np.ascontiguousarray(frame.valid, dtype=np.uint8)
        if (
            position.shape != (n_joints, 3)
            or orientation.shape != (n_joints, 4)
            or valid.shape != (n_joints,)
        ):
            raise BusError(
                f"frame {frame.frame_number} of {source!r} does not fit its {n_joints}-joint "
                f"skeleton: position {position.shape}, orientation {orientation.shape}, "
                f"valid {valid.shape}"
            )
        now = time.monotonic()
        if now >= self._subscriptions_due:
            self._serve_new_subscribers()
        if now - state.sent_at >= self.skeleton_every_s:
            self._send_skeleton(state)
        sequence = state.next_sequence
        state.next_sequence += 1
        host_ns = int(frame.host_time_ns)
        now_ns = time.monotonic_ns()
        # age: from the frame's arrival at this host to its publication (null when unknown)
        age = b"%d" % (now_ns - host_ns) if 0 < host_ns <= now_ns else b"null"
        # built by hand rather than json.dumps: the header is half the cost of a frame
        header = b'{"seq":%d,"frame_number":%d,"source_time":%s,"host_time_ns":%d,' % (
            sequence,
            int(frame.frame_number),
            _json_number(float(frame.source_time)),
            host_ns,
        )
        header += b'"publish_time_ns":%d,"age_ns":%s' % (time.time_ns(), age) + state.header_tail
        socket, more = self._socket, _NOBLOCK | _SNDMORE
        try:
            socket.send(state.frame_topic, more)
            socket.send(header, more)
            socket.send(position.tobytes(), more)
            socket.send(orientation.tobytes(), more)
            socket.send(valid.tobytes(), _NOBLOCK)
        except zmq.ZMQError as exc:  # a PUB socket drops at its HWM rather than raise
            raise BusError(f"cannot send on {self.endpoint}: {exc.strerror}") from None
        self.frames_sent[source] = self.frames_sent.get(source, 0) + 1

    def send_status(self, source: str, status: dict[str, Any]) -> None:
        """A status document (e.g. stream health) on ``status.<source>``."""
        check_source_name(source)
        self._serve_new_subscribers()
        state = self._sources.get(source)
        if state is not None and time.monotonic() - state.sent_at >= self.skeleton_every_s:
            self._send_skeleton(state)
        document = {
            "v": SCHEMA_VERSION,
            "kind": "status",
            "source": source,
            "publisher": self.publisher_id,
            "publish_time_ns": time.time_ns(),
            "status": status,
        }
        self._send([topic(STATUS_PREFIX, source), _dumps(document)])

    def send_event(self, event: dict[str, Any]) -> None:
        """An event document (session transitions, ``source_ended``, ...) on ``events``."""
        self._serve_new_subscribers()
        document = {
            "v": SCHEMA_VERSION,
            "kind": "event",
            "publisher": self.publisher_id,
            "publish_time_ns": time.time_ns(),
            "event": event,
        }
        self._send([EVENTS_TOPIC, _dumps(document)])

    # the coroutine forms (a PUB send never waits; these are for callers that await)

    async def publish_skeleton(
        self,
        source: str,
        skeleton: Skeleton,
        *,
        rate_hz: float | None = None,
        info: Mapping[str, Any] | None = None,
    ) -> None:
        self.send_skeleton(source, skeleton, rate_hz=rate_hz, info=info)

    async def publish_frame(self, source: str, frame: Frame) -> None:
        self.send_frame(source, frame)

    async def publish_status(self, source: str, status: dict[str, Any]) -> None:
        self.send_status(source, status)

    async def publish_event(self, event: dict[str, Any]) -> None:
        self.send_event(event)

    def skip_sequence_numbers(self, source: str, count: int) -> None:
        """Test-only: consume ``count`` sequence numbers unsent, as if lost on the bus."""
        self._sources[source].next_sequence += count

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._socket.close()

    # -- internals ---------------------------------------------------------------------------

    def _send(self, parts: list[bytes]) -> None:
        if self._closed:
            raise BusError("the frame publisher is closed")
        try:
            self._socket.send_multipart(parts, flags=zmq.NOBLOCK)
        except zmq.Again:  # XPUB drops at the HWM without this; kept for other socket options
            pass
        except zmq.ZMQError as exc:
            raise BusError(f"cannot send on {self.endpoint}: {exc.strerror}") from None

    def _send_skeleton(self, state: _SourceState) -> None:
        self._send(state.message)
        state.sent_at = time.monotonic()

    def _serve_new_subscribers(self) -> None:
        """Send the skeletons a subscriber that just joined asked for (XPUB sees ``\\x01topic``)."""
        self._subscriptions_due = time.monotonic() + SUBSCRIPTION_CHECK_S
        if self._closed or not int(self._socket.getsockopt(_EVENTS)) & _POLLIN:
            return
        prefixes: list[bytes] = []
        while True:
            try:
                message = self._socket.recv(zmq.NOBLOCK)
            except zmq.Again:
                break
            if message[:1] == b"\x01":
                prefixes.append(message[1:])
        for prefix in prefixes:
            for state in self._sources.values():
                if state.message[0].startswith(prefix):
                    self._send_skeleton(state)


# -- subscribing -----------------------------------------------------------------------------


class _BusHealth(StreamHealth):
    """Stream health counted on the publisher's sequence numbers (gaps = lost on the bus)."""

    def restart(self) -> None:
        """A new publisher: its sequence starts again at 0."""
        self._last_frame = None


def _decode_frame(
    parts: list[bytes], recv_ns: int
) -> tuple[dict[str, Any], Frame]:  # raises BusDecodeError
    if len(parts) != 5:
        raise BusDecodeError(f"a frame message has 5 parts, got {len(parts)}")
    try:
        header = json.loads(parts[1])
        arrays = []
        specs = zip(header["arrays"], parts[2:], _ARRAYS, strict=True)
        for spec, raw, (name, width, dtype) in specs:
            if spec["name"] != name or spec["dtype"] != dtype:
                raise BusDecodeError(f"array {spec['name']!r}: expected {name} {dtype}")
            shape = tuple(int(n) for n in spec["shape"])
            if width is not None and (len(shape) != 2 or shape[1] != width):
                raise BusDecodeError(f"{name} has shape {shape}")
            arrays.append(np.frombuffer(raw, dtype=dtype).reshape(shape).copy())
        position, orientation, valid = arrays
        if not (len(position) == len(orientation) == len(valid)):
            raise BusDecodeError("arrays disagree on the number of joints")
        frame = Frame(
            frame_number=int(header["frame_number"]),
            source_time=float(header["source_time"]),
            host_time_ns=recv_ns,
            position=position.astype(np.float64, copy=False),
            orientation=orientation.astype(np.float64, copy=False),
            valid=valid.astype(bool),
        )
        int(header["seq"])
    except BusDecodeError:
        raise
    except (ValueError, KeyError, TypeError, IndexError) as exc:
        raise BusDecodeError(f"bad frame message: {exc!r}") from None
    return header, frame


class ZmqSource(MocapSource):
    """Frames of one source from a :class:`FramePublisher` (``mocapbench adapter`` elsewhere).

    ``endpoint`` is the publisher (``tcp://HOST:PORT``); ``source`` the name it publishes
    under (None: the first source whose skeleton arrives). Connecting waits up to
    ``connect_timeout_s`` for the skeleton. Sequence gaps count as dropped frames in
    ``health`` (source frame numbers stay in the Frames); ``silence_s`` (wall seconds)
    without a frame raises SourceError; a ``source_ended`` event ends the stream.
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

    async def _next_frame(self) -> Frame | None:
        if self._ended or self._socket is None:
            return None
        assert self.source is not None
        frames_topic = topic(FRAMES_PREFIX, self.source)
        while True:
            parts = await self._receive(self._last_frame_at + self.silence_s)
            if parts is None:
                raise SourceError(
                    f"publisher {self.endpoint} went silent: no frame of {self.source!r} for "
                    f"{self.silence_s:g} s"
                )
            kind = parts[0]
            if kind == frames_topic:
                frame = self._on_frame(parts)
                if frame is not None:
                    return frame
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
            skeleton = skeleton_from_document(document)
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
            header, frame = _decode_frame(parts, recv_ns)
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


def source_from_url(url: str, **options: Any) -> MocapSource:
    """A MocapSource from a URL source spec (``zmq://HOST:PORT[/SOURCE]``)."""
    scheme = urlsplit(url).scheme
    if scheme == "zmq":
        return ZmqSource.from_url(url, **options)
    raise SourceError(f"{url!r}: no source for the URL scheme {scheme!r} (known: zmq)")


__all__ = [
    "DEFAULT_PORT",
    "EVENTS_TOPIC",
    "SCHEMA_VERSION",
    "SOURCE_ENDED",
    "BusError",
    "FramePublisher",
    "ZmqSource",
    "parse_zmq_url",
    "skeleton_id",
    "source_from_url",
]
