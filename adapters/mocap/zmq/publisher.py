"""The bus's publishing side: one XPUB socket for every source of a host (docs/zeromq.md)."""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import zmq
import zmq.asyncio

from mocapbench.motion import Frame, Skeleton

from .codec import (
    EVENTS_TOPIC,
    FRAMES_PREFIX,
    SCHEMA_VERSION,
    SKELETON_PREFIX,
    STATUS_PREFIX,
    BusError,
    check_source_name,
    encode_document,
    frame_header_tail,
    json_number,
    skeleton_id,
    topic,
)

logger = logging.getLogger(__name__)

SUBSCRIPTION_CHECK_S = 0.005  # a joining subscriber gets its skeleton within this (plus a frame)
# plain ints: pyzmq's enum flags cost microseconds per message in `|`
_NOBLOCK, _SNDMORE = int(zmq.NOBLOCK), int(zmq.SNDMORE)
_EVENTS, _POLLIN = int(zmq.EVENTS), int(zmq.POLLIN)


@dataclass
class _SourceState:
    skeleton: Skeleton
    skeleton_id: str
    message: list[bytes]  # the skeleton message, ready to send again
    sent_at: float  # monotonic seconds of the last send
    frame_topic: bytes
    header_tail: bytes  # the constant fields of a frame header, ending the JSON object
    next_sequence: int = 0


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
            **skeleton.to_dict(),
        }
        message = [topic(SKELETON_PREFIX, source), encode_document(document)]
        tail = frame_header_tail(source, self.publisher_id, ident, skeleton.n_joints)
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
            json_number(float(frame.source_time)),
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
        self._send([topic(STATUS_PREFIX, source), encode_document(document)])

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
        self._send([EVENTS_TOPIC, encode_document(document)])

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
