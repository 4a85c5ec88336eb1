"""An emulated CapturyLive: the RemoteCaptury server side on real sockets.

The TCP control port (2101 by default) sends every connecting client the actor count and one
actor packet per actor, then answers stream requests (``capturyStreamAck``), time requests
(``capturyTime``/``capturyTime2``), frame-rate requests and actor requests. Poses go as UDP
datagrams *from the same port number* to the address given in the stream request — the
official client ``connect()``s its UDP socket to the server's control address, so it accepts
datagrams from that address only — or over the TCP connection when the request has
``CAPTURY_STREAM_TCP``.

Poses are ``capturyPose2``, or ``capturyCompressedPose2`` for a client that asks for
``CAPTURY_STREAM_COMPRESSED``.

Recording control: ``capturySetShot`` names the next recording (``capturySetShotAck``),
``capturyStartRecording2`` starts it (``capturyStartRecordingAck2`` with the server time it
started, 0 when no shot is named), ``capturyStartRecording`` likewise with the plain ack,
``capturyStopRecording`` stops it (``capturyStopRecordingAck``). Every control request is kept
in ``requests`` (type names) and every recording in ``recordings``.

Emulator choices the protocol leaves open: the timestamp is
microseconds since the emulator started, counted in whole frame periods (so
``timestamp * rate`` is the frame index), tracking quality 100, and one actor with id
:data:`DEFAULT_ACTOR_ID`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from fractions import Fraction
from types import TracebackType
from typing import Self

from mocapbench.adapters.mocap.pacing import check_time_scale, wall_period_ns
from mocapbench.motion import Frame, Skeleton

from . import codec
from .codec import (
    ActorCount,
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
from .frames import actor_from_skeleton, pose_values

logger = logging.getLogger(__name__)

DEFAULT_PORT = 2101
DEFAULT_ACTOR_ID = 1000  # our choice; 0 is invalid for RemoteCaptury (getActor(0) is NULL)

Address = tuple[str, int]


@dataclass(eq=False)
class _Client:
    writer: asyncio.StreamWriter
    peer: Address
    what: int = StreamFlags.NOTHING
    udp_target: Address | None = None
    sent: int = 0
    unknown_types: set[int] = field(default_factory=set)

    @property
    def streaming(self) -> bool:
        return bool(self.what & StreamFlags.POSES)


@dataclass
class EmulatedRecording:
    """One recording of the emulated CapturyLive: its shot name and the poses it spans."""

    shot: str
    first_frame: int
    last_frame: int | None = None  # None: still recording


class _UdpIgnore(asyncio.DatagramProtocol):
    """The official client sends a time packet to open firewalls and as keep-alive; ignored."""


class CapturyEmulator:
    """``async with CapturyEmulator(skeleton, frames) as emu: await emu.run()``.

    ``frames`` are canonical Frames of ``skeleton`` (the synthetic walker, a recorded take);
    ``port`` 0 picks a free port (see :attr:`address`). ``time_scale`` k sends pose n at wall
    offset n / (rate_hz * k); pose timestamps stay n / rate_hz (session time) and the server
    clock (time requests) runs k times faster with them, so it still stamps poses with the
    time they are sent (a client's latency estimate is only meaningful at k = 1).
    """

    def __init__(
        self,
        skeleton: Skeleton,
        frames: Iterator[Frame],
        *,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        rate_hz: float = 100.0,
        actor_name: str = "walker",
        actor_id: int = DEFAULT_ACTOR_ID,
        joint_layout: int = 3,
        time_scale: float = 1.0,
    ) -> None:
        if rate_hz <= 0:
            raise ValueError("rate_hz must be positive")
        self.time_scale = check_time_scale(time_scale, CapturyDecodeError, "Captury emulator")
        self.skeleton = skeleton
        self.frames = frames
        self.host = host
        self.port = port
        self.rate_hz = rate_hz
        self.actor = actor_from_skeleton(skeleton, actor_id, actor_name, joint_layout)
        self.parents = skeleton.parents
        self.frame_index = 0
        self.sent = 0
        self.clients: list[_Client] = []
        self._server: asyncio.Server | None = None
        self._udp: asyncio.DatagramTransport | None = None
        self._started_ns = time.monotonic_ns()
        self.shot = ""
        self.requests: list[str] = []
        self.recordings: list[EmulatedRecording] = []

    @property
    def address(self) -> Address:
        if self._server is None:
            raise RuntimeError("not started")
        host, port = self._server.sockets[0].getsockname()[:2]
        return host, port

    async def __aenter__(self) -> Self:
        await self.start()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._serve, self.host, self.port)
        loop = asyncio.get_running_loop()
        # the pose sender must own the control port's number on UDP (see the module doc)
        self._udp, _ = await loop.create_datagram_endpoint(_UdpIgnore, local_addr=self.address)
        logger.info("Captury emulator: tcp/udp %s:%d, %g Hz", *self.address, self.rate_hz)

    async def close(self) -> None:
        for client in list(self.clients):
            client.writer.close()
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 1.0)
            self._server = None
        if self._udp is not None:
            self._udp.close()
            self._udp = None

    def server_time_us(self) -> int:
        return round((time.monotonic_ns() - self._started_ns) * self.time_scale) // 1000

    def frame_timestamp_us(self, index: int) -> int:
        return round(index * 1e6 / self.rate_hz)

    # ------------------------------------------------------------------ control channel

    def _handshake(self) -> bytes:
        return codec.encode(ActorCount(1)) + codec.encode(self.actor)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        client = _Client(writer, writer.get_extra_info("peername")[:2])
        self.clients.append(client)
        logger.info("Captury emulator: client %s:%d connected", *client.peer)
        writer.write(self._handshake())
        buffer = bytearray()
        try:
            while chunk := await reader.read(65536):
                buffer += chunk
                for packet in codec.split_packets(buffer):
                    self._on_request(client, packet)
                await writer.drain()
        except (CapturyDecodeError, ConnectionError) as exc:
            logger.warning("Captury emulator: dropping client %s:%d (%s)", *client.peer, exc)
        finally:
            self.clients.remove(client)
            writer.close()
            logger.info("Captury emulator: client %s:%d gone", *client.peer)

    def _on_request(self, client: _Client, packet: bytes) -> None:
        try:
            message = codec.decode(packet)
        except CapturyDecodeError as exc:
            logger.warning("Captury emulator: bad request from %s:%d: %s", *client.peer, exc)
            return
        reply = self._reply(client, message)
        if reply is not None:
            client.writer.write(reply)

    def _recording_reply(self, message: codec.Message) -> bytes | None:
        """Answers to the recording-control requests (None: not one of them)."""
        kind = getattr(message, "type", None)
        if isinstance(message, SetShot):
            self.requests.append(f"setShot {message.name}")
            self.shot = message.name
            return codec.encode(Request(PacketType.SET_SHOT_ACK))
        if not isinstance(message, Request) or kind not in (
            PacketType.START_RECORDING,
            PacketType.START_RECORDING2,
            PacketType.STOP_RECORDING,
        ):
            return None
        self.requests.append(PacketType(kind).name.lower())
        if kind == PacketType.STOP_RECORDING:
            if self.recordings and self.recordings[-1].last_frame is None:
                self.recordings[-1].last_frame = self.frame_index
            return codec.encode(Request(PacketType.STOP_RECORDING_ACK))
        started = 0
        if self.shot and (not self.recordings or self.recordings[-1].last_frame is not None):
            self.recordings.append(EmulatedRecording(self.shot, self.frame_index))
            started = max(1, self.server_time_us())
        if kind == PacketType.START_RECORDING:
            return codec.encode(Request(PacketType.START_RECORDING_ACK))
        return codec.encode(Time(started, None, PacketType.START_RECORDING_ACK2))

    def _reply(self, client: _Client, message: codec.Message) -> bytes | None:
        recording = self._recording_reply(message)
        if recording is not None:
            return recording
        if isinstance(message, StreamRequest):
            self._subscribe(client, message)
            return codec.encode(Request(PacketType.STREAM_ACK))
        if isinstance(message, Time) and message.type == PacketType.GET_TIME:
            return codec.encode(Time(self.server_time_us()))
        if isinstance(message, Time) and message.type == PacketType.GET_TIME2:
            return codec.encode(Time(self.server_time_us(), message.time_id, PacketType.TIME2))
        if isinstance(message, Request) and message.type == PacketType.GET_FRAMERATE:
            rate = Fraction(self.rate_hz).limit_denominator(1001)
            return codec.encode(Framerate(rate.numerator, rate.denominator))
        if isinstance(message, Request) and message.type in (PacketType.ACTORS, PacketType.ACTOR):
            return self._handshake()
        kind = getattr(message, "type", -1)
        if kind not in client.unknown_types:  # once per type: a client may repeat it a lot
            client.unknown_types.add(kind)
            logger.info("Captury emulator: ignoring request type %s", kind)
        return None

    def _subscribe(self, client: _Client, request: StreamRequest) -> None:
        client.what = request.what
        if request.address is not None:
            host, port = request.address
            # INADDR_ANY in the request: the client means "where I connect from"
            client.udp_target = (client.peer[0] if host == "0.0.0.0" else host, port)
        logger.info(
            "Captury emulator: %s:%d streams %#x to %s",
            *client.peer,
            request.what,
            "tcp" if request.what & StreamFlags.TCP else client.udp_target,
        )

    # ------------------------------------------------------------------ pose stream

    def next_pose(self) -> Pose | None:
        frame = next(self.frames, None)
        if frame is None:
            return None
        pose = Pose(self.actor.id, self.frame_timestamp_us(self.frame_index), pose_values(frame))
        self.frame_index += 1
        return pose

    def _compressed(self, pose: Pose) -> bytes:
        packed = codec.compress_values(pose.values, self.parents)
        return codec.encode(CompressedPose(pose.actor, pose.timestamp_us, len(pose.values), packed))

    def _send(self, pose: Pose) -> None:
        packets: dict[bool, bytes] = {}  # encoded once per form, only when someone wants it
        for client in self.clients:
            if not client.streaming:
                continue
            compressed = bool(client.what & StreamFlags.COMPRESSED)
            if compressed not in packets:
                packets[compressed] = (
                    self._compressed(pose) if compressed else codec.encode_pose(pose)
                )
            packet = packets[compressed]
            if client.what & StreamFlags.TCP:
                client.writer.write(packet)
            elif client.udp_target is not None and self._udp is not None:
                self._udp.sendto(packet, client.udp_target)
            else:
                continue
            client.sent += 1

    async def run(self, max_frames: int | None = None) -> int:
        """Track and stream until ``frames`` ends, ``max_frames`` poses were produced, or the
        task is cancelled. Poses are produced whether or not anyone listens, as CapturyLive
        tracks regardless; returns the number produced."""
        if self._server is None:
            await self.start()
        period_ns = wall_period_ns(self.rate_hz, self.time_scale)
        start = time.monotonic_ns()
        # the server clock (time requests) counts from here too, so a pose's timestamp is the
        # server time at which it is sent, as CapturyLive stamps poses with their capture time
        self._started_ns = start - self.frame_index * period_ns
        produced = 0
        while max_frames is None or produced < max_frames:
            pose = self.next_pose()
            if pose is None:
                break
            self._send(pose)
            produced += 1
            self.sent = produced
            delay_ns = start + produced * period_ns - time.monotonic_ns()
            await asyncio.sleep(max(delay_ns, 0) * 1e-9)
        return produced
