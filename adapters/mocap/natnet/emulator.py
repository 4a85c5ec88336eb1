"""An emulated Motive: a NatNet server on real UDP sockets streaming any skeleton's Frames.

Command channel (default port 1510) answers NAT_CONNECT / NAT_DISCOVERY with server info,
NAT_REQUEST_MODELDEF with the skeleton and marker set, NAT_REQUEST commands (``FrameRate``,
``Bitstream[,X.Y]``, ``TimelinePlay``/``TimelineStop``, ``SetRecordTakeName,<name>``,
``StartRecording``/``StopRecording``, ``SetPlaybackCurrentFrame,N``,
``AnalogSamplesPerMocapFrame``), keep-alives and clock-sync
echoes. Frames go to the multicast group on the data port, or in unicast to every client that
connected (from the command port, to the address the client's command came from) until it has
been silent for :data:`UNICAST_CLIENT_TIMEOUT_S`.

Each frame carries the skeleton (bone ids ``skeleton_id << 16 | bone_id``) and one labeled
marker at every joint centre (model id = skeleton id), converted from the canonical Z-up frame
to Motive's Y-up axes (see :mod:`.axes`). Emulator choices not fixed by the protocol: unknown
command strings get an int32 ``-1`` response, unknown message ids NAT_UNRECOGNIZED_REQUEST, the
high-resolution clock runs at 10 MHz, every command string received is kept in ``commands`` and
every recording in ``takes`` (name, first and last frame sent while recording), and the camera
timestamps are set a fixed pipeline delay before transmit
(:data:`EMULATED_EXPOSURE_TO_TRANSMIT_S`, :data:`EMULATED_RECEIVE_TO_TRANSMIT_S`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self

import numpy as np

from mocapbench.adapters.mocap.pacing import check_time_scale
from mocapbench.motion import Frame, Skeleton

from . import codec
from .axes import points_z_up_to_y_up, quats_z_up_to_y_up
from .codec import (
    Bare,
    EchoRequest,
    EchoResponse,
    FrameOfData,
    MarkerSetData,
    MarkerSetDescription,
    MessageId,
    ModelDefinitions,
    NatNetError,
    Request,
    Response,
    RigidBodyDescription,
    SenderInfo,
    ServerInfo,
    SkeletonData,
    SkeletonDescription,
    Version,
)

logger = logging.getLogger(__name__)

DEFAULT_COMMAND_PORT = 1510
DEFAULT_DATA_PORT = 1511
DEFAULT_MULTICAST_GROUP = "239.255.42.99"
DEFAULT_BITSTREAM = Version(4, 1)
CLOCK_FREQUENCY = 10_000_000
EMULATED_EXPOSURE_TO_TRANSMIT_S = 0.0040
EMULATED_RECEIVE_TO_TRANSMIT_S = 0.0006
UNICAST_CLIENT_TIMEOUT_S = 10.0
#: Motive version that goes with each bitstream (protocols.md version map)
MOTIVE_VERSION = {2: (1, 10, 0, 0), 3: (2, 3, 0, 0), 4: (3, 1, 0, 0)}

Address = tuple[str, int]


def server_ticks(frequency: int = CLOCK_FREQUENCY) -> int:
    """The emulated high-resolution clock: host monotonic time in ticks of ``frequency``."""
    return time.monotonic_ns() * frequency // 1_000_000_000


class _CommandProtocol(asyncio.DatagramProtocol):
    def __init__(self, server: NatNetEmulator) -> None:
        self.server = server

    def datagram_received(self, data: bytes, addr: Address) -> None:
        self.server._on_command(data, addr)

    def error_received(self, exc: Exception) -> None:
        logger.debug("command socket error: %s", exc)


class NatNetEmulator:
    """``async with NatNetEmulator(skeleton, frames) as server: await server.serve_forever()``.

    ``frames`` yields Frames of ``skeleton`` (global poses, canonical Z-up, metres); each is
    sent at ``frame_number / rate_hz`` on an absolute schedule (a late frame is sent at
    once, never skipped; numbers the source skipped leave gaps in time too). Port 0 binds a
    free port; the bound ports are ``command_port`` and ``data_port`` after start.
    ``on_frame_sent(frame_number, monotonic_ns)`` is called after each frame leaves
    (benchmarks measure latency with it). ``time_scale`` k sends frame n at wall offset
    n / (rate_hz * k); frame numbers, timestamps and ``FrameRate`` stay those of the nominal
    rate (session time). The high-resolution clock (camera and transmit ticks, echo replies)
    stays the host's monotonic clock: it measures latency, which is wall time.
    """

    def __init__(
        self,
        skeleton: Skeleton,
        frames: Iterable[Frame],
        *,
        bitstream: Version | str = DEFAULT_BITSTREAM,
        rate_hz: float = 120.0,
        host: str = "127.0.0.1",
        command_port: int = DEFAULT_COMMAND_PORT,
        data_port: int = DEFAULT_DATA_PORT,
        multicast_group: str | None = DEFAULT_MULTICAST_GROUP,
        skeleton_name: str = "Walker",
        skeleton_id: int = 1,
        app_name: str = "Motive",
        on_frame_sent: Callable[[int, int], None] | None = None,
        time_scale: float = 1.0,
    ) -> None:
        self.bitstream = Version.parse(bitstream) if isinstance(bitstream, str) else bitstream
        codec.frame_layout(self.bitstream)  # rejects versions the codec cannot write
        if rate_hz <= 0:
            raise NatNetError(f"frame rate must be positive, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.time_scale = check_time_scale(time_scale, NatNetError, "NatNet emulator")
        self.host = host
        self.command_port = command_port
        self.data_port = data_port
        self.multicast_group = multicast_group
        self.app_name = app_name
        self.on_frame_sent = on_frame_sent
        self.frames_sent = 0
        self.send_errors = 0
        self.playing = True
        self.recording = False
        self.record_take_name = "Take"
        self.commands: list[str] = []
        self.takes: list[EmulatedTake] = []
        self.unicast_clients: dict[Address, float] = {}
        self._frames: Iterator[Frame] = iter(frames)
        self._models_changed_frames = 0
        self._command_transport: asyncio.DatagramTransport | None = None
        self._data_socket: socket.socket | None = None
        self._stream_task: asyncio.Task[None] | None = None
        self._stopped = asyncio.Event()
        self.set_skeleton(skeleton, skeleton_name, skeleton_id)

    # -- models -------------------------------------------------------------------------------
    def set_skeleton(self, skeleton: Skeleton, name: str, skeleton_id: int = 1) -> None:
        """Describe (another) skeleton; frames flag ``tracked_models_changed`` for a while."""
        self.skeleton = skeleton
        self.skeleton_name = name
        self.skeleton_id = skeleton_id
        n = skeleton.n_joints
        self._bone_ids = (skeleton_id << 16) | np.arange(1, n + 1)
        self._marker_ids = np.arange(1, n + 1)
        offsets = points_z_up_to_y_up(skeleton.offsets)
        bones = tuple(
            RigidBodyDescription(
                joint, j + 1, skeleton.parents[j] + 1, (float(x), float(y), float(z))
            )
            for j, (joint, (x, y, z)) in enumerate(zip(skeleton.names, offsets, strict=True))
        )
        self.model_definitions = ModelDefinitions(
            (
                MarkerSetDescription(name, tuple(f"{name}_{joint}" for joint in skeleton.names)),
                SkeletonDescription(name, skeleton_id, bones),
            )
        )
        if self.frames_sent:
            self._models_changed_frames = 3  # a lost datagram must not hide the change

    # -- lifecycle ----------------------------------------------------------------------------
    async def __aenter__(self) -> Self:
        await self.start()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.stop()

    async def start(self) -> None:
        """Bind the sockets and start streaming (a second call does nothing)."""
        if self._command_transport is not None:
            return
        loop = asyncio.get_running_loop()
        command_socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        command_socket.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        command_socket.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        command_socket.bind((self.host, self.command_port))
        self.command_port = command_socket.getsockname()[1]
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _CommandProtocol(self), sock=command_socket
        )
        self._command_transport = transport
        if self.multicast_group is not None:
            self._data_socket = self._open_multicast_sender()
            if self.data_port == 0:
                self.data_port = _free_udp_port(self.host)
        self._stream_task = asyncio.create_task(self._stream(), name="natnet-emulator-stream")
        logger.info(
            "NatNet emulator: bitstream %s, %g Hz, commands on %s:%d, data %s",
            self.bitstream,
            self.rate_hz,
            self.host,
            self.command_port,
            f"multicast {self.multicast_group}:{self.data_port}"
            if self.multicast_group
            else "unicast",
        )

    def _open_multicast_sender(self) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        interface = "0.0.0.0" if self.host in ("", "0.0.0.0") else self.host
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(interface))
        sock.setblocking(False)
        return sock

    async def stop(self) -> None:
        if self._stream_task is not None:
            self._stream_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._stream_task
            self._stream_task = None
        if self._command_transport is not None:
            self._command_transport.close()
            self._command_transport = None
        if self._data_socket is not None:
            self._data_socket.close()
            self._data_socket = None
        self._stopped.set()

    async def serve_forever(self) -> None:
        """Until :meth:`stop`, or until the frame source ends (re-raising its error)."""
        if self._stream_task is not None:
            await asyncio.wait(
                [self._stream_task, asyncio.ensure_future(self._stopped.wait())],
                return_when=asyncio.FIRST_COMPLETED,
            )
            if self._stream_task is not None and self._stream_task.done():
                self._stream_task.result()
        else:
            await self._stopped.wait()

    # -- streaming ----------------------------------------------------------------------------
    async def _stream(self) -> None:
        # Each frame is due at its own frame number's time, so a frame the source dropped
        # leaves a gap in time as well as in numbering; a late frame goes out at once.
        loop = asyncio.get_running_loop()
        period = 1.0 / (self.rate_hz * self.time_scale)  # wall seconds per frame
        origin: tuple[float, int] | None = None  # (loop time, frame number) of the schedule
        last = 0
        while True:
            if not self.playing:
                origin = None
                await asyncio.sleep(period)
                continue
            try:
                frame = next(self._frames)
            except StopIteration:
                logger.info("NatNet emulator: frame source ended after %d", self.frames_sent)
                return
            number = frame.frame_number
            if origin is None or not 0 < number - last <= self.rate_hz:  # start or jump
                origin = (loop.time(), number)
            last = number
            delay = origin[0] + (number - origin[1]) * period - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            if len(frame.position) != self.skeleton.n_joints:  # fetched before set_skeleton
                logger.debug("NatNet emulator: frame %d does not fit the skeleton", number)
                continue
            self._send_frame(frame)
            if delay <= 0:
                await asyncio.sleep(0)  # let commands through even when behind

    def frame_of_data(self, frame: Frame, transmit_ticks: int) -> FrameOfData:
        """The NatNet frame that carries ``frame`` (Motive axes, bones and joint markers)."""
        positions = points_z_up_to_y_up(frame.position)
        rotations = quats_z_up_to_y_up(frame.orientation)
        valid = np.asarray(frame.valid, dtype=bool)
        bones = codec.rigid_body_records(
            self._bone_ids, positions, rotations, 0.0002, valid.astype(np.uint16)
        )
        solved = codec.MODEL_SOLVED | codec.HAS_MODEL
        markers = codec.labeled_marker_records(
            np.full(len(valid), self.skeleton_id),
            self._marker_ids,
            positions,
            0.014,
            np.where(valid, solved, codec.OCCLUDED | codec.HAS_MODEL),
            np.where(valid, 0.0002, 0.0),
        )
        params = codec.IS_RECORDING if self.recording else 0
        if self._models_changed_frames:
            self._models_changed_frames -= 1
            params |= codec.TRACKED_MODELS_CHANGED
        f = CLOCK_FREQUENCY
        return FrameOfData(
            frame_number=frame.frame_number,
            marker_sets=[MarkerSetData(self.skeleton_name, positions.astype(np.float32))],
            skeletons=[SkeletonData(self.skeleton_id, bones)],
            labeled_markers=markers,
            timestamp=frame.source_time,
            camera_mid_exposure=transmit_ticks - int(EMULATED_EXPOSURE_TO_TRANSMIT_S * f),
            camera_data_received=transmit_ticks - int(EMULATED_RECEIVE_TO_TRANSMIT_S * f),
            transmit_timestamp=transmit_ticks,
            precision_timestamp_seconds=0,  # no PTP clock
            precision_timestamp_fraction=0,
            params=params,
        )

    def _send_frame(self, frame: Frame) -> None:
        datagram = codec.encode(self.frame_of_data(frame, server_ticks()), self.bitstream)
        if self._data_socket is not None and self.multicast_group is not None:
            try:
                self._data_socket.sendto(datagram, (self.multicast_group, self.data_port))
            except OSError as exc:  # e.g. no multicast route: say it once, keep serving
                self.send_errors += 1
                log = logger.warning if self.send_errors == 1 else logger.debug
                log("NatNet emulator: multicast send failed: %s", exc)
        if self.unicast_clients and self._command_transport is not None:
            now = time.monotonic()
            for address, last_seen in list(self.unicast_clients.items()):
                if now - last_seen > UNICAST_CLIENT_TIMEOUT_S:
                    logger.info("NatNet emulator: unicast client %s timed out", address)
                    del self.unicast_clients[address]
                else:
                    self._command_transport.sendto(datagram, address)
        self.frames_sent += 1
        if self.on_frame_sent is not None:
            self.on_frame_sent(frame.frame_number, time.monotonic_ns())

    # -- commands -----------------------------------------------------------------------------
    def server_info(self) -> ServerInfo:
        return ServerInfo(
            self.app_name,
            MOTIVE_VERSION.get(self.bitstream.major, (3, 1, 0, 0)),
            self.bitstream,
            CLOCK_FREQUENCY,
            self.data_port,
            self.multicast_group is not None,
            self.multicast_group or "0.0.0.0",
        )

    def _reply(self, message: codec.Message, addr: Address) -> None:
        if self._command_transport is not None:
            self._command_transport.sendto(codec.encode(message, self.bitstream), addr)

    def _on_command(self, data: bytes, addr: Address) -> None:
        try:
            message = codec.decode(data, self.bitstream)
        except NatNetError as exc:
            logger.debug("NatNet emulator: malformed command from %s: %s", addr, exc)
            return
        if addr in self.unicast_clients:
            self.unicast_clients[addr] = time.monotonic()
        reply = self._answer(message, addr)
        if reply is not None:
            self._reply(reply, addr)

    def _answer(self, message: codec.Message, addr: Address) -> codec.Message | None:
        if isinstance(message, SenderInfo):
            if message.message_id == MessageId.CONNECT and self.multicast_group is None:
                self.unicast_clients[addr] = time.monotonic()
            return self.server_info()
        if isinstance(message, Request):
            return self._run_command(message.command, addr)
        if isinstance(message, EchoRequest):
            return EchoResponse(message.client_timestamp, server_ticks())
        if isinstance(message, Bare):
            if message.message_id == MessageId.REQUEST_MODELDEF:
                return self.model_definitions
            if message.message_id == MessageId.DISCONNECT:
                self.unicast_clients.pop(addr, None)
                return None
            if message.message_id == MessageId.KEEPALIVE:
                return None
        return Bare(MessageId.UNRECOGNIZED_REQUEST)

    def _start_recording(self) -> None:
        if not self.recording:
            self.recording = True
            self.takes.append(EmulatedTake(self.record_take_name, self.frames_sent))

    def _stop_recording(self) -> None:
        if self.recording:
            self.recording = False
            self.takes[-1].last_frame = self.frames_sent

    def _run_command(self, command: str, addr: Address) -> Response:
        self.commands.append(command)
        name, _, argument = command.partition(",")
        if name == "FrameRate":
            return Response.of_float(self.rate_hz)
        if name == "Bitstream":
            if not argument:
                return Response.of_text(f"Bitstream,{self.bitstream}")
            if self.multicast_group is not None or self.bitstream.major < 4:
                return Response.of_int(-1)  # Motive changes it only for unicast 4.x servers
            try:
                version = Version.parse(argument)
                codec.frame_layout(version)
            except NatNetError:
                return Response.of_int(-1)
            self.bitstream = version
            return Response.of_int(0)
        if name == "SetRecordTakeName":
            if not argument.strip():
                return Response.of_int(-1)
            self.record_take_name = argument.strip()
            return Response.of_int(0)
        simple: dict[str, Callable[[], Any]] = {
            "TimelinePlay": lambda: setattr(self, "playing", True),
            "TimelineStop": lambda: setattr(self, "playing", False),
            "StartRecording": self._start_recording,
            "StopRecording": self._stop_recording,
            "SetPlaybackCurrentFrame": lambda: None,
        }
        if name in simple:
            simple[name]()
            return Response.of_int(0)
        if name == "AnalogSamplesPerMocapFrame":
            return Response.of_int(0)  # no analog devices
        return Response.of_int(-1)


@dataclass
class EmulatedTake:
    """One recording the emulated Motive made: its name and the frames sent meanwhile."""

    name: str
    first_frame: int
    last_frame: int | None = None  # None: still recording


def _free_udp_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind((host if host else "0.0.0.0", 0))
        return int(probe.getsockname()[1])
