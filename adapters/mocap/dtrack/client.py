"""DTrack client: receives the ASCII UDP output (unicast or multicast) and yields Frames of one
ART-Human body. Registered as the ``dtrack`` source."""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path

from mocapbench.adapters.mocap.source import SourceError
from mocapbench.adapters.mocap.udp_source import UdpMocapSource
from mocapbench.motion import Frame

from .body import DEFAULT_BODY, BodyDescription, load_body
from .codec import DTrackDecodeError, DTrackFrame, decode
from .frames import human_to_frame

logger = logging.getLogger(__name__)

DEFAULT_PORT = 5000
# DTrackSDK 2.9: a client behind a stateful firewall sends this from its data port to the
# controller's tracking-data sender port, so that the firewall lets the stream back in.
FIREWALL_MESSAGE = b"fw4dtsdkc\0"
CONTROLLER_SENDER_PORT = 50107
FIREWALL_REFRESH_S = 10.0  # our choice: well inside common UDP state timeouts (30 s and more)


def source_time(message: DTrackFrame) -> float:
    """The frame's own time in seconds: ``ts2`` (Unix epoch) when sent, else ``ts``, else 0."""
    if message.timestamp2 is not None:
        return message.timestamp2.seconds + message.timestamp2.microseconds * 1e-6
    return message.timestamp if message.timestamp is not None else 0.0


def _controller_address(text: str) -> tuple[str, int]:
    host, _, port = text.partition(":")
    try:
        return host, int(port) if port else CONTROLLER_SENDER_PORT
    except ValueError:
        raise SourceError(f"controller {text!r}: expected HOST or HOST:PORT") from None


class DTrackSource(UdpMocapSource):
    """``async with DTrackSource("udp://0.0.0.0:5000") as src: async for f in src.frames()``.

    ``listen`` is the local address (a 224/4 group joins it on ``interface``); ``body`` a body
    description name, TOML path or BodyDescription; ``human_id`` the 6dj human to follow.
    A malformed datagram is counted in ``health.malformed`` and skipped; a datagram without
    that human counts in ``without_human``. With ``controller`` (``HOST`` or ``HOST:PORT`` of
    the DTrack controller) the client opens a stateful firewall for the stream, as A.R.T.'s
    SDK does, and keeps it open. DTrack's output does not carry its frame rate: ``rate_hz``
    (the controller's setting) gives the nominal rate to whoever needs it (None: unknown).
    """

    name = "dtrack"
    no_take_control = (
        "the DTrack output stream is output only and DTrack documents no recording command: "
        "record and name each stage in DTrack yourself (<session>_<stage>)"
    )
    label = "DTrack"

    def __init__(
        self,
        listen: str = f"udp://0.0.0.0:{DEFAULT_PORT}",
        *,
        interface: str | None = None,
        body: str | Path | BodyDescription = DEFAULT_BODY,
        human_id: int = 0,
        queue_size: int = 4096,
        controller: str | None = None,
        rate_hz: float | None = None,
    ) -> None:
        super().__init__(listen, interface=interface, queue_size=queue_size)
        if rate_hz is not None and not rate_hz > 0:
            raise SourceError(f"DTrack: rate_hz must be positive, got {rate_hz!r}")
        self.rate_hz = rate_hz
        self.controller = None if controller is None else _controller_address(controller)
        self._firewall_task: asyncio.Task[None] | None = None
        self.body = body if isinstance(body, BodyDescription) else load_body(body)
        self.skeleton = self.body.skeleton
        self.human_id = human_id
        self.without_human = 0
        self.ignored_line_kinds: set[str] = set()

    async def _connect(self) -> None:
        await super()._connect()
        if self.controller is not None:
            self._firewall_task = asyncio.create_task(self._keep_firewall_open(self.controller))

    async def _keep_firewall_open(self, controller: tuple[str, int]) -> None:
        while self.listening:
            self.sendto(FIREWALL_MESSAGE, controller)
            await asyncio.sleep(FIREWALL_REFRESH_S)

    async def _close(self) -> None:
        if self._firewall_task is not None:
            self._firewall_task.cancel()
            self._firewall_task = None
        await super()._close()

    def on_datagram(self, data: bytes, host_time_ns: int) -> None:
        try:
            message = decode(data)
        except DTrackDecodeError as exc:
            self.count_malformed(exc)
            return
        self._note_ignored_lines(message)
        frame = self.frame_from_message(message, host_time_ns)
        if frame is None:
            return
        latency = None
        if message.timestamp2 is not None:
            latency = message.timestamp2.latency_us * 1e-6
        self.deliver(frame, latency)

    def frame_from_message(self, message: DTrackFrame, host_time_ns: int) -> Frame | None:
        """The Frame of our human in ``message``, or None when it does not carry it."""
        human = next((h for h in message.humans or () if h.id == self.human_id), None)
        if human is None or message.frame_counter is None:
            self.without_human += 1
            return None
        return human_to_frame(
            human, self.body, message.frame_counter, source_time(message), host_time_ns
        )

    def _note_ignored_lines(self, message: DTrackFrame) -> None:
        for keyword in message.ignored_lines:
            # bounded: a broken sender must not grow this set without end
            if keyword not in self.ignored_line_kinds and len(self.ignored_line_kinds) < 64:
                self.ignored_line_kinds.add(keyword)
                logger.info("DTrack: ignoring %r lines (not needed for a body)", keyword)
