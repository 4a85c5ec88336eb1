"""QTM RT client: connects to QTM's little-endian port, negotiates protocol 1.25, reads the
parameters (rate, 6DOF body names, skeletons) and streams ``Skeleton:global`` frames (plus
``6DRes`` when asked) over TCP or UDP. Registered as the ``qualisys`` source.

When QTM goes away the client reconnects with exponential back-off and resumes streaming;
the frame-number gap counts as dropped frames. A skeleton that changed while it was away
ends the stream with an error rather than mixing two skeletons.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from mocapbench.adapters.mocap.source import MocapSource, SourceError
from mocapbench.motion import Frame

from .codec import (
    DataPacket,
    Packet,
    PacketSplitter,
    PacketType,
    QtmDecodeError,
    SixDComponent,
    SkeletonComponent,
    StreamDesyncError,
    decode_data,
    decode_packet,
    decode_text,
    encode_text,
)
from .control import QtmTakeControl
from .frames import SegmentIndex, segments_to_frame, six_d_poses
from .parameters import QtmParameters, parse_parameters

logger = logging.getLogger(__name__)

DEFAULT_PORT = 22223
PROTOCOL_VERSION = "1.25"
WELCOME = "QTM RT Interface connected"


class SkeletonChangedError(SourceError):
    """QTM came back with another skeleton than the stream had: frames cannot go on."""


@dataclass(frozen=True)
class BodyPoses:
    """The 6DOF bodies of the latest frame: names, positions (N, 3) m, quaternions (N, 4)
    scalar-last, residuals (N,) mm, validity (N,)."""

    frame_number: int
    names: tuple[str, ...]
    position: np.ndarray
    orientation: np.ndarray
    residual: np.ndarray | None
    valid: np.ndarray


class _UdpReceiver(asyncio.DatagramProtocol):
    def __init__(self, source: QualisysSource) -> None:
        self._source = source
        self._local: tuple[Any, ...] = ("0.0.0.0", 0)

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self._local = transport.get_extra_info("sockname") or self._local

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        host_time_ns = time.monotonic_ns()
        if self._source.datagram_tap is not None:  # the raw UDP stream, before decoding
            self._source.tap_datagram(data, addr, self._local)
        try:
            packet = decode_packet(data)
        except QtmDecodeError as exc:
            self._source.count_malformed(exc)
            return
        self._source._on_packet(packet.type, packet.body, host_time_ns)


class QualisysSource(MocapSource):
    """``async with QualisysSource("qtm-host") as qtm: async for frame in qtm.frames(): ...``

    ``skeleton`` picks a skeleton by name (default: the first); ``udp_port`` streams frames
    over UDP to that local port (0: any free port) instead of the TCP connection;
    ``rigid_bodies`` also streams ``6DRes`` and keeps the latest poses in ``bodies``.
    ``reconnect`` False ends the stream when the connection drops. ``rate_hz`` is QTM's
    capture frequency from the General parameters (None if QTM does not say). ``password`` is
    QTM's real-time client control password, for :attr:`take_control`.
    """

    name = "qualisys"
    label = "QTM RT"

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        skeleton: str | None = None,
        udp_port: int | None = None,
        rigid_bodies: bool = False,
        version: str = PROTOCOL_VERSION,
        timeout_s: float = 5.0,
        reconnect: bool = True,
        backoff_s: tuple[float, float] = (0.2, 5.0),
        queue_size: int = 4096,
        password: str = "",
    ) -> None:
        super().__init__(queue_size=queue_size)
        self.password = password
        self._take_control: QtmTakeControl | None = None
        self.host = host
        self.port = port
        self.skeleton_name = skeleton
        self.udp_port = udp_port
        self.rigid_bodies = rigid_bodies
        self.version = version
        self.timeout_s = timeout_s
        self.reconnect = reconnect
        self.backoff_s = backoff_s
        self.parameters: QtmParameters | None = None
        self.bodies: BodyPoses | None = None
        self.connections = 0
        self.without_skeleton = 0
        self.measurement_restarts = 0
        self.no_more_data = 0  # NoMoreData packets: QTM was not measuring
        self._frame_offset = 0  # added to QTM's frame numbers after a measurement restart
        self._last_frame: int | None = None
        self._session_started = False
        self._index: SegmentIndex | None = None
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._udp: asyncio.DatagramTransport | None = None
        self._task: asyncio.Task[None] | None = None
        self._failure: SourceError | None = None
        self._splitter = PacketSplitter()
        self._pending: deque[Packet] = deque()
        self._skeleton_slot = 0

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    @property
    def udp_address(self) -> tuple[str, int] | None:
        """The local address frames arrive at when streaming over UDP."""
        if self._udp is None:
            return None
        host, port = self._udp.get_extra_info("sockname")[:2]
        return host, port

    @property
    def take_control(self) -> QtmTakeControl:
        """QTM's captures, named and saved per stage (a control connection of its own)."""
        if self._take_control is None:
            self._take_control = QtmTakeControl(
                self.host, self.port, self.password, timeout_s=self.timeout_s
            )
        return self._take_control

    # -- MocapSource ------------------------------------------------------------------------

    async def _connect(self) -> None:
        await self._open_session()  # the first connection's errors go to the caller
        self._task = asyncio.create_task(self._run())

    async def _close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        await self._drop_connection()
        if self._take_control is not None:
            await self._take_control.close()
        self._finish()

    async def _next_batch(self) -> list[Frame] | None:
        batch = await super()._next_batch()
        if batch is None and self._failure is not None:
            failure, self._failure = self._failure, None
            raise failure  # once; every later call ends the stream quietly
        return batch

    # -- the session ------------------------------------------------------------------------

    async def _open_session(self) -> None:
        try:
            self._reader, self._writer = await asyncio.wait_for(
                asyncio.open_connection(self.host, self.port), self.timeout_s
            )
        except ConnectionRefusedError:
            raise SourceError(
                f"QTM RT: connection to {self.address} refused; is QTM running with real-time "
                f"output on, and is {self.port} its little-endian port (default {DEFAULT_PORT})?"
            ) from None
        except (TimeoutError, OSError) as exc:
            raise SourceError(f"QTM RT: cannot reach {self.address}: {exc}") from None
        self._splitter = PacketSplitter()
        self._pending.clear()
        try:
            welcome = await self._expect("the welcome message")
            if welcome[0] != PacketType.COMMAND or not welcome[1].startswith(WELCOME):
                raise SourceError(
                    f"QTM RT: {self.address} did not greet as QTM does ({welcome[1][:60]!r}); "
                    "is this the little-endian RT port?"
                )
            await self._negotiate_version()
            await self._read_parameters()
            await self._start_streaming()
        except BaseException:
            await self._drop_connection()
            raise
        self.connections += 1
        self._session_started = True
        logger.info("QTM RT: streaming skeleton %r from %s", self._index_name(), self.address)

    def _index_name(self) -> str:
        return self._index.definition.name if self._index is not None else "?"

    async def _send(self, command: str, packet_type: int = PacketType.COMMAND) -> None:
        assert self._writer is not None
        self._writer.write(encode_text(packet_type, command))
        await self._writer.drain()

    async def _expect(self, what: str) -> tuple[int, str]:
        """The next text packet as (type, text); data and events before it are skipped."""
        assert self._reader is not None
        deadline = time.monotonic() + self.timeout_s
        while True:
            while self._pending:
                packet = self._pending.popleft()
                if packet.type in (PacketType.COMMAND, PacketType.ERROR, PacketType.XML):
                    try:
                        return packet.type, decode_text(packet.body)
                    except QtmDecodeError as exc:
                        raise SourceError(f"QTM RT: {self.address}: {exc}") from None
            remaining = deadline - time.monotonic()
            try:
                chunk = await asyncio.wait_for(self._reader.read(65536), max(remaining, 0.0))
            except TimeoutError:
                raise SourceError(
                    f"QTM RT: no answer from {self.address} while waiting for {what} "
                    f"({self.timeout_s:g} s); is this a QTM RT port?"
                ) from None
            if not chunk:
                raise SourceError(f"QTM RT: {self.address} closed the connection ({what})")
            try:
                self._pending.extend(self._splitter.feed(chunk))
            except QtmDecodeError as exc:
                raise SourceError(
                    f"QTM RT: {self.address} does not speak the QTM RT protocol ({exc})"
                ) from None

    async def _negotiate_version(self) -> None:
        await self._send(f"Version {self.version}")
        kind, text = await self._expect("the version answer")
        if kind != PacketType.COMMAND or text != f"Version set to {self.version}":
            raise SourceError(
                f"QTM RT: {self.address} refused protocol version {self.version} ({text!r}); "
                "mocapbench needs QTM RT protocol 1.25 or later"
            )

    async def _read_parameters(self) -> None:
        await self._send("GetParameters General 6D Skeleton")
        kind, text = await self._expect("the parameters")
        if kind != PacketType.XML:
            raise SourceError(f"QTM RT: GetParameters failed: {text}")
        try:
            parameters = parse_parameters(text)
            definition = parameters.skeleton(self.skeleton_name)
            index = SegmentIndex(definition)
        except QtmDecodeError as exc:
            raise SourceError(f"QTM RT: {exc}") from None
        if self.skeleton is not None and not self.skeleton.same_structure(index.skeleton):
            raise SkeletonChangedError(
                f"QTM RT: skeleton {definition.name!r} changed while reconnecting; "
                "start a new session for the new skeleton"
            )
        self.parameters = parameters
        self.rate_hz = parameters.frequency_hz
        self._index = index
        self._skeleton_slot = parameters.skeletons.index(definition)  # data comes in this order
        self.skeleton = index.skeleton

    async def _start_streaming(self) -> None:
        components = "Skeleton:global 6DRes" if self.rigid_bodies else "Skeleton:global"
        target = ""
        if self.udp_port is not None:
            if self._udp is None:
                loop = asyncio.get_running_loop()
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
                sock.bind(("0.0.0.0", self.udp_port))
                self._udp, _ = await loop.create_datagram_endpoint(
                    lambda: _UdpReceiver(self), sock=sock
                )
            target = f" UDP:{self._udp.get_extra_info('sockname')[1]}"
        await self._send(f"StreamFrames AllFrames{target} {components}")

    async def _drop_connection(self) -> None:
        writer, self._writer, self._reader = self._writer, None, None
        if writer is not None:
            writer.close()
            with contextlib.suppress(OSError, ConnectionError):
                await writer.wait_closed()

    # -- receiving --------------------------------------------------------------------------

    async def _run(self) -> None:
        try:
            while True:
                await self._receive_until_closed()
                await self._drop_connection()
                if not self.reconnect:
                    break
                await self._reconnect()
        except SourceError as exc:
            self._failure = exc
        self._finish()  # not when cancelled: _close finishes then

    async def _receive_until_closed(self) -> None:
        reader, splitter = self._reader, self._splitter
        assert reader is not None
        while self._pending:
            packet = self._pending.popleft()
            self._on_packet(packet.type, packet.body, time.monotonic_ns())
        while True:
            try:
                chunk = await reader.read(1 << 18)
            except (ConnectionError, OSError) as exc:
                logger.warning("QTM RT: connection to %s lost (%s)", self.address, exc)
                return
            if not chunk:
                logger.warning("QTM RT: %s closed the connection", self.address)
                return
            host_time_ns = time.monotonic_ns()
            try:
                packets = splitter.feed(chunk)
            except StreamDesyncError as exc:  # the stream cannot be resynchronised
                for packet in exc.packets:
                    self._on_packet(packet.type, packet.body, host_time_ns)
                self.count_malformed(exc)
                return
            for packet in packets:
                self._on_packet(packet.type, packet.body, host_time_ns)

    async def _reconnect(self) -> None:
        delay, longest = self.backoff_s
        while True:
            await asyncio.sleep(delay)
            try:
                await self._open_session()
                self.note(f"QTM RT: reconnected to {self.address} (protocol {self.version})")
                return
            except SkeletonChangedError:
                raise
            except SourceError as exc:
                logger.info("QTM RT: reconnecting in %.1f s (%s)", min(delay * 2, longest), exc)
                delay = min(delay * 2, longest)

    def _finish(self) -> None:
        if self._udp is not None:
            self._udp.close()
            self._udp = None
        self.end_stream()

    def _on_packet(self, packet_type: int, body: bytes, host_time_ns: int) -> None:
        if packet_type == PacketType.DATA:
            try:
                packet = decode_data(body)
            except QtmDecodeError as exc:
                self.count_malformed(exc)
                return
            self._on_data(packet, host_time_ns)
        elif packet_type == PacketType.NO_MORE_DATA:
            # QTM's answer while no measurement runs (real time off, no file playing)
            if self.no_more_data == 0:
                logger.warning("QTM RT: %s is not measuring; waiting for frames", self.address)
            self.no_more_data += 1
        elif packet_type == PacketType.ERROR:
            with contextlib.suppress(QtmDecodeError):
                logger.warning("QTM RT: %s reports an error: %s", self.address, decode_text(body))

    def _on_data(self, packet: DataPacket, host_time_ns: int) -> None:
        index = self._index
        assert index is not None
        skeletons = packet.first(SkeletonComponent)
        if self.rigid_bodies:
            bodies = packet.first(SixDComponent)
            if bodies is not None:
                self._keep_bodies(packet.frame_number, bodies)
        if skeletons is None or not skeletons.skeletons:
            self.without_skeleton += 1
            return
        chosen = self._skeleton_slot
        if chosen >= len(skeletons.skeletons):
            self.without_skeleton += 1
            return
        frame = segments_to_frame(
            skeletons.skeletons[chosen],
            index,
            self._source_frame_number(packet.frame_number),
            packet.timestamp_us * 1e-6,
            host_time_ns,
        )
        self.deliver_in_order(frame)

    def _source_frame_number(self, qtm_frame_number: int) -> int:
        """QTM's frame number, re-based after reconnecting to a restarted measurement (whose
        numbers start again) so that the numbers of this source keep rising; the time QTM was
        away is not counted as dropped frames: it cannot be told from the numbers."""
        number = qtm_frame_number + self._frame_offset
        first_of_session, self._session_started = self._session_started, False
        last = self._last_frame
        if first_of_session and last is not None and number <= last:
            self._frame_offset += last + 1 - number
            self.measurement_restarts += 1
            logger.warning(
                "QTM RT: the measurement restarted (frame %d after %d); numbering on from %d",
                qtm_frame_number,
                last,
                last + 1,
            )
            number = last + 1
        self._last_frame = number
        return number

    def _keep_bodies(self, frame_number: int, component: SixDComponent) -> None:
        position, orientation, valid = six_d_poses(component)
        names = self.parameters.body_names if self.parameters is not None else ()
        self.bodies = BodyPoses(
            frame_number, names, position, orientation, component.residuals, valid
        )
