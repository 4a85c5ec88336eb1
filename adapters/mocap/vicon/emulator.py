"""Emulated Vicon DataStream server (Nexus / Tracker / Shōgun-like) on TCP, from any stream
of Frames (the synthetic walker, a recorded take, ...).

Conversation, as the SDK's client expects it (ViconCGStreamClient.cpp): on accept the server
sends a packet with ObjectEnums (what it can send); the client answers with the ObjectEnums it
wants, then RequestFrame(streaming=True) for server push, or RequestFrame(False) /
RequestNextFrame(n) for each frame it pulls. Every frame packet starts with Contents; static
objects (StreamInfo, SubjectInfo, SubjectTopology) go in the first packet a client gets and
are then listed as unchanged. KeepAlive and Ping are accepted and otherwise ignored.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from mocapbench.adapters.mocap.pacing import check_time_scale, wall_period_ns
from mocapbench.motion import Frame, Skeleton

from .codec import (
    HEADER,
    Contents,
    FrameInfo,
    FrameRateInfo,
    LatencyInfo,
    ObjectEnums,
    ObjectType,
    RequestFrame,
    RequestNextFrame,
    StreamInfo,
    Timecode,
    ViconDecodeError,
    decode_body,
    encode_object,
    pack_objects,
    packet_length,
    wire_frame_id,
)
from .frames import frame_to_labeled_markers, frame_to_segments, subject_objects

logger = logging.getLogger(__name__)

DEFAULT_PORT = 801
STATIC_TYPES = (ObjectType.STREAM_INFO, ObjectType.SUBJECT_INFO, ObjectType.SUBJECT_TOPOLOGY)
DYNAMIC_TYPES = (
    ObjectType.FRAME_INFO,
    ObjectType.TIMECODE,
    ObjectType.LATENCY_INFO,
    ObjectType.FRAME_RATE_INFO,
    ObjectType.GLOBAL_SEGMENTS,
    ObjectType.LOCAL_SEGMENTS,
    ObjectType.LABELED_RECONS,
)
SERVED_TYPES = frozenset((*STATIC_TYPES, *DYNAMIC_TYPES, ObjectType.CONTENTS))
MAX_CLIENT_BUFFER = 8 * 1024 * 1024  # a push client this far behind loses frames, not the server


def timecode_at(seconds: float, rate_hz: float, fps: int = 25) -> Timecode:
    """PAL timecode (25 fps) of stream time ``seconds``, subframes at the capture rate."""
    per_frame = max(1, round(rate_hz / fps))
    total = seconds * fps
    whole = math.floor(total + 1e-9)
    secs, frames = divmod(whole, fps)
    mins, secs = divmod(secs, 60)
    hours, mins = divmod(mins, 60)
    subframe = min(per_frame - 1, int((total - whole) * per_frame + 1e-6))
    return Timecode(hours % 24, mins, secs, frames, subframe, per_frame, standard=0)


@dataclass(eq=False)  # one object per connection, kept in a set
class _Client:
    writer: asyncio.StreamWriter
    wanted: frozenset[int] = SERVED_TYPES
    streaming: bool = False
    pending_pulls: int = 0
    statics_sent: bool = False
    sent: int = 0
    dropped: int = 0
    peer: str = ""


class ViconEmulator:
    """Serves ``frames`` of one subject at ``rate_hz`` to any number of DataStream clients.

    Frames are produced on the monotonic clock from the start whether or not a client is
    connected (a live system does not wait), and each is pushed to the streaming clients and
    kept as the answer to the next pull. ``time_scale`` k produces frame n at wall offset
    n / (rate_hz * k); frame numbers, timecode and the frame rate stay those of the nominal
    rate (session time).
    """

    def __init__(
        self,
        skeleton: Skeleton,
        frames: Iterator[Frame],
        *,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        rate_hz: float = 100.0,
        subject_name: str = "Walker",
        first_frame_number: int = 1,  # as Vicon's SDK reports it (the wire's m_FrameID + 1)
        latency_s: float = 0.0025,
        on_frame_sent: Callable[[int, int], None] | None = None,
        max_client_buffer: int = MAX_CLIENT_BUFFER,
        time_scale: float = 1.0,
    ) -> None:
        if rate_hz <= 0:
            raise ValueError("rate_hz must be positive")
        self.time_scale = check_time_scale(time_scale, ViconDecodeError, "Vicon emulator")
        self.skeleton = skeleton
        self.frames = frames
        self.host = host
        self.port = port
        self.rate_hz = rate_hz
        self.subject_id = 1
        self.first_frame_number = first_frame_number
        self.latency_s = latency_s
        self.max_client_buffer = max_client_buffer
        self.on_frame_sent = on_frame_sent  # (frame number, monotonic ns), e.g. for benchmarks
        info, topology = subject_objects(skeleton, self.subject_id, subject_name, markers=True)
        self._static = {
            ObjectType.STREAM_INFO: encode_object(StreamInfo.for_rate(rate_hz)),
            ObjectType.SUBJECT_INFO: encode_object(info),
            ObjectType.SUBJECT_TOPOLOGY: encode_object(topology),
        }
        self._latest: dict[int, bytes] | None = None
        self._clients: set[_Client] = set()
        self._server: asyncio.Server | None = None
        self.produced = 0
        self.malformed_requests = 0

    @property
    def client_count(self) -> int:
        """DataStream clients connected now."""
        return len(self._clients)

    @property
    def dropped_for_slow_clients(self) -> int:
        """Frames not sent to connected push clients whose send buffer was full."""
        return sum(client.dropped for client in self._clients)

    @property
    def address(self) -> tuple[str, int]:
        if self._server is None:
            raise RuntimeError("not serving")
        host, port = self._server.sockets[0].getsockname()[:2]
        return host, port

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._serve_client, self.host, self.port)
        logger.info("Vicon emulator: DataStream on tcp://%s:%d, %g Hz", *self.address, self.rate_hz)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            for client in list(self._clients):
                client.writer.close()
            with contextlib.suppress(Exception):
                await self._server.wait_closed()
            self._server = None

    async def run(self, max_frames: int | None = None) -> int:
        """Serve until ``frames`` ends, ``max_frames`` were produced or the task is cancelled."""
        if self._server is None:
            await self.start()
        period_ns = wall_period_ns(self.rate_hz, self.time_scale)
        start = time.monotonic_ns()
        try:
            while max_frames is None or self.produced < max_frames:
                frame = next(self.frames, None)
                if frame is None:
                    break
                await self._publish(self._frame_objects(frame))
                if self.on_frame_sent is not None:
                    self.on_frame_sent(
                        self.first_frame_number + frame.frame_number, time.monotonic_ns()
                    )
                self.produced += 1
                delay_ns = start + self.produced * period_ns - time.monotonic_ns()
                await asyncio.sleep(max(delay_ns, 0) * 1e-9)
        finally:
            await self.close()
        return self.produced

    def _frame_objects(self, frame: Frame) -> dict[int, bytes]:
        glob, local = frame_to_segments(frame, self.skeleton, self.subject_id)
        number = self.first_frame_number + frame.frame_number
        return {
            ObjectType.FRAME_INFO: encode_object(FrameInfo(wire_frame_id(number))),
            ObjectType.TIMECODE: encode_object(timecode_at(frame.source_time, self.rate_hz)),
            ObjectType.LATENCY_INFO: encode_object(
                LatencyInfo((("Emulated Processing", self.latency_s),))
            ),
            ObjectType.FRAME_RATE_INFO: encode_object(FrameRateInfo((("Frame", self.rate_hz),))),
            ObjectType.GLOBAL_SEGMENTS: encode_object(glob),
            ObjectType.LOCAL_SEGMENTS: encode_object(local),
            ObjectType.LABELED_RECONS: encode_object(
                frame_to_labeled_markers(frame, self.subject_id)
            ),
        }

    def _packet_for(self, client: _Client, objects: dict[int, bytes]) -> bytes:
        parts: dict[int, bytes] = {}
        if not client.statics_sent:
            parts.update((t, b) for t, b in self._static.items() if t in client.wanted)
        parts.update((t, b) for t, b in objects.items() if t in client.wanted)
        unchanged = frozenset(t for t in STATIC_TYPES if t in client.wanted and t not in parts)
        contents = Contents(tuple((t, 1) for t in parts), unchanged)
        client.statics_sent = True
        client.sent += 1
        return pack_objects([encode_object(contents), *parts.values()])

    async def _publish(self, objects: dict[int, bytes]) -> None:  # async: may await later
        self._latest = objects
        for client in list(self._clients):
            if client.streaming or client.pending_pulls:
                if client.pending_pulls and not client.streaming:
                    client.pending_pulls -= 1
                self._send(client, objects)

    def _send(self, client: _Client, objects: dict[int, bytes]) -> None:
        transport = client.writer.transport
        if transport.is_closing():
            return
        if transport.get_write_buffer_size() > self.max_client_buffer:
            client.dropped += 1
            return
        client.writer.write(self._packet_for(client, objects))

    async def _serve_client(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        peer = writer.get_extra_info("peername")
        client = _Client(writer, peer=f"{peer[0]}:{peer[1]}" if peer else "?")
        self._clients.add(client)
        logger.info("Vicon emulator: client %s connected", client.peer)
        try:
            writer.write(pack_objects([encode_object(ObjectEnums(SERVED_TYPES))]))
            while True:
                header = await reader.readexactly(HEADER.size)
                try:
                    body = await reader.readexactly(packet_length(header))
                    requests = decode_body(body)
                except ViconDecodeError as exc:
                    self.malformed_requests += 1
                    logger.warning(
                        "Vicon emulator: %s sent a bad packet (%s); closing", client.peer, exc
                    )
                    return
                for request in requests:
                    await self._handle(client, request)
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        except asyncio.CancelledError:
            pass  # the server is shutting down; this task is the top of its connection
        finally:
            self._clients.discard(client)
            writer.close()
            logger.info(
                "Vicon emulator: client %s left (%d packets sent, %d dropped)",
                client.peer,
                client.sent,
                client.dropped,
            )

    async def _handle(self, client: _Client, request: object) -> None:
        if isinstance(request, ObjectEnums):
            client.wanted = frozenset(request.enums & SERVED_TYPES)
            client.statics_sent = False  # a new selection: send the statics again
        elif isinstance(request, RequestFrame):
            if request.streaming:
                client.streaming = True
            else:  # client pull: the latest frame now (or the first one once it exists)
                client.streaming = False
                if self._latest is None:
                    client.pending_pulls += 1
                else:
                    self._send(client, self._latest)
        elif isinstance(request, RequestNextFrame):
            client.streaming = False
            client.pending_pulls += max(request.count, 1)
