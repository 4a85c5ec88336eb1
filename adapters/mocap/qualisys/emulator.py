"""Emulated QTM RT server: the little-endian TCP port (22223), protocol versions 1.1-1.25,
streaming one skeleton (and each of its segments as a 6DOF body) from any stream of Frames.

Commands served (case-insensitive, as QTM parses them): ``Version``, ``QTMVersion``,
``ByteOrder``, ``GetState``, ``GetParameters``, ``GetCurrentFrame``, ``StreamFrames``
(``AllFrames``, ``Frequency:n``, ``FrequencyDivisor:n``; over TCP or ``UDP[:address]:port``;
``Stop``), ``TakeControl [password]``, ``ReleaseControl``, and for the master client the
capture commands ``New``, ``Start``, ``Stop`` and ``Save <name> [overwrite]`` (with the events
QTM sends every client: CaptureStarted, CaptureStopped, CaptureSaved, Connected). Components:
``6D``, ``6DRes``, ``Skeleton``, ``Skeleton:global``. Anything else gets an error packet, as QTM
answers a command it cannot serve.

Every command text received is kept in ``commands``, every capture in ``captures`` (the name
it was saved as, the frame numbers it spans). Emulator choices: the RT stream goes on while a
capture is stopped and unsaved (QTM would show the capture file instead), and an error's text
is ours where QTM's documentation gives none.

One measurement is shared by every client, as in QTM: frames are paced against the monotonic
clock and sent to each streaming client with the components it asked for. A client whose
socket buffer is full misses frames (it sees the gap in frame numbers) instead of growing the
server's memory.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from mocapbench.adapters.mocap.pacing import check_time_scale, wall_period_ns
from mocapbench.motion import Frame, Skeleton

from .codec import (
    Component,
    DataPacket,
    PacketSplitter,
    PacketType,
    QtmDecodeError,
    QtmEvent,
    SkeletonComponent,
    decode_text,
    encode_data,
    encode_event,
    encode_text,
)
from .frames import frame_to_segments, frame_to_six_d
from .parameters import SkeletonDefinition, parameters_xml

logger = logging.getLogger(__name__)

DEFAULT_PORT = 22223
PROTOCOL_VERSION = "1.25"
OLDEST_VERSION = (1, 1)
NEWEST_VERSION = (1, 25)
WELCOME = "QTM RT Interface connected"
QTM_VERSION_TEXT = "QTM Version is 2024.2 (mocapbench emulator)"
RESIDUAL_MM = 0.5  # what the emulator reports for every tracked 6DOF body
MAX_CLIENT_BUFFER = 1 << 20  # bytes queued for one client before frames are skipped for it
COMPONENTS = {"6d": "6d", "6dres": "6dres", "skeleton": "skeleton", "skeleton:global": "global"}
CAPTURE_COMMANDS = {"new", "start", "stop", "save"}
PARAMETER_SECTIONS = {"all", "general", "6d", "skeleton", "skeleton:global"}


class CommandRefused(Exception):
    """A command the emulator answers with an error packet (the text is sent)."""


@dataclass
class EmulatedCapture:
    """One capture of the emulated QTM: frame numbers it spans, the name it was saved as."""

    first_frame: int
    last_frame: int | None = None  # None: still capturing
    saved_as: str | None = None


@dataclass
class StreamRequest:
    components: tuple[str, ...]
    divisor: int = 1  # send every divisor-th frame
    frequency_hz: int | None = None  # or about this many frames per second
    udp_target: tuple[str, int] | None = None


@dataclass(eq=False)  # identity: one per connection, kept in a set
class _Client:
    transport: asyncio.Transport
    peer: tuple[str, int]
    version: tuple[int, int] = NEWEST_VERSION
    stream: StreamRequest | None = None
    skipped: int = 0
    splitter: PacketSplitter = field(default_factory=PacketSplitter)


def parse_version(text: str) -> tuple[int, int]:
    major, _, minor = text.partition(".")
    try:
        return int(major), int(minor)
    except ValueError:
        raise CommandRefused(f"Version NOT supported: {text!r} is not MAJOR.MINOR") from None


def parse_stream_request(arguments: list[str], peer_host: str) -> StreamRequest:
    """The arguments of ``StreamFrames`` (after the command word), lower-cased."""
    if not arguments:
        raise CommandRefused("StreamFrames needs a frame rate and components")
    rate, *rest = arguments
    divisor = 1
    frequency: int | None = None
    if rate.startswith("frequencydivisor:"):
        divisor = _positive_int(rate.split(":", 1)[1], "FrequencyDivisor")
    elif rate.startswith("frequency:"):
        frequency = _positive_int(rate.split(":", 1)[1], "Frequency")
    elif rate != "allframes":
        raise CommandRefused(f"StreamFrames: unknown frame rate {rate!r}")
    udp_target = None
    components = []
    for word in rest:
        if word.startswith("udp"):
            parts = word.split(":")
            if len(parts) == 2:
                udp_target = (peer_host, _positive_int(parts[1], "UDP port"))
            elif len(parts) == 3:
                udp_target = (parts[1], _positive_int(parts[2], "UDP port"))
            else:
                raise CommandRefused(f"StreamFrames: {word!r} is not UDP:port or UDP:address:port")
        elif word in COMPONENTS:
            components.append(COMPONENTS[word])
        else:
            raise CommandRefused(f"StreamFrames: component {word!r} is not served by the emulator")
    if not components:
        raise CommandRefused("StreamFrames: no components requested")
    return StreamRequest(tuple(components), divisor, frequency, udp_target)


def _positive_int(text: str, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise CommandRefused(f"{what} {text!r} is not an integer") from None
    if value <= 0:
        raise CommandRefused(f"{what} must be positive")
    return value


class _ClientProtocol(asyncio.Protocol):
    def __init__(self, server: QtmEmulator) -> None:
        self._server = server
        self._client: _Client | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        peer = transport.get_extra_info("peername")[:2]
        self._client = _Client(transport, peer)
        self._server._clients.add(self._client)
        transport.write(encode_text(PacketType.COMMAND, WELCOME))

    def data_received(self, data: bytes) -> None:
        client = self._client
        assert client is not None
        try:
            packets = client.splitter.feed(data)
        except QtmDecodeError as exc:
            logger.warning("QTM emulator: dropping %s:%d (%s)", *client.peer, exc)
            client.transport.close()
            return
        for packet in packets:
            if packet.type in (PacketType.COMMAND, PacketType.XML):
                self._server._on_command(client, packet.type, packet.body)

    def connection_lost(self, exc: Exception | None) -> None:
        if self._client is not None:
            self._server._clients.discard(self._client)


class QtmEmulator:
    """``async with QtmEmulator(skeleton, frames, rate_hz=...) as qtm: ...`` serves on
    ``qtm.address`` (port 0 picks a free port) until the block ends.

    ``time_scale`` k sends frame n at wall offset n / (rate_hz * k); frame numbers, timestamps
    and the frequency in the parameters stay those of the nominal rate (session time).
    """

    def __init__(
        self,
        skeleton: Skeleton,
        frames: Iterator[Frame],
        *,
        rate_hz: float = 100.0,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        skeleton_name: str = "walker",
        first_frame_number: int = 1,
        time_scale: float = 1.0,
        password: str = "",
    ) -> None:
        if rate_hz <= 0:
            raise ValueError("rate_hz must be positive")
        self.time_scale = check_time_scale(time_scale, QtmDecodeError, "QTM emulator")
        self.skeleton = skeleton
        self.definition = SkeletonDefinition.from_skeleton(skeleton_name, skeleton)
        self.segment_ids = np.array([s.id for s in self.definition.segments], dtype=np.int64)
        self.frames = frames
        self.rate_hz = rate_hz
        self.host = host
        self.port = port
        self.frame_number = first_frame_number
        self.sent_frames = 0  # frames produced by the measurement
        self.current: Frame | None = None
        self._clients: set[_Client] = set()
        self._server: asyncio.Server | None = None
        self._udp: asyncio.DatagramTransport | None = None
        self._pacer: asyncio.Task[None] | None = None
        self._cache: dict[str, Component] = {}
        self._limit: int | None = None
        self.password = password
        self.commands: list[str] = []
        self.captures: list[EmulatedCapture] = []
        self.measurement = "preview"  # preview -> capturing -> stopped -> (new) preview
        self._master: _Client | None = None

    # -- lifecycle --------------------------------------------------------------------------

    @property
    def address(self) -> tuple[str, int]:
        if self._server is None:
            raise RuntimeError("the emulator is not running")
        host, port = self._server.sockets[0].getsockname()[:2]
        return host, port

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(lambda: _ClientProtocol(self), self.host, self.port)
        self._udp, _ = await loop.create_datagram_endpoint(
            asyncio.DatagramProtocol, local_addr=(self.host, 0)
        )
        self._advance()
        self._pacer = asyncio.create_task(self._pace())
        logger.info("QTM emulator: tcp://%s:%d at %g Hz", *self.address, self.rate_hz)

    async def close(self) -> None:
        if self._pacer is not None:
            self._pacer.cancel()
            self._pacer = None
        for client in list(self._clients):
            client.transport.close()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None
        if self._udp is not None:
            self._udp.close()
            self._udp = None

    async def __aenter__(self) -> QtmEmulator:
        await self.start()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    async def wait(self, max_frames: int | None = None) -> None:
        """Serve until ``frames`` ends, ``max_frames`` were produced or the task is cancelled."""
        self._limit = max_frames
        if self._pacer is not None:
            await self._pacer

    async def serve_forever(self, max_frames: int | None = None) -> None:
        await self.start()
        try:
            await self.wait(max_frames)
        finally:
            await self.close()

    # -- the measurement --------------------------------------------------------------------

    def _advance(self) -> bool:
        frame = next(self.frames, None)
        if frame is None:
            return False
        if self.current is not None:
            # the source's own gaps (dropped frames of a degradation profile) stay gaps
            previous = self.current.frame_number
            self.frame_number += max(1, frame.frame_number - previous)
        self.current = frame
        self._cache.clear()
        return True

    async def _pace(self) -> None:
        period_ns = wall_period_ns(self.rate_hz, self.time_scale)
        start = time.monotonic_ns()
        while self._limit is None or self.sent_frames < self._limit:
            self._broadcast()
            self.sent_frames += 1
            if not self._advance():
                return
            delay_ns = start + self.sent_frames * period_ns - time.monotonic_ns()
            await asyncio.sleep(max(delay_ns, 0) * 1e-9)

    def _component(self, name: str) -> Component:
        cached = self._cache.get(name)
        if cached is not None:
            return cached
        frame = self.current
        assert frame is not None
        component: Component
        if name == "6d":
            component = frame_to_six_d(frame)
        elif name == "6dres":
            component = frame_to_six_d(frame, residual_mm=RESIDUAL_MM)
        else:
            segments = frame_to_segments(
                frame, self.skeleton, self.segment_ids, local=name == "skeleton"
            )
            component = SkeletonComponent((segments,))
        self._cache[name] = component
        return component

    def data_packet(self, components: tuple[str, ...]) -> bytes:
        """The current frame with ``components``, encoded."""
        frame = self.current
        assert frame is not None
        packet = DataPacket(
            round(frame.source_time * 1e6),
            self.frame_number,
            tuple(self._component(name) for name in components),
        )
        return encode_data(packet)

    def _broadcast(self) -> None:
        encoded: dict[tuple[str, ...], bytes] = {}
        for client in list(self._clients):
            stream = client.stream
            if stream is None or self.sent_frames % self._divisor(stream):
                continue
            data = encoded.get(stream.components)
            if data is None:
                data = encoded[stream.components] = self.data_packet(stream.components)
            if stream.udp_target is not None:
                if self._udp is not None:
                    self._udp.sendto(data, stream.udp_target)
            elif client.transport.get_write_buffer_size() > MAX_CLIENT_BUFFER:
                client.skipped += 1  # a slow reader: it will see a frame-number gap
            else:
                client.transport.write(data)

    def _divisor(self, stream: StreamRequest) -> int:
        if stream.frequency_hz is not None:
            return max(1, round(self.rate_hz / stream.frequency_hz))
        return stream.divisor

    # -- commands ---------------------------------------------------------------------------

    def _on_command(self, client: _Client, packet_type: int, body: bytes) -> None:
        try:
            text = decode_text(body)
            if packet_type == PacketType.XML:
                raise CommandRefused("Setting parameters is not supported by the emulator")
            reply = self._answer(client, text)
        except CommandRefused as refusal:
            reply = encode_text(PacketType.ERROR, str(refusal))
        except QtmDecodeError as exc:
            reply = encode_text(PacketType.ERROR, f"Parse error: {exc}")
        if reply:
            client.transport.write(reply)

    def _answer(self, client: _Client, text: str) -> bytes | None:
        self.commands.append(text)
        original = text.strip().split()
        words = [word.lower() for word in original]
        if not words:
            raise CommandRefused("Parse error")
        command, arguments = words[0], words[1:]
        if command in CAPTURE_COMMANDS:
            return self._capture_command(client, command, original[1:])
        if command == "version":
            if not arguments:
                return encode_text(PacketType.COMMAND, "Version is {}.{}".format(*client.version))
            version = parse_version(arguments[0])
            if not OLDEST_VERSION <= version <= NEWEST_VERSION:
                raise CommandRefused("Version NOT supported")
            client.version = version
            return encode_text(PacketType.COMMAND, "Version set to {}.{}".format(*version))
        if command == "qtmversion":
            return encode_text(PacketType.COMMAND, QTM_VERSION_TEXT)
        if command == "byteorder":
            return encode_text(PacketType.COMMAND, "Byte order is little endian")
        if command == "getstate":
            return encode_event(QtmEvent.CONNECTED)
        if command == "takecontrol":
            given = original[1] if len(original) > 1 else ""
            if self.password and given != self.password:
                raise CommandRefused("Wrong or missing password")
            master = self._master
            if master is not None and master is not client and master in self._clients:
                raise CommandRefused("Another client is already master")
            self._master = client
            return encode_text(PacketType.COMMAND, "You are now master")
        if command == "releasecontrol":
            if self._master is client:
                self._master = None
            return encode_text(PacketType.COMMAND, "You are now a regular client")
        if command == "getparameters":
            return encode_text(PacketType.XML, self._parameters(arguments or ["all"]))
        if command == "getcurrentframe":
            request = parse_stream_request(["allframes", *arguments], client.peer[0])
            return self.data_packet(request.components)
        if command == "streamframes":
            if arguments == ["stop"]:
                client.stream = None
                return None
            client.stream = parse_stream_request(arguments, client.peer[0])
            return None
        raise CommandRefused("Parse error")

    def _event(self, event: QtmEvent) -> None:
        packet = encode_event(event)
        for other in self._clients:
            other.transport.write(packet)

    def _capture_command(self, client: _Client, command: str, arguments: list[str]) -> bytes:
        if self._master is not client:
            raise CommandRefused("You must be master to issue this command")
        if command == "new":
            if self.measurement == "preview":
                return encode_text(PacketType.COMMAND, "Already connected")
            if self.measurement == "capturing":
                raise CommandRefused("Measurement is already running")
            self.measurement = "preview"
            self._event(QtmEvent.CONNECTED)
            return encode_text(PacketType.COMMAND, "Creating new connection")
        if command == "start":
            if self.measurement != "preview":
                raise CommandRefused(
                    "Measurement is already running"
                    if self.measurement == "capturing"
                    else "Not connected: send New first"
                )
            self.measurement = "capturing"
            self.captures.append(EmulatedCapture(self.frame_number))
            self._event(QtmEvent.CAPTURE_STARTED)
            return encode_text(PacketType.COMMAND, "Starting measurement")
        if command == "stop":
            if self.measurement != "capturing":
                raise CommandRefused("No measurement is running")
            self.measurement = "stopped"
            self.captures[-1].last_frame = self.frame_number
            self._event(QtmEvent.CAPTURE_STOPPED)
            return encode_text(PacketType.COMMAND, "Stopping measurement")
        # save <name> [overwrite]
        if not arguments:
            raise CommandRefused("Save needs a file name")
        if self.measurement != "stopped" or not self.captures:
            raise CommandRefused("No measurement to save")
        overwrite = len(arguments) > 1 and arguments[-1].lower() == "overwrite"
        name = " ".join(arguments[:-1] if overwrite else arguments)
        saved = {c.saved_as for c in self.captures}
        if name in saved and not overwrite:
            raise CommandRefused(f"Measurement {name} already exists")
        self.captures[-1].saved_as = name
        self._event(QtmEvent.CAPTURE_SAVED)
        return encode_text(PacketType.COMMAND, "Measurement saved")

    def _parameters(self, sections: list[str]) -> str:
        unknown = [s for s in sections if s not in PARAMETER_SECTIONS]
        if unknown:
            raise CommandRefused(f"GetParameters: no such parameters {' '.join(unknown)!r}")
        wanted = {"general", "6d", "skeleton"} if "all" in sections else set(sections)
        definition = self.definition
        if "skeleton:global" in wanted:
            wanted.add("skeleton")
            definition = definition.in_lab_frame()
        return parameters_xml(
            frequency_hz=self.rate_hz,
            body_names=self.skeleton.names,
            skeletons=(definition,),
            sections=tuple(wanted),
        )
