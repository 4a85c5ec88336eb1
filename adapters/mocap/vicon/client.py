"""Vicon DataStream client in pure Python (asyncio TCP, no SDK): the ``vicon`` source.

``async with ViconSource("192.168.1.10") as src: async for frame in src.frames(): ...``

Server push (the default) asks the server to stream every frame; client pull asks for one
frame per ``_next_batch`` (the SDK's ClientPull: the newest frame when asked, so a slow
consumer sees gaps instead of a growing delay). Frames are the global segment poses of one
subject in metres; the skeleton comes from the server's SubjectInfo and SubjectTopology.
When the server goes away the client reconnects with exponential back-off (``reconnect``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from dataclasses import dataclass
from typing import Literal

from mocapbench.adapters.mocap.source import MocapSource, SourceError
from mocapbench.motion import Frame

from .codec import (
    HEADER,
    Contents,
    FrameInfo,
    GlobalSegments,
    KeepAlive,
    LabeledRecons,
    LatencyInfo,
    LocalSegments,
    ObjectEnums,
    ObjectType,
    RequestFrame,
    RequestNextFrame,
    StreamInfo,
    SubjectInfo,
    SubjectTopology,
    Timecode,
    UnknownObject,
    UnlabeledRecons,
    ViconDecodeError,
    VObject,
    decode_body,
    encode,
    packet_length,
    sdk_frame_number,
)
from .frames import SubjectModel, segments_to_frame, subject_model

logger = logging.getLogger(__name__)

DEFAULT_PORT = 801
TRACKER_UDP_PORT = 51001
StreamMode = Literal["server-push", "client-pull", "client-pull-prefetch"]
STREAM_MODES = ("server-push", "client-pull", "client-pull-prefetch")
WANTED_TYPES = frozenset(
    {
        ObjectType.STREAM_INFO,
        ObjectType.SUBJECT_INFO,
        ObjectType.SUBJECT_TOPOLOGY,
        ObjectType.FRAME_INFO,
        ObjectType.GLOBAL_SEGMENTS,
        ObjectType.LOCAL_SEGMENTS,
        ObjectType.TIMECODE,
        ObjectType.LATENCY_INFO,
        ObjectType.FRAME_RATE_INFO,
        ObjectType.CONTENTS,  # the SDK always asks for it
    }
)
MARKER_TYPES = frozenset({ObjectType.LABELED_RECONS, ObjectType.UNLABELED_RECONS})
REQUIRED_TYPES = frozenset({ObjectType.SUBJECT_INFO, ObjectType.GLOBAL_SEGMENTS})


@dataclass(frozen=True)
class FramePacket:
    """What one frame packet said, after the static objects it refers to were merged in."""

    frame_number: int  # m_FrameID as on the wire
    global_segments: dict[int, GlobalSegments]
    local_segments: dict[int, LocalSegments]
    timecode: Timecode | None
    latency_s: float | None
    labeled: LabeledRecons | None = None
    unlabeled: UnlabeledRecons | None = None


class ViconSource(MocapSource):
    """A Vicon DataStream server (Nexus, Tracker, Shōgun, Blade) at ``host:port``.

    ``subject`` names the subject to follow (default: the first one the server lists).
    ``host`` may be ``"HOST:PORT"`` as in the SDK's ``Connect``. Malformed packets are
    counted in ``health.malformed``; a packet stream that loses its framing is reconnected.
    """

    name = "vicon"
    label = "Vicon"
    no_take_control = (
        "Vicon DataStream carries no recording commands: start and name the recording of each "
        "stage in Nexus/Shogun yourself (<session>_<stage>)"
    )

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        subject: str | None = None,
        mode: StreamMode = "server-push",
        connect_timeout_s: float = 3.0,
        reconnect: bool = True,
        max_backoff_s: float = 5.0,
        keepalive_s: float = 1.0,
        markers: bool = False,
        queue_size: int = 4096,
    ) -> None:
        super().__init__(queue_size=queue_size)
        if host.count(":") == 1:  # "HOST:PORT", as the SDK's Connect takes it
            host, _, port_text = host.partition(":")
            try:
                port = int(port_text)
            except ValueError:
                raise SourceError(f"{host}:{port_text}: the port must be a number") from None
        if mode not in STREAM_MODES:
            raise SourceError(f"unknown stream mode {mode!r}; use one of {', '.join(STREAM_MODES)}")
        self.host, self.port = host, port
        self.subject_name = subject
        self.mode: StreamMode = mode
        self.connect_timeout_s = connect_timeout_s
        self.reconnect = reconnect
        self.max_backoff_s = max_backoff_s
        self.keepalive_s = keepalive_s
        self.markers = markers  # also ask for labeled/unlabeled reconstructions
        self.server_types: frozenset[int] = frozenset()
        self.model: SubjectModel | None = None
        self.rate_hz: float | None = None
        self.last_packet: FramePacket | None = None
        self.reconnects = 0
        self.repeated_pulls = 0
        self._outstanding = 0  # RequestNextFrame sent and not yet answered (pre-fetch mode)
        self._last_pulled: int | None = None
        self.unknown_object_types: set[int] = set()
        self._subjects: dict[int, SubjectInfo] = {}
        self._topologies: dict[int, SubjectTopology] = {}
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._closing = False
        self._pull_answered = asyncio.Event()

    # ------------------------------------------------------------------ connection

    async def _connect(self) -> None:
        self._closing = False
        await self._open_and_handshake()
        try:
            await self._await_description()
        except BaseException:
            await self._drop_connection()  # __aexit__ does not run when __aenter__ fails
            raise
        self._tasks = [asyncio.create_task(self._receive_loop())]
        if self.mode != "server-push" and self.keepalive_s > 0:
            self._tasks.append(asyncio.create_task(self._keepalive_loop()))

    async def _open_and_handshake(self) -> None:
        where = f"{self.host}:{self.port}"
        try:
            reader, writer = await asyncio.wait_for(
                asyncio.open_connection(self.host, self.port), self.connect_timeout_s
            )
        except ConnectionRefusedError:
            raise SourceError(
                f"Vicon DataStream at {where} refused the connection: is Nexus/Tracker/Shōgun "
                f"running with DataStream enabled, and is this the DataStream port "
                f"({DEFAULT_PORT})? ({TRACKER_UDP_PORT} is Tracker's UDP object stream)"
            ) from None
        except (TimeoutError, OSError) as exc:
            raise SourceError(
                f"Vicon DataStream at {where}: cannot connect ({exc or 'timeout'})"
            ) from None
        self._reader, self._writer = reader, writer
        try:
            objects = await self._read_packet("the greeting", self.connect_timeout_s)
        except ViconDecodeError as exc:
            await self._drop_connection()
            raise SourceError(
                f"{where} does not speak Vicon DataStream ({exc}); wrong port? "
                f"DataStream is TCP {DEFAULT_PORT}"
            ) from None
        except (asyncio.IncompleteReadError, ConnectionError) as exc:
            await self._drop_connection()
            raise SourceError(f"{where} closed the connection before greeting ({exc})") from None
        offer = next((o for o in objects if isinstance(o, ObjectEnums)), None)
        if offer is None:
            await self._drop_connection()
            raise SourceError(f"{where}: the first packet carries no ObjectEnums (not DataStream?)")
        missing = REQUIRED_TYPES - offer.enums
        if missing:
            await self._drop_connection()
            names = ", ".join(ObjectType(t).name for t in sorted(missing))
            raise SourceError(
                f"{where}: the server does not offer {names}; a DataStream version this client "
                f"does not support, or segment data is switched off on the server"
            )
        self.server_types = offer.enums
        wanted_types = WANTED_TYPES | (MARKER_TYPES if self.markers else frozenset())
        # as the SDK: what we need, plus Contents, that the server offers
        wanted = ObjectEnums(frozenset((wanted_types | {ObjectType.CONTENTS}) & offer.enums))
        first_request = RequestFrame(streaming=self.mode == "server-push")
        self._send([wanted, first_request])
        logger.info("Vicon: connected to %s (%s)", where, self.mode)

    async def _await_description(self) -> None:
        """Read until the subject's description has come, so ``skeleton`` is set on entry."""
        deadline = time.monotonic() + self.connect_timeout_s
        while self.model is None:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise SourceError(
                    f"{self.host}:{self.port}: no subject description within "
                    f"{self.connect_timeout_s:g} s"
                    + (
                        f" (subject {self.subject_name!r} not streamed?)"
                        if self.subject_name
                        else ""
                    )
                )
            try:
                objects = await asyncio.wait_for(self._read_packet("a frame"), remaining)
            except TimeoutError:
                continue
            except ViconDecodeError as exc:
                await self._drop_connection()
                raise SourceError(f"{self.host}:{self.port}: {exc}") from None
            except (asyncio.IncompleteReadError, ConnectionError) as exc:
                await self._drop_connection()
                raise SourceError(
                    f"{self.host}:{self.port} closed the connection ({exc})"
                ) from None
            self._handle_packet(objects, time.monotonic_ns())

    async def _read_packet(self, what: str, timeout_s: float | None = None) -> list[VObject]:
        """One packet's objects; ``timeout_s`` bounds the wait for its header."""
        if self._reader is None:
            raise ConnectionError("not connected")
        try:
            header = await asyncio.wait_for(self._reader.readexactly(HEADER.size), timeout_s)
        except TimeoutError:
            raise ViconDecodeError(f"no answer within {timeout_s:g} s ({what})") from None
        body = await self._reader.readexactly(packet_length(header))
        return decode_body(body)

    def _send(self, objects: list[VObject]) -> None:
        if self._writer is not None and not self._writer.is_closing():
            self._writer.write(encode(objects))

    async def _drop_connection(self) -> None:
        writer, self._writer, self._reader = self._writer, None, None
        if writer is not None:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    async def _close(self) -> None:
        self._closing = True
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self._tasks = []
        await self._drop_connection()
        self.end_stream()

    def end_stream(self) -> None:
        super().end_stream()
        self._pull_answered.set()

    # ------------------------------------------------------------------ receiving

    async def _receive_loop(self) -> None:
        backoff = 0.1
        while not self._closing:
            try:
                objects = await self._read_packet("a frame")
            except ViconDecodeError as exc:
                # the length prefix is no longer trustworthy: count, then start afresh
                self.count_malformed(exc)
            except (asyncio.IncompleteReadError, ConnectionError, OSError) as exc:
                logger.warning("Vicon: connection to %s:%d lost (%s)", self.host, self.port, exc)
            else:
                self._handle_packet(objects, time.monotonic_ns())
                backoff = 0.1
                continue
            await self._drop_connection()
            if not self.reconnect or self._closing:
                self.end_stream()
                return
            backoff = await self._reconnect(backoff)

    async def _reconnect(self, backoff: float) -> float:
        while not self._closing:
            await asyncio.sleep(backoff)
            try:
                await self._open_and_handshake()
            except SourceError as exc:
                backoff = min(backoff * 2, self.max_backoff_s)
                logger.info("Vicon: reconnect failed (%s); next try in %.1f s", exc, backoff)
                continue
            self.reconnects += 1
            self.health.expect_restart()  # a restarted server numbers its frames anew
            self._outstanding = 0  # an order placed on the old connection is lost
            self.note(
                f"Vicon: reconnected to {self.host}:{self.port} (reconnect {self.reconnects})"
            )
            self._pull_answered.set()  # a pull lost with the old connection: ask again
            return 0.1
        return backoff

    async def _keepalive_loop(self) -> None:
        while True:
            await asyncio.sleep(self.keepalive_s)
            self._send([KeepAlive()])

    def _handle_packet(self, objects: list[VObject], host_time_ns: int) -> None:
        packet = self.merge_packet(objects)
        if packet is None:
            return
        self._pull_answered.set()
        if self.model is None:
            return
        frame = segments_to_frame(
            packet.global_segments.get(self.model.subject_id),
            self.model,
            sdk_frame_number(packet.frame_number),  # the number Vicon's own tools show
            packet.frame_number / self.rate_hz if self.rate_hz else 0.0,
            host_time_ns,
        )
        self._outstanding = max(self._outstanding - 1, 0)
        if self.mode != "server-push" and packet.frame_number == self._last_pulled:
            self.repeated_pulls += 1  # asked before the server had a newer frame: not a fault
            return
        self._last_pulled = packet.frame_number
        self.deliver_in_order(frame, packet.latency_s)

    def merge_packet(self, objects: list[VObject]) -> FramePacket | None:
        """Fold one packet into the client's state; the frame it describes, if any."""
        frame_number: int | None = None
        global_segments: dict[int, GlobalSegments] = {}
        local_segments: dict[int, LocalSegments] = {}
        timecode: Timecode | None = None
        latency: float | None = None
        labeled: LabeledRecons | None = None
        unlabeled: UnlabeledRecons | None = None
        description_changed = False
        contents: Contents | None = None
        for obj in objects:
            if isinstance(obj, Contents):
                contents = obj
            elif isinstance(obj, FrameInfo):
                frame_number = obj.frame_number
            elif isinstance(obj, GlobalSegments):
                global_segments[obj.subject_id] = obj
            elif isinstance(obj, LocalSegments):
                local_segments[obj.subject_id] = obj
            elif isinstance(obj, Timecode):
                timecode = obj
            elif isinstance(obj, LatencyInfo):
                latency = obj.total_s
            elif isinstance(obj, LabeledRecons):
                labeled = obj
            elif isinstance(obj, UnlabeledRecons):
                unlabeled = obj
            elif isinstance(obj, StreamInfo):
                self.rate_hz = obj.rate_hz or None
            elif isinstance(obj, SubjectInfo):
                self._subjects[obj.subject_id] = obj
                description_changed = True
            elif isinstance(obj, SubjectTopology):
                self._topologies[obj.subject_id] = obj
                description_changed = True
            elif (
                isinstance(obj, UnknownObject) and obj.object_type not in self.unknown_object_types
            ):
                self.unknown_object_types.add(obj.object_type)
                logger.info(
                    "Vicon: skipping object type %d (not read by this client)", obj.object_type
                )
        if contents is not None:
            self._forget_dropped_statics(contents, objects)
        if description_changed:
            self._update_model()
        if frame_number is None:
            return None
        packet = FramePacket(
            frame_number, global_segments, local_segments, timecode, latency, labeled, unlabeled
        )
        self.last_packet = packet
        return packet

    def _forget_dropped_statics(self, contents: Contents, objects: list[VObject]) -> None:
        """A static type neither resent nor listed as unchanged is gone (the SDK's reading):
        the server no longer streams those subjects. The followed skeleton is kept, so a
        subject that comes back continues the same stream."""
        sent = {type(o) for o in objects}
        if ObjectType.SUBJECT_INFO not in contents.unchanged and SubjectInfo not in sent:
            self._subjects.clear()
        if ObjectType.SUBJECT_TOPOLOGY not in contents.unchanged and SubjectTopology not in sent:
            self._topologies.clear()

    def _update_model(self) -> None:
        chosen = next(
            (
                info
                for info in self._subjects.values()
                if self.subject_name is None or info.name == self.subject_name
            ),
            None,
        )
        if chosen is None:
            return
        try:
            model = subject_model(chosen, self._topologies.get(chosen.subject_id))
        except ViconDecodeError as exc:
            self.count_malformed(exc)
            return
        if self.model is not None and model.skeleton.names != self.model.skeleton.names:
            self.note(f"Vicon: subject {chosen.name!r} changed its segments")
        self.model = model
        self.skeleton = model.skeleton

    # ------------------------------------------------------------------ frames

    async def _next_batch(self) -> list[Frame] | None:
        if self.mode == "server-push":
            return await super()._next_batch()
        if self.mode == "client-pull-prefetch":
            return await self._next_prefetched()
        while self._delivery.empty() and not self._closing:
            self._pull_answered.clear()
            self._send([RequestFrame(streaming=False)])
            await self._pull_answered.wait()
            if self._delivery.empty() and self.rate_hz:
                # the server had nothing newer: ask again a quarter frame later
                await asyncio.sleep(0.25 / self.rate_hz)
        return await super()._next_batch()

    async def _next_prefetched(self) -> list[Frame] | None:
        """ClientPullPreFetch: one frame is always on order (RequestNextFrame), so the server
        sends it as soon as it is captured, and the next is ordered when one is handed out."""
        while self._delivery.empty() and not self._closing:
            self._pull_answered.clear()
            if self._outstanding == 0:
                self._outstanding = 1
                self._send([RequestNextFrame(1)])
            await self._pull_answered.wait()
        batch = await super()._next_batch()
        if batch is not None and self._outstanding == 0:
            self._outstanding = 1
            self._send([RequestNextFrame(1)])
        return batch

    @property
    def subjects(self) -> list[str]:
        """Names of the subjects the server described."""
        return [info.name for info in self._subjects.values()]
