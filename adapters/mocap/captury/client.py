"""RemoteCaptury client: the ``captury`` source. Talks to CapturyLive as The Captury's own
RemoteCaptury library does: TCP control connection (port 2101) for the actor descriptions and
the stream request, poses in UDP datagrams from the server's control address (or over TCP).

Frame numbers: CapturyLive sends no frame counter, only a timestamp in microseconds; the frame
number is ``round(timestamp * rate)`` with the rate from ``capturyFramerate`` (asked for on
connect) or the ``rate_hz`` option, so a gap in it is a dropped frame. Without either rate the
poses are numbered in arrival order and drops cannot be seen (logged once).

Latency: the client pings the server's clock each second (``capturyGetTime2``), keeps the
offset of the quickest of the last round trips, and reports host receive time minus the pose's
timestamp (CapturyLive stamps poses with their capture time) in ``health``.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import socket
import time
from collections.abc import Callable
from typing import Any

from mocapbench.adapters.mocap.source import MocapSource, SourceError, TakeControlError
from mocapbench.adapters.mocap.udp_source import DatagramReader
from mocapbench.adapters.net import RECEIVE_BUFFER_BYTES

from . import codec
from .codec import (
    Actor,
    ActorContinued,
    CapturyDecodeError,
    CompressedPose,
    Framerate,
    PacketType,
    Pose,
    Request,
    SetShot,
    StreamFlags,
    StreamRequest,
    Time,
)
from .emulator import DEFAULT_PORT
from .frames import pose_to_frame, skeleton_from_actor

logger = logging.getLogger(__name__)

KEEP_ALIVE_S = 1.0  # RemoteCaptury's streamLoop sends its time packet once a second
BACKOFF_FIRST_S = 0.25
BACKOFF_MAX_S = 5.0
FRAMERATE_WAIT_S = 1.0
CLOCK_SAMPLES = 20  # time-sync round trips kept (RemoteCaptury keeps 50)
RESTART_TOLERANCE_S = 0.5  # server time this far behind host time after a reconnect: restarted


RECORDING_ACKS = (
    PacketType.SET_SHOT_ACK,
    PacketType.START_RECORDING_ACK,
    PacketType.STOP_RECORDING_ACK,
)
MAX_SHOT_NAME_BYTES = 99  # RemoteCaptury's Captury_setShotName refuses longer names


class CapturyTakeControl:
    """CapturyLive's own recording through RemoteCaptury's control packets, as
    ``Captury_setShotName`` / ``Captury_startRecording`` / ``Captury_stopRecording`` send them
    on the control connection: ``capturySetShot`` (ack ``capturySetShotAck``),
    ``capturyStartRecording2`` (ack ``capturyStartRecordingAck2`` with the server time the
    recording started, 0 when it did not), ``capturyStopRecording`` (ack
    ``capturyStopRecordingAck``)."""

    commands = "RemoteCaptury setShot <name> / startRecording / stopRecording"

    def __init__(self, source: CapturySource) -> None:
        self.source = source

    async def start_take(self, name: str) -> None:
        if not name or len(name.encode("utf-8")) > MAX_SHOT_NAME_BYTES:
            raise TakeControlError(
                f"shot name {name!r}: CapturyLive takes 1 to {MAX_SHOT_NAME_BYTES} bytes"
            )
        await self.source.request_ack(SetShot(name), PacketType.SET_SHOT_ACK)
        started = await self.source.request_ack(
            Request(PacketType.START_RECORDING2),
            PacketType.START_RECORDING_ACK2,
            PacketType.START_RECORDING_ACK,
        )
        if started == 0:
            raise TakeControlError(f"CapturyLive did not start recording shot {name!r}")

    async def stop_take(self) -> None:
        await self.source.request_ack(
            Request(PacketType.STOP_RECORDING), PacketType.STOP_RECORDING_ACK
        )


class CapturySource(MocapSource):
    """``async with CapturySource("10.0.0.5") as src: async for frame in src.frames()``.

    ``actor_id`` picks the actor to follow (default: the first complete actor described);
    ``tcp_stream`` asks for poses on the control connection instead of UDP, ``compressed``
    for CapturyLive's lossy packing (1/16 mm, ~0.18 degree steps; a third of the bytes).
    When the server goes away the client reconnects with exponential back-off
    (``reconnect=False`` ends the stream instead). Malformed packets are counted in
    ``health.malformed`` and skipped.
    """

    name = "captury"
    label = "Captury"

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        actor_id: int | None = None,
        rate_hz: float | None = None,
        tcp_stream: bool = False,
        compressed: bool = False,
        connect_timeout_s: float = 5.0,
        reconnect: bool = True,
        queue_size: int = 4096,
    ) -> None:
        super().__init__(queue_size=queue_size)
        self.host = host
        self.port = int(port)
        self.actor_id = actor_id
        self.rate_hz = rate_hz
        self.tcp_stream = tcp_stream
        self.compressed = compressed
        self.connect_timeout_s = connect_timeout_s
        self.reconnect = reconnect
        self.actors: dict[int, Actor] = {}
        self.reconnects = 0
        self.unknown_packet_types: set[int] = set()
        self.other_actor_poses = 0
        self._partial: dict[int, Actor] = {}
        self._actor_ready = asyncio.Event()
        self._writer: asyncio.StreamWriter | None = None
        self._udp: DatagramReader | None = None
        self._task: asyncio.Task[None] | None = None
        self._closing = False
        self._arrival_counter = 0
        self._last_number: int | None = None
        self._last_host_ns = 0
        self._next_time_id = 1
        self._pings: dict[int, int] = {}  # time id -> host µs when the request went out
        self._clock_samples: list[tuple[int, float]] = []  # (round trip µs, offset µs)
        self.clock_offset_us: float | None = None  # server time - host monotonic time
        self._number_offset = 0
        self._rebase_pending = False  # set on reconnect: the server's clock may have restarted
        self._warned: set[str] = set()
        self._pending = b""  # control bytes read during the handshake, not yet handled
        # recording-control acks awaited, by the ack's packet type, oldest first
        self._acks: dict[int, collections.deque[asyncio.Future[int | None]]] = {}

    @property
    def actor(self) -> Actor | None:
        return None if self.actor_id is None else self.actors.get(self.actor_id)

    @property
    def take_control(self) -> CapturyTakeControl:
        """CapturyLive's recording, named and started per stage (see
        :class:`CapturyTakeControl`)."""
        return CapturyTakeControl(self)

    async def request_ack(
        self, message: codec.Message, *acks: PacketType, timeout_s: float | None = None
    ) -> int | None:
        """Send ``message`` on the control connection and wait for the first of ``acks``;
        returns the ack's timestamp (``capturyStartRecordingAck2``) or None."""
        if self._writer is None:
            raise TakeControlError("Captury: not connected (the control connection is closed)")
        future: asyncio.Future[int | None] = asyncio.get_running_loop().create_future()
        for ack in acks:
            self._acks.setdefault(int(ack), collections.deque()).append(future)
        try:
            self._write(message)
            return await asyncio.wait_for(future, timeout_s or self.connect_timeout_s)
        except TimeoutError:
            names = " or ".join(a.name for a in acks)
            raise TakeControlError(f"Captury: no {names} from {self.host}:{self.port}") from None
        finally:
            for ack in acks:
                waiting = self._acks.get(int(ack))
                if waiting is not None and future in waiting:
                    waiting.remove(future)

    def _on_ack(self, kind: int, timestamp: int | None) -> None:
        waiting = self._acks.get(kind)
        while waiting:
            future = waiting.popleft()
            if not future.done():
                future.set_result(timestamp)
                return

    # ------------------------------------------------------------------ connection

    async def _connect(self) -> None:
        reader = await self._open_session()
        self._task = asyncio.create_task(self._read_forever(reader))

    async def _open_session(self) -> asyncio.StreamReader:
        address = f"{self.host}:{self.port}"
        try:
            reader, writer = await asyncio.wait_for(
                asyncio.open_connection(self.host, self.port), self.connect_timeout_s
            )
        except ConnectionRefusedError:
            raise SourceError(
                f"Captury: connection refused by {address} (is CapturyLive running, and is "
                f"this its RemoteCaptury port, default {DEFAULT_PORT}?)"
            ) from None
        except (TimeoutError, OSError) as exc:
            raise SourceError(f"Captury: cannot reach {address}: {exc or 'timed out'}") from None
        self._writer = writer
        self._actor_ready.clear()
        self._write(Request(PacketType.GET_FRAMERATE))
        try:
            await asyncio.wait_for(
                self._read_until(reader, self._actor_ready.is_set), self.connect_timeout_s
            )
            if self.rate_hz is None:  # older servers may not answer capturyGetFramerate
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(
                        self._read_until(reader, lambda: self.rate_hz is not None),
                        FRAMERATE_WAIT_S,
                    )
        except TimeoutError:
            writer.close()
            raise SourceError(
                f"Captury: {address} sent no actor description within "
                f"{self.connect_timeout_s:g} s (not a CapturyLive RemoteCaptury port, or "
                "nobody is being tracked)"
            ) from None
        except CapturyDecodeError as exc:
            writer.close()
            raise SourceError(f"Captury: {address} does not speak RemoteCaptury ({exc})") from None
        except OSError as exc:  # reset during the handshake
            writer.close()
            raise SourceError(f"Captury: {address} dropped the connection ({exc})") from None
        await self._request_stream()
        return reader

    async def _request_stream(self) -> None:
        what = StreamFlags.POSES | (StreamFlags.COMPRESSED if self.compressed else 0)
        if self.tcp_stream:
            self._ping()
            self._write(StreamRequest(what | StreamFlags.TCP, -1, ("0.0.0.0", 0)))
            return
        if self._udp is None:
            self._udp = DatagramReader(self._pose_socket(), self._on_datagram, self.label)
            self._udp.start()
        local_host, local_port = self._udp.local[:2]
        self._keep_alive()  # as RemoteCaptury: lets a stateful firewall pass the stream
        self._write(StreamRequest(what, -1, (local_host, local_port)))

    def _pose_socket(self) -> socket.socket:
        """UDP, connected to the control address as RemoteCaptury does (only the server's
        datagrams get in), with a large buffer so a busy consumer does not lose poses."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
            sock.setblocking(False)
            sock.connect((self.host, self.port))
        except OSError as exc:
            sock.close()
            raise SourceError(f"Captury: cannot open the pose socket: {exc}") from None
        return sock

    def _on_datagram(self, data: bytes, address: tuple[Any, ...], host_time_ns: int) -> None:
        if self.datagram_tap is not None and self._udp is not None:  # the raw UDP stream
            self.tap_datagram(data, address, self._udp.local)
        self._on_packet(data, host_time_ns)

    def _keep_alive(self) -> None:
        if self._udp is not None:
            self._udp.send(codec.encode(Time(time.monotonic_ns() // 1000)))
        self._ping()

    def _ping(self) -> None:
        """Ask for the server's time (capturyGetTime2), as RemoteCaptury's time sync does."""
        time_id = self._next_time_id
        self._next_time_id = (time_id + 1) & 0x7FFFFFFF
        if len(self._pings) > 64:  # unanswered pings of a server that ignores them
            self._pings.clear()
        self._pings[time_id] = time.monotonic_ns() // 1000
        self._write(Time(0, time_id, PacketType.GET_TIME2))

    def _on_time(self, reply: Time, host_time_ns: int) -> None:
        sent_us = self._pings.pop(reply.time_id, None) if reply.time_id is not None else None
        if sent_us is None:
            return
        received_us = host_time_ns // 1000
        # the server read its clock about half-way through the round trip
        offset = reply.timestamp_us - (sent_us + received_us) / 2
        self._clock_samples = [
            *self._clock_samples[-(CLOCK_SAMPLES - 1) :],
            (received_us - sent_us, offset),
        ]
        self.clock_offset_us = min(self._clock_samples)[1]  # the quickest round trip wins

    def _write(self, message: codec.Message) -> None:
        if self._writer is not None:
            self._writer.write(codec.encode(message))

    async def _read_until(self, reader: asyncio.StreamReader, done: Callable[[], bool]) -> None:
        buffer = bytearray(self._pending)
        self._pending = b""
        while not done():
            chunk = await reader.read(65536)
            if not chunk:
                raise CapturyDecodeError("connection closed before any actor was described")
            buffer += chunk
            try:
                for packet in codec.split_packets(buffer):
                    self._on_packet(packet, time.monotonic_ns())
            finally:
                self._pending = bytes(buffer)

    async def _read_forever(self, reader: asyncio.StreamReader) -> None:
        try:
            while not self._closing:
                await self._read_session(reader)
                if self._closing or not self.reconnect:
                    break
                logger.warning(
                    "Captury: %s:%d closed the connection; reconnecting", self.host, self.port
                )
                next_reader = await self._reconnect_with_backoff()
                if next_reader is None:
                    break
                reader = next_reader
        finally:  # whatever ended the session, the consumer's ``async for`` must end too
            self.end_stream()

    async def _read_session(self, reader: asyncio.StreamReader) -> None:
        buffer = bytearray(self._pending)
        self._pending = b""
        last_keep_alive = time.monotonic()
        while True:
            try:
                chunk = await asyncio.wait_for(reader.read(65536), KEEP_ALIVE_S)
            except TimeoutError:
                chunk = None
            except ConnectionError:
                return
            if time.monotonic() - last_keep_alive >= KEEP_ALIVE_S:
                self._keep_alive()
                last_keep_alive = time.monotonic()
            if chunk is None:
                continue
            if not chunk:
                return
            buffer += chunk
            try:
                for packet in codec.split_packets(buffer):
                    self._on_packet(packet, time.monotonic_ns())
            except CapturyDecodeError as exc:  # a size no packet has: the stream is lost
                self.health.observe_malformed()
                logger.warning("Captury: unframeable TCP data (%s); reconnecting", exc)
                return

    async def _reconnect_with_backoff(self) -> asyncio.StreamReader | None:
        delay = BACKOFF_FIRST_S
        while not self._closing:
            await asyncio.sleep(delay)
            try:
                reader = await self._open_session()
            except SourceError as exc:
                logger.info("Captury: reconnect failed (%s); next try in %.2g s", exc, delay)
                delay = min(delay * 2, BACKOFF_MAX_S)
                continue
            self.reconnects += 1
            self._rebase_pending = True
            self._clock_samples.clear()  # the server (and its clock) may be another one now
            self.note(
                f"Captury: reconnected to {self.host}:{self.port} (reconnect {self.reconnects})"
            )
            return reader
        return None

    async def _close(self) -> None:
        self._closing = True
        if self._writer is not None:
            with contextlib.suppress(Exception):
                self._write(StreamRequest(StreamFlags.NOTHING, -1, ("0.0.0.0", 0)))
            self._writer.close()
            self._writer = None
        if self._udp is not None:
            self._udp.close()
            self._udp = None
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        self.end_stream()

    # ------------------------------------------------------------------ packets

    def _warn_once(self, key: str, message: str, *args: object) -> None:
        if key not in self._warned:
            self._warned.add(key)
            logger.warning(message, *args)

    def _on_packet(self, data: bytes, host_time_ns: int) -> None:
        try:
            message = codec.decode(data)
        except CapturyDecodeError as exc:
            self.health.observe_malformed()
            self._warn_once("malformed", "Captury: malformed packet skipped (%s); counting", exc)
            return
        if isinstance(message, Pose):
            self._on_pose(message, host_time_ns)
        elif isinstance(message, CompressedPose):
            self._on_compressed_pose(message, host_time_ns)
        elif isinstance(message, Actor):
            self._on_actor(message)
        elif isinstance(message, ActorContinued):
            self._on_actor_continued(message)
        elif isinstance(message, Time) and message.type == PacketType.TIME2:
            self._on_time(message, host_time_ns)
        elif isinstance(message, Time) and message.type == PacketType.START_RECORDING_ACK2:
            self._on_ack(message.type, message.timestamp_us)
        elif isinstance(message, Request) and message.type in RECORDING_ACKS:
            self._on_ack(message.type, None)
        elif isinstance(message, Framerate) and message.denominator > 0:
            self.rate_hz = message.hz
            logger.info("Captury: frame rate %d/%d", message.numerator, message.denominator)
        elif isinstance(message, codec.UnknownPacket):
            self._note_unknown(message.type)

    def _note_unknown(self, kind: int) -> None:
        # bounded: a broken sender must not grow this set without end
        if kind not in self.unknown_packet_types and len(self.unknown_packet_types) < 64:
            self.unknown_packet_types.add(kind)
            logger.info("Captury: ignoring packet type %d", kind)

    def _on_actor(self, actor: Actor) -> None:
        if actor.complete:
            self._actor_complete(actor)
        else:
            self._partial[actor.id] = actor

    def _on_actor_continued(self, more: ActorContinued) -> None:
        partial = self._partial.get(more.id)
        if partial is None or more.start_joint != len(partial.joints):
            self.health.observe_malformed()
            return
        joints = (partial.joints + more.joints)[: partial.num_joints]
        merged = Actor(partial.id, partial.name, joints, partial.num_joints, partial.version)
        if merged.complete:
            del self._partial[more.id]
            self._actor_complete(merged)
        else:
            self._partial[more.id] = merged

    def _actor_complete(self, actor: Actor) -> None:
        try:
            skeleton = skeleton_from_actor(actor)
        except ValueError as exc:  # Skeleton validates the tree (parents before children)
            self.health.observe_malformed()
            self._warn_once("tree", "Captury: actor %d is not a joint tree (%s)", actor.id, exc)
            return
        self.actors[actor.id] = actor
        if self.actor_id is None:
            self.actor_id = actor.id
        if actor.id == self.actor_id:
            self.skeleton = skeleton
            self._actor_ready.set()
            logger.info("Captury: actor %d %r, %d joints", actor.id, actor.name, actor.num_joints)

    def frame_number(self, timestamp_us: int, host_time_ns: int) -> int:
        if not self.rate_hz:
            self._warn_once("rate", "Captury: frame rate unknown; dropped frames cannot be counted")
            self._arrival_counter += 1
            return self._arrival_counter
        number = round(timestamp_us * self.rate_hz * 1e-6) + self._number_offset
        if self._rebase_pending:
            self._rebase_pending = False
            number = self._rebased(number, host_time_ns)
        return number

    def _rebased(self, number: int, host_time_ns: int) -> int:
        """The first number after a reconnect. A restarted CapturyLive counts from 0 again;
        the host clock tells how many frames the outage took, so numbering goes on from there
        (the outage counts as dropped frames) instead of every pose being out of order."""
        if self._last_number is None or not self.rate_hz:
            return number
        elapsed_s = (host_time_ns - self._last_host_ns) * 1e-9
        expected = self._last_number + round(elapsed_s * self.rate_hz)
        if number >= expected - RESTART_TOLERANCE_S * self.rate_hz:
            return number  # the same server clock went on
        self._number_offset += expected - number
        logger.warning("Captury: the server's clock restarted; frame numbers continue")
        return expected

    def _on_compressed_pose(self, packed: CompressedPose, host_time_ns: int) -> None:
        actor = self.actor
        if packed.actor != self.actor_id or actor is None:
            self.other_actor_poses += 1
            return
        try:
            values = codec.decompress_values(packed.data, tuple(j.parent for j in actor.joints))
        except CapturyDecodeError as exc:
            self.health.observe_malformed()
            self._warn_once("packed", "Captury: compressed pose skipped (%s); counting", exc)
            return
        pose = Pose(packed.actor, packed.timestamp_us, values, packed.version)
        self._on_pose(pose, host_time_ns)

    def _on_pose(self, pose: Pose, host_time_ns: int) -> None:
        actor = self.actor
        if pose.actor != self.actor_id or actor is None:
            self.other_actor_poses += 1
            return
        if len(pose.values) < 6 * actor.num_joints:
            # a layout we do not know (e.g. root-only translations) or another actor version
            self.health.observe_malformed()
            self._warn_once(
                "layout",
                "Captury: pose of actor %d has %d values, %d joints need %d; skipped (counted)",
                pose.actor,
                len(pose.values),
                actor.num_joints,
                6 * actor.num_joints,
            )
            return
        number = self.frame_number(pose.timestamp_us, host_time_ns)
        latency = None
        if self.clock_offset_us is not None:
            latency = (host_time_ns / 1000 + self.clock_offset_us - pose.timestamp_us) * 1e-6
        frame = pose_to_frame(pose, actor.num_joints, number, host_time_ns)
        if self.deliver_in_order(frame, latency):
            self._last_number, self._last_host_ns = number, host_time_ns
