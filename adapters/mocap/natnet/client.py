"""NatNet client: an asyncio :class:`MocapSource` (registry name ``natnet``).

Connects on the command channel (NAT_CONNECT -> server info gives the bitstream version, clock
frequency and, from 3.0 on, the data port and multicast group), fetches the model definitions
and turns one skeleton's bones into Frames in the canonical Z-up frame, with the hierarchy from
the skeleton description. Data arrive by multicast (the group joined on ``local_address``) or,
in unicast, on the command socket, kept alive with NAT_KEEPALIVE. Clock-sync echoes estimate
the server-to-host clock offset, so the latency of a frame is host receive time minus the
camera mid-exposure time on the host clock; without echoes it falls back to the server-side
part (transmit - mid-exposure). A frame whose ``tracked_models_changed`` flag is set makes the
client re-request the model definitions. Malformed datagrams are counted and skipped.

A server that restarts forgets its unicast clients and may come back with another bitstream:
after ``resubscribe_after_s`` without a frame the client sends NAT_CONNECT again (each try
resending it every ``RESUBSCRIBE_RESEND_S`` for a second, the tries backing off to
``max_resubscribe_s``) until the server answers, then reads its server info (a new bitstream
version is taken at once, before its frames are decoded, and noted), fetches the model
definitions again and expects a new frame numbering. In multicast the frames of a restarted
server come back by themselves, possibly before it answers: frame datagrams that arrive while
a server that went away has not answered yet are held (up to ``HOLD_UNANSWERED_S``), the
server is asked at once, and they are decoded with the version it answers.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import socket
import sys
import time
from collections.abc import Callable
from typing import Any, Literal, TypeVar

import numpy as np

from mocapbench.adapters.mocap.source import (
    MocapSource,
    SourceError,
    StreamHealth,
    TakeControlError,
    register_source,
)
from mocapbench.adapters.mocap.udp_source import DatagramReader
from mocapbench.adapters.net import socket_drop_counter
from mocapbench.motion import Frame, Skeleton

from . import codec
from .axes import points_y_up_to_z_up, quats_y_up_to_z_up
from .codec import (
    Bare,
    EchoRequest,
    EchoResponse,
    FrameOfData,
    MessageId,
    ModelDefinitions,
    NatNetError,
    Request,
    Response,
    SenderInfo,
    ServerInfo,
    SkeletonDescription,
    Version,
)

logger = logging.getLogger(__name__)

DEFAULT_MULTICAST_GROUP = "239.255.42.99"
CLIENT_NATNET_VERSION = (4, 1, 0, 0)
_CLOCK_SAMPLES = 16
#: frame datagrams of a server that went away and has not answered again are held this long
#: (wall seconds) for its server info, then decoded with the version known before
HOLD_UNANSWERED_S = 1.0
#: and at most this many
HOLD_UNANSWERED_MAX = 8192
#: while a server that went away does not answer, NAT_CONNECT is sent again this often
RESUBSCRIBE_RESEND_S = 0.25

Address = tuple[str, int]
_T = TypeVar("_T")


_FRAME_ID = int(MessageId.FRAMEOFDATA).to_bytes(2, "little")


def is_data_datagram(data: bytes) -> bool:
    """Frame data (NAT_FRAMEOFDATA), or too short to say what it is (malformed data)."""
    return len(data) < 4 or data[:2] == _FRAME_ID


def skeleton_from_description(desc: SkeletonDescription) -> tuple[Skeleton, list[int]]:
    """A canonical Skeleton (Z up) from a NatNet skeleton description, and its bone ids.

    Bones keep the server's order, moved only where a child came before its parent; a bone
    whose parent id names no bone is the root.
    """
    by_id = {bone.id: bone for bone in desc.bones}
    if len(by_id) != len(desc.bones):
        raise SourceError(f"skeleton {desc.name!r} repeats a bone id")
    roots = [b for b in desc.bones if b.parent_id not in by_id]
    if len(roots) != 1:
        raise SourceError(f"skeleton {desc.name!r} has {len(roots)} root bones, expected 1")
    # keep the server's order where it already lists parents first; else the fewest moves
    order: list[int] = []
    placed: set[int] = set()
    remaining = [b for b in desc.bones]
    while remaining:
        ready = [b for b in remaining if b is roots[0] or b.parent_id in placed]
        if not ready:
            raise SourceError(f"skeleton {desc.name!r} has bones outside its hierarchy (a cycle)")
        first = ready[0]
        order.append(first.id)
        placed.add(first.id)
        remaining.remove(first)
    index = {bone_id: i for i, bone_id in enumerate(order)}
    names = tuple(by_id[b].name for b in order)
    parents = tuple(-1 if i == 0 else index[by_id[b].parent_id] for i, b in enumerate(order))
    offsets = points_y_up_to_z_up(np.array([by_id[b].offset for b in order], dtype=np.float64))
    return Skeleton(names, parents, offsets), order


class NatNetStreamHealth(StreamHealth):
    """Stream health that follows a restart of the frame numbering.

    Motive restarts its frame numbers when a looped take starts over or Motive restarts; a
    jump back by more than ``RESTART_JUMP`` frames starts a new segment (the base class's
    rule), and ``restarts`` counts them.
    """

    @property
    def restarts(self) -> int:
        return max(0, self.segments - 1)


class NatNetSource(MocapSource):
    """Frames of one skeleton from a Motive (or emulated) NatNet server.

    ``multicast=None`` follows the server info (3.0+), else multicast on ``multicast_group``;
    ``bitstream`` asks a unicast 4.x server to switch versions; ``up_axis`` is Motive's
    streaming up axis (``y`` by default, ``z`` if Motive is set to stream Z up).
    ``rate_hz`` is the nominal frame rate: the option, else the server's answer to
    ``FrameRate`` asked once on connect (None if it does not answer within a second).
    """

    name = "natnet"
    label = "NatNet"

    def __init__(
        self,
        server: str = "127.0.0.1",
        *,
        local_address: str = "127.0.0.1",
        command_port: int = 1510,
        data_port: int | None = None,
        multicast: bool | None = None,
        multicast_group: str | None = None,
        skeleton: str | None = None,
        bitstream: Version | str | None = None,
        up_axis: Literal["y", "z"] = "y",
        timeout_s: float = 3.0,
        keepalive_interval_s: float = 1.0,
        clock_sync_interval_s: float = 1.0,
        queue_size: int = 4096,
        rate_hz: float | None = None,
        resubscribe_after_s: float = 1.0,
        max_resubscribe_s: float = 2.0,
    ) -> None:
        health = NatNetStreamHealth()
        super().__init__(queue_size=queue_size, health=health)
        self.health: NatNetStreamHealth = health
        if rate_hz is not None and not rate_hz > 0:
            raise SourceError(f"NatNet: rate_hz must be positive, got {rate_hz!r}")
        self.rate_hz = rate_hz
        self.server = server
        self.local_address = local_address
        self.command_port = command_port
        self.data_port = data_port
        self.multicast = multicast
        self.multicast_group = multicast_group
        self.skeleton_name = skeleton
        self.requested_bitstream = (
            Version.parse(bitstream) if isinstance(bitstream, str) else bitstream
        )
        if up_axis not in ("y", "z"):
            raise SourceError(f"up_axis must be 'y' or 'z', got {up_axis!r}")
        self.up_axis = up_axis
        self.timeout_s = timeout_s
        self.keepalive_interval_s = keepalive_interval_s
        self.clock_sync_interval_s = clock_sync_interval_s
        if not (resubscribe_after_s > 0 and max_resubscribe_s > 0):
            raise SourceError("NatNet: resubscribe_after_s and max_resubscribe_s must be > 0")
        self.resubscribe_after_s = resubscribe_after_s
        self.max_resubscribe_s = max_resubscribe_s
        #: how often the server answered a NAT_CONNECT sent after a silence
        self.resubscribes = 0
        #: bitstream versions the server changed to after a restart, in order
        self.version_changes: list[tuple[Version, Version]] = []
        #: a NAT_CONNECT after a silence went unanswered: the server went away
        self._server_gone = False
        self._held: list[tuple[bytes, int]] = []  # frame datagrams waiting for its answer
        self._held_since: float | None = None
        self._poke = asyncio.Event()  # a frame came from a server that went away: ask now
        self._last_frame_ns: int | None = None  # the newest frame datagram's receive time
        self.server_info: ServerInfo | None = None
        self.version: Version | None = None
        self.model_definitions: ModelDefinitions | None = None
        self.skeleton_id: int | None = None
        self.frames_without_skeleton = 0
        self.clock_offset_ns: int | None = None  # server clock minus host clock
        self._drop_counters: list[Callable[[], int]] = []
        self._command: DatagramReader | None = None
        self._data: DatagramReader | None = None
        self._server_info_future: asyncio.Future[ServerInfo] | None = None
        self._models_future: asyncio.Future[ModelDefinitions] | None = None
        self._responses: collections.deque[asyncio.Future[Response]] = collections.deque()
        self._clock_samples: collections.deque[tuple[int, int]] = collections.deque(
            maxlen=_CLOCK_SAMPLES
        )
        self._echo_sent: dict[int, int] = {}
        self._tasks: list[asyncio.Task[None]] = []
        self._bone_order: np.ndarray | None = None
        self._bone_lookup: dict[int, int] = {}
        self._ids_in_order: set[bytes] = set()
        #: frames of the current read, waiting to be converted together
        self._pending: list[tuple[FrameOfData, codec.Records, int]] = []
        self._closed = False

    # -- MocapSource ------------------------------------------------------------------------

    async def _connect(self) -> None:
        command_socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        command_socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        try:
            command_socket.bind((self.local_address, 0))
        except OSError as exc:
            command_socket.close()
            raise SourceError(
                f"cannot open a NatNet socket on {self.local_address}: {exc}"
            ) from None
        self._command = DatagramReader(
            command_socket, self._on_command_datagram, self.label, on_drained=self._convert_pending
        )
        self._command.start()
        self._watch_socket_drops(command_socket)  # unicast frames come on it
        try:
            await self._handshake()
        except BaseException:
            await self._close()
            raise

    async def _handshake(self) -> None:
        loop = asyncio.get_running_loop()
        self._server_info_future = loop.create_future()
        hello = SenderInfo(MessageId.CONNECT, "mocapbench", (0, 1, 0, 0), CLIENT_NATNET_VERSION)
        info = await self._ask(hello, self._server_info_future, "server info")
        self.server_info = info
        self.version = info.natnet_version
        logger.info("NatNet: %s %s, bitstream %s", info.app_name, info.app_version, self.version)
        if self.multicast is None:
            self.multicast = True if info.is_multicast is None else info.is_multicast
        if self.multicast:
            await self._join_multicast(info)
        if self.requested_bitstream is not None and self.requested_bitstream != self.version:
            await self._switch_bitstream(self.requested_bitstream)
        if not self.multicast:
            self._tasks.append(asyncio.create_task(self._keepalive_loop()))
        if info.clock_frequency:
            self._tasks.append(asyncio.create_task(self._clock_sync_loop()))
        models = await self.request_model_definitions()
        self._use_models(models)
        if self.rate_hz is None:
            self.rate_hz = await self._ask_frame_rate()
        self._tasks.append(asyncio.create_task(self._resubscribe_loop()))

    async def _resubscribe_loop(self) -> None:
        """While no frame comes, ask the server again (a restarted one forgot this client).

        Waits use ``asyncio.timeout``, not ``asyncio.wait_for``: on Python 3.11 a wait_for
        whose wait ends as the task is cancelled can swallow the cancellation, and this loop
        then ran on while ``close`` waited for it (a session that never ended, seen under
        load)."""
        delay = self.resubscribe_after_s
        unanswered = 0
        told = False  # the operator was told about this silence
        while True:
            self._poke.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(min(0.25, self.resubscribe_after_s)):
                    await self._poke.wait()
            age = self.health.snapshot().age_s()
            if not self._server_gone and (age is None or age < self.resubscribe_after_s):
                delay, unanswered, told = self.resubscribe_after_s, 0, False
                continue
            age = age or 0.0
            sends = await self._resubscribe()
            answered = sends > 0
            if answered and not told:
                told = True
                if unanswered or sends > 1:
                    self.note(
                        f"NatNet: server {self.server}:{self.command_port} answers again "
                        f"(bitstream {self.version}) after {age:.1f} s without frames; "
                        "subscribed again"
                    )
                else:
                    self.note(
                        f"NatNet: server {self.server}:{self.command_port} answers but sent no "
                        f"frame for {age:.1f} s (is Motive's live streaming paused?)"
                    )
            unanswered = 0 if answered else unanswered + 1
            self._server_gone = not answered
            if not answered:
                self._poke.clear()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(delay):
                        await self._poke.wait()
            else:
                await asyncio.sleep(delay)
            delay = min(delay * 2, self.max_resubscribe_s)

    async def _resubscribe(self) -> int:
        """NAT_CONNECT (again every ``RESUBSCRIBE_RESEND_S`` for up to a second), then, when
        answered, the model definitions again; how many were sent before the answer (0: no
        answer; more than 1: the server was away when the first was sent)."""
        loop = asyncio.get_running_loop()
        self._server_info_future = loop.create_future()
        hello = SenderInfo(MessageId.CONNECT, "mocapbench", (0, 1, 0, 0), CLIENT_NATNET_VERSION)
        self._server_gone = True  # until it answers: its frames wait for its version
        self._send(hello)
        future = self._server_info_future
        sends, sent = 1, time.monotonic()
        deadline = sent + min(1.0, self.timeout_s)
        while not future.done():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return 0
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(min(0.1, remaining)):
                    await asyncio.shield(future)
            resend = time.monotonic() - sent >= RESUBSCRIBE_RESEND_S
            if (self._poke.is_set() or resend) and not future.done():
                self._poke.clear()  # its frames came, or a while passed: ask again now
                self._send(hello)
                sends += 1
                sent = time.monotonic()
        self.resubscribes += 1
        self.health.expect_restart()  # a restarted server numbers its frames anew
        try:
            if self.requested_bitstream is not None and self.requested_bitstream != self.version:
                await self._switch_bitstream(self.requested_bitstream)
            self._use_models(await self.request_model_definitions())
        except (SourceError, NatNetError) as exc:
            logger.warning("NatNet: after the server answered again: %s", exc)
        return sends

    def _server_answered(self, info: ServerInfo) -> None:
        """A server info after the handshake (a resubscription): a new bitstream is used at
        once, so the frames that follow it in the same read are decoded with it."""
        old = self.server_info
        self.server_info = info
        if old is not None and info.natnet_version != old.natnet_version:
            was, now = old.natnet_version, info.natnet_version
            self.version_changes.append((was, now))
            if self.requested_bitstream is None:
                self.version = now
            self.note(
                f"NatNet: server {self.server}:{self.command_port} came back with bitstream "
                f"{now} (was {was}; {info.app_name} {'.'.join(map(str, info.app_version))}): "
                f"frames are decoded as {self.version}"
            )
        self._release_held()

    def _release_held(self) -> None:
        """The frames held for a server's answer, decoded now (with what it answered)."""
        self._server_gone = False
        held, self._held, self._held_since = self._held, [], None
        for data, host_ns in held:
            self._on_datagram(data, host_ns, replay=True)
        self._convert_pending()

    async def _ask_frame_rate(self) -> float | None:
        try:
            rate = (await asyncio.wait_for(self.send_command("FrameRate"), 1.0)).as_float()
        except (TimeoutError, SourceError, NatNetError) as exc:
            logger.info("NatNet: frame rate unknown (%s)", exc or "no answer")
            return None
        return rate if rate > 0 else None

    async def _close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        if self._command is not None:
            if self.server_info is not None and not self.multicast:
                self._send(Bare(MessageId.DISCONNECT))
            self._command.close()
        if self._data is not None:
            self._data.close()
        for future in (self._server_info_future, self._models_future, *self._responses):
            if future is not None and not future.done():
                future.cancel()
        self._convert_pending()
        self.end_stream()

    # -- requests ---------------------------------------------------------------------------
    def _send(self, message: codec.Message) -> None:
        assert self._command is not None
        self._command.sendto(codec.encode(message, self.version), (self.server, self.command_port))

    async def _ask(self, message: codec.Message, future: asyncio.Future[_T], what: str) -> _T:
        # UDP may lose the request or the answer: resend a few times within the timeout
        attempts = 3
        for _ in range(attempts):
            self._send(message)
            try:
                return await asyncio.wait_for(
                    asyncio.shield(future), timeout=self.timeout_s / attempts
                )
            except TimeoutError:
                continue
        future.cancel()
        raise SourceError(
            f"no {what} from NatNet server {self.server}:{self.command_port} "
            f"within {self.timeout_s:g} s"
        )

    async def send_command(self, command: str) -> Response:
        """A NAT_REQUEST command string (``FrameRate``, ``TimelinePlay`` ...) and its reply."""
        future: asyncio.Future[Response] = asyncio.get_running_loop().create_future()
        self._responses.append(future)
        self._send(Request(command))
        try:
            return await asyncio.wait_for(future, self.timeout_s)
        except TimeoutError:
            raise SourceError(f"no response to NatNet command {command!r}") from None
        finally:
            if future in self._responses:
                self._responses.remove(future)

    async def frame_rate(self) -> float:
        return (await self.send_command("FrameRate")).as_float()

    @property
    def take_control(self) -> NatNetTakeControl:
        """Motive's take recording over NatNet commands (see :class:`NatNetTakeControl`)."""
        return NatNetTakeControl(self)

    async def request_model_definitions(self) -> ModelDefinitions:
        if self._models_future is None or self._models_future.done():
            self._models_future = asyncio.get_running_loop().create_future()
        return await self._ask(Bare(MessageId.REQUEST_MODELDEF), self._models_future, "models")

    async def _switch_bitstream(self, version: Version) -> None:
        if self.multicast or self.version is None or self.version.major < 4:
            raise SourceError("NatNet servers change the bitstream only for unicast 4.x clients")
        reply = await self.send_command(f"Bitstream,{version}")
        if reply.is_number and reply.as_int() != 0:
            raise SourceError(f"NatNet server refused bitstream {version}")
        self.version = version

    async def _join_multicast(self, info: ServerInfo) -> None:
        group = self.multicast_group or info.multicast_group or DEFAULT_MULTICAST_GROUP
        port = self.data_port or info.data_port or 1511
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        try:
            # binding the group address keeps other traffic to the port out (Linux, macOS)
            sock.bind((group if sys.platform != "win32" else "", port))
            membership = socket.inet_aton(group) + socket.inet_aton(self.local_address)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
        except OSError as exc:
            sock.close()
            raise SourceError(
                f"cannot join NatNet multicast {group}:{port} on {self.local_address}: {exc}"
            ) from None
        self.multicast_group, self.data_port = group, port
        self._data = DatagramReader(
            sock, self._on_data_datagram, self.label, on_drained=self._convert_pending
        )
        self._data.start()
        self._watch_socket_drops(sock)

    def _watch_socket_drops(self, sock: socket.socket) -> None:
        """Count what the kernel discards for ``sock`` in ``health`` (summed over sockets)."""
        counter = socket_drop_counter(sock)
        if counter is None:
            return
        counters = [*self._drop_counters, counter]
        self._drop_counters = counters
        self.health.socket_overflow_probe = lambda: sum(count() for count in counters)

    async def _keepalive_loop(self) -> None:
        while True:
            await asyncio.sleep(self.keepalive_interval_s)
            self._send(Bare(MessageId.KEEPALIVE))

    async def _clock_sync_loop(self) -> None:
        while True:
            sent = time.monotonic_ns()
            self._echo_sent[sent] = sent
            if len(self._echo_sent) > _CLOCK_SAMPLES:
                self._echo_sent.pop(next(iter(self._echo_sent)))
            self._send(EchoRequest(sent))
            await asyncio.sleep(self.clock_sync_interval_s)

    # -- receiving --------------------------------------------------------------------------
    # The raw tap gets every datagram of the multicast data socket and the frame datagrams (and
    # headerless scraps) of the command socket: the data, not the conversation.

    def _on_data_datagram(self, data: bytes, address: tuple[Any, ...], host_ns: int) -> None:
        if self.datagram_tap is not None and self._data is not None:
            self.tap_datagram(data, address, self._data.local)
        self._on_datagram(data, host_ns)

    def _on_command_datagram(self, data: bytes, address: tuple[Any, ...], host_ns: int) -> None:
        if self.datagram_tap is not None and self._command is not None and is_data_datagram(data):
            self.tap_datagram(data, address, self._command.local)
        self._on_datagram(data, host_ns)

    def _on_datagram(self, data: bytes, host_ns: int, replay: bool = False) -> None:
        try:
            message_id, payload = codec.split_header(data)
            if message_id == MessageId.FRAMEOFDATA:
                silence = self._after_silence(host_ns)
                if not replay and (self._server_gone or silence) and self._hold(data, host_ns):
                    return
                if self.version is not None:
                    self._on_frame(codec.decode_frame(payload, self.version), host_ns)
                return
            message = codec.decode(data, self.version)
        except NatNetError as exc:
            self.count_malformed(exc)
            return
        self._on_message(message, host_ns)

    def _after_silence(self, host_ns: int) -> bool:
        """The first frame after ``resubscribe_after_s`` without one: maybe a restarted server
        (of another version), whose frames come before the client asked it."""
        last, self._last_frame_ns = self._last_frame_ns, max(host_ns, self._last_frame_ns or 0)
        return last is not None and (host_ns - last) * 1e-9 > self.resubscribe_after_s

    def _hold(self, data: bytes, host_ns: int) -> bool:
        """Keep a frame of a server that went away until it says its version (True: held)."""
        now = time.monotonic()
        if self._held_since is None:
            self._held_since = now
            self._server_gone = True
            self._poke.set()  # ask it now, not at the next back-off
        elif now - self._held_since > HOLD_UNANSWERED_S or len(self._held) >= HOLD_UNANSWERED_MAX:
            logger.warning(
                "NatNet: the server sends frames but does not answer on its command port; "
                "decoding them as bitstream %s",
                self.version,
            )
            self._release_held()
            return False
        self._held.append((data, host_ns))
        return True

    def _on_message(self, message: codec.Message, host_ns: int) -> None:
        if isinstance(message, ServerInfo):
            if self.server_info is not None and self.skeleton is not None:
                self._server_answered(message)
            if self._server_info_future is not None and not self._server_info_future.done():
                self._server_info_future.set_result(message)
        elif isinstance(message, ModelDefinitions):
            if self._models_future is not None and not self._models_future.done():
                self._models_future.set_result(message)
            elif self.skeleton is not None:
                try:
                    self._use_models(message)
                except SourceError as exc:  # keep the old skeleton rather than stop
                    logger.warning("NatNet: new model definitions not used: %s", exc)
        elif isinstance(message, Response):
            while self._responses:
                future = self._responses.popleft()
                if not future.done():
                    future.set_result(message)
                    break
        elif isinstance(message, Bare) and message.message_id == MessageId.UNRECOGNIZED_REQUEST:
            while self._responses:
                future = self._responses.popleft()
                if not future.done():
                    future.set_exception(SourceError("NatNet server did not recognise a request"))
                    break
        elif isinstance(message, EchoResponse):
            self._on_echo(message, host_ns)

    def _on_echo(self, echo: EchoResponse, host_ns: int) -> None:
        sent = self._echo_sent.pop(echo.client_timestamp, None)
        if sent is None or self.server_info is None or not self.server_info.clock_frequency:
            return
        server_ns = echo.server_ticks * 1_000_000_000 // self.server_info.clock_frequency
        round_trip = host_ns - sent
        self._clock_samples.append((round_trip, server_ns - (sent + host_ns) // 2))
        # the sample with the shortest round trip has the least queueing asymmetry
        self.clock_offset_ns = min(self._clock_samples)[1]

    def _use_models(self, models: ModelDefinitions) -> None:
        skeletons = models.skeletons()
        if self.skeleton_name is not None:
            skeletons = [s for s in skeletons if s.name == self.skeleton_name]
        if not skeletons:
            wanted = f" named {self.skeleton_name!r}" if self.skeleton_name else ""
            raise SourceError(f"the NatNet server describes no skeleton{wanted}")
        desc = skeletons[0]
        skeleton, order = skeleton_from_description(desc)
        if self.up_axis == "z":  # offsets were converted as if Y up; undo
            skeleton = Skeleton(
                skeleton.names,
                skeleton.parents,
                np.array([by.offset for by in _bones_in(desc, order)], dtype=np.float64),
            )
        self.model_definitions = models
        self.skeleton = skeleton
        self.skeleton_id = desc.id
        self._bone_order = np.array(order)
        self._bone_lookup = {bone_id: i for i, bone_id in enumerate(order)}
        ids = np.array(order, dtype="<i4")
        # the bone ids of a frame that lists every bone in skeleton order, with or without the
        # skeleton id in the high bits: such a frame needs no reordering
        self._ids_in_order = {ids.tobytes(), ((desc.id << 16) | ids).astype("<i4").tobytes()}

    def _on_frame(self, frame: FrameOfData, host_ns: int) -> None:
        if frame.tracked_models_changed and (
            self._models_future is None or self._models_future.done()
        ):
            self._models_future = None  # the reply goes to _use_models
            self._send(Bare(MessageId.REQUEST_MODELDEF))
        bones = None
        for skeleton in frame.skeletons:
            if skeleton.id == self.skeleton_id:
                bones = skeleton.bones
                break
        if bones is None or self.skeleton is None or self._bone_order is None:
            self.frames_without_skeleton += 1
            return
        rows: codec.Records | None = bones
        if bones["id"].tobytes() not in self._ids_in_order:
            ids = bones["id"] & 0xFFFF  # bone ids travel as skeleton_id << 16 | bone_id
            rows = self._reorder(bones, ids, self.skeleton.n_joints)
        if rows is None:
            self.frames_without_skeleton += 1
            return
        if self._pending and len(rows) != len(self._pending[0][1]):
            self._convert_pending()  # the skeleton changed within one read
        self._pending.append((frame, rows, host_ns))

    def _convert_pending(self) -> None:
        """The frames of one read, converted to the canonical frame together (a few array
        operations per read instead of per frame) and delivered in arrival order."""
        pending, self._pending = self._pending, []
        if not pending:
            return
        if len(pending) == 1:
            rows = pending[0][1][None]
        else:  # joined as bytes: np.stack would promote the record fields frame by frame
            joined = b"".join([r.tobytes() for _, r, _ in pending])
            rows = np.frombuffer(joined, codec.RIGID_BODY_DTYPE).reshape(len(pending), -1)
        positions, rotations = rows["position"], rows["rotation"]
        if self.up_axis == "y":
            positions, rotations = points_y_up_to_z_up(positions), quats_y_up_to_z_up(rotations)
        else:
            positions, rotations = positions.astype(np.float64), rotations.astype(np.float64)
        if self.version is not None and self.version < (2, 6):
            valid = np.ones(rows.shape, dtype=bool)  # no tracking flag before 2.6
        else:
            valid = (rows["params"] & codec.TRACKING_VALID) != 0
        for k, (frame, _, host_ns) in enumerate(pending):
            item = Frame(
                frame.frame_number, frame.timestamp, host_ns, positions[k], rotations[k], valid[k]
            )
            self.deliver(item, self._latency_s(frame, host_ns))

    def _reorder(self, bones: codec.Records, ids: np.ndarray, n: int) -> codec.Records | None:
        """Bones in skeleton order when the server sent them in another order or incomplete."""
        rows = np.zeros(n, codec.RIGID_BODY_DTYPE)  # missing bones stay invalid (params 0)
        found = False
        for k, bone_id in enumerate(ids.tolist()):
            j = self._bone_lookup.get(bone_id)
            if j is not None:
                rows[j] = bones[k]
                found = True
        return rows if found else None

    def _latency_s(self, frame: FrameOfData, host_ns: int) -> float | None:
        info = self.server_info
        if info is None or not info.clock_frequency or frame.camera_mid_exposure is None:
            return None
        freq = info.clock_frequency
        if self.clock_offset_ns is not None:
            exposure_host_ns = (
                frame.camera_mid_exposure * 1_000_000_000 // freq - self.clock_offset_ns
            )
            return (host_ns - exposure_host_ns) * 1e-9
        if frame.transmit_timestamp is None:
            return None
        return (frame.transmit_timestamp - frame.camera_mid_exposure) / freq


class NatNetTakeControl:
    """Motive's own recording through NatNet remote commands on the command channel:
    ``SetRecordTakeName,<name>`` then ``StartRecording``; ``StopRecording``. Motive answers
    each with an int32 return code, 0 meaning done; anything else is a refusal."""

    commands = "NatNet SetRecordTakeName,<name> / StartRecording / StopRecording"

    def __init__(self, source: NatNetSource) -> None:
        self.source = source

    async def _run(self, command: str) -> None:
        if self.source._command is None:
            raise TakeControlError("Motive: not connected (the NatNet source is closed)")
        try:
            reply = await self.source.send_command(command)
        except SourceError as exc:
            raise TakeControlError(f"Motive: {exc}") from None
        if reply.is_number and reply.as_int() != 0:
            raise TakeControlError(f"Motive refused {command!r} (return code {reply.as_int()})")

    async def start_take(self, name: str) -> None:
        if not name or "," in name:
            raise TakeControlError(f"take name {name!r}: give a name without commas")
        await self._run(f"SetRecordTakeName,{name}")
        await self._run("StartRecording")

    async def stop_take(self) -> None:
        await self._run("StopRecording")


class _Discovery(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.found: dict[Address, ServerInfo] = {}

    def datagram_received(self, data: bytes, addr: Address) -> None:
        try:
            message = codec.decode(data, None)
        except NatNetError:
            return
        if isinstance(message, ServerInfo):
            self.found[addr] = message


async def discover_servers(
    address: str = "255.255.255.255", command_port: int = 1510, timeout_s: float = 1.0
) -> dict[Address, ServerInfo]:
    """NatNet servers answering a NAT_DISCOVERY sent to ``address`` (a broadcast address,
    e.g. ``192.168.0.255``, or one host), by the address they answered from."""
    loop = asyncio.get_running_loop()
    transport, protocol = await loop.create_datagram_endpoint(
        _Discovery, local_addr=("0.0.0.0", 0), allow_broadcast=True
    )
    try:
        hello = SenderInfo(MessageId.DISCOVERY, "mocapbench", (0, 1, 0, 0), CLIENT_NATNET_VERSION)
        transport.sendto(codec.encode(hello), (address, command_port))
        await asyncio.sleep(timeout_s)
    finally:
        transport.close()
    return dict(protocol.found)


def _bones_in(desc: SkeletonDescription, order: list[int]) -> list[codec.RigidBodyDescription]:
    by_id = {bone.id: bone for bone in desc.bones}
    return [by_id[b] for b in order]


register_source(NatNetSource.name, NatNetSource)
