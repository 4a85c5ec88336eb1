"""A MocapSource fed by UDP datagrams: what every UDP vendor client needs apart from its codec.

The socket (unicast, or a multicast group joined on ``interface``), the hand-off to the
consumer through a bounded queue that keeps the newest frames when the consumer is slow, the
end-of-stream marker, the warn-once counting of malformed datagrams, and the raw
:attr:`~.source.MocapSource.datagram_tap` (every datagram, before decoding). A vendor client
subclasses it and implements :meth:`on_datagram`, calling :meth:`deliver` with each Frame.
"""

from __future__ import annotations

import abc
import asyncio
import logging
import time
from typing import Any, ClassVar

from mocapbench.adapters.net import open_udp_receiver, parse_udp_url, socket_drop_counter
from mocapbench.motion import Frame

from .source import FrameQueue, MocapSource

logger = logging.getLogger(__name__)


class _Receiver(asyncio.DatagramProtocol):
    def __init__(self, source: UdpMocapSource) -> None:
        self._source = source
        self._local: tuple[Any, ...] = ("0.0.0.0", 0)

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self._local = transport.get_extra_info("sockname") or self._local

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        host_time_ns = time.monotonic_ns()
        if self._source.datagram_tap is not None:
            self._source.tap_datagram(data, addr, self._local)
        self._source.on_datagram(data, host_time_ns)

    def error_received(self, exc: Exception) -> None:
        logger.warning("%s socket error: %s", self._source.label, exc)


class UdpMocapSource(MocapSource):
    """Listens on ``listen`` (``udp://HOST:PORT``); subclasses decode in :meth:`on_datagram`."""

    label: ClassVar[str] = "UDP source"  # how log lines name the vendor

    def __init__(
        self, listen: str, *, interface: str | None = None, queue_size: int = 4096
    ) -> None:
        super().__init__()
        self.host, self.port = parse_udp_url(listen)
        self.interface = interface
        self._queue = FrameQueue(self.health, queue_size)
        self._transport: asyncio.DatagramTransport | None = None
        self._warned_malformed = False

    @property
    def local_address(self) -> tuple[str, int]:
        """The bound address (useful with port 0)."""
        if self._transport is None:
            raise RuntimeError("not connected")
        host, port = self._transport.get_extra_info("sockname")[:2]
        return host, port

    @abc.abstractmethod
    def on_datagram(self, data: bytes, host_time_ns: int) -> None:
        """Decode one datagram (received at ``host_time_ns``) and :meth:`deliver` its Frames."""

    async def _connect(self) -> None:
        sock = open_udp_receiver(self.host, self.port, self.interface)
        loop = asyncio.get_running_loop()
        receiver = _Receiver(self)
        self._transport, _ = await loop.create_datagram_endpoint(lambda: receiver, sock=sock)
        self.health.socket_overflow_probe = socket_drop_counter(sock)
        logger.info("%s: listening on udp://%s:%d", self.label, *self.local_address)

    async def _close(self) -> None:
        self._close_transport()
        self._end_stream()

    async def _next_frame(self) -> Frame | None:
        return await self._queue.get()

    def _close_transport(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    def _end_stream(self) -> None:
        self._queue.end()

    def deliver(self, frame: Frame, latency_s: float | None = None) -> None:
        """Hand ``frame`` to the consumer in frame-number order (datagrams that overtook each
        other are put back in place); duplicates and frames too late for that are counted
        and dropped."""
        self._queue.put(frame, latency_s)

    @property
    def queue_overflows(self) -> int:
        """Frames discarded because the consumer fell behind (also in ``health``)."""
        return self._queue.overflows

    def count_malformed(self, exc: Exception) -> None:
        """A datagram the codec refused: counted, and logged once (a bad sender would flood)."""
        self.health.observe_malformed()
        if not self._warned_malformed:
            logger.warning(
                "%s: malformed datagram skipped (%s); counting the rest", self.label, exc
            )
            self._warned_malformed = True
