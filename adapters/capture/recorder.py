"""Records raw UDP datagrams to pcapng as they arrive (asyncio transport over the pcapng writer).

Every datagram is written and flushed to the operating system at once, so a ``kill -9`` of the
recorder loses nothing that had arrived (the OS still writes the file); only a power cut can
lose what the OS had not yet written.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Self

from mocapbench.adapters.net import is_multicast, open_udp_receiver

from .packets import Address
from .pcap import PcapngWriter

logger = logging.getLogger(__name__)


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, recorder: UdpRecorder) -> None:
        self._recorder = recorder

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        self._recorder.record(data, (str(addr[0]), int(addr[1])), time.time_ns())


class UdpRecorder:
    """``async with UdpRecorder(path, ("239.1.1.1", 5000)) as rec: await rec.run(10.0)``."""

    def __init__(self, path: Path, listen: Address, interface: str | None = None) -> None:
        self.path = Path(path)
        self.listen = listen
        self.interface = interface
        self.packets = 0
        self.bytes = 0
        self._stream: BinaryIO | None = None
        self._writer: PcapngWriter | None = None
        self._transport: asyncio.DatagramTransport | None = None
        self._destination: Address = listen
        self._enough = asyncio.Event()
        self._max_packets: int | None = None

    async def __aenter__(self) -> Self:
        sock = open_udp_receiver(self.listen[0], self.listen[1], self.interface)
        try:
            bound_host, bound_port = sock.getsockname()[:2]
            if not is_multicast(self.listen[0]):
                self._destination = (bound_host, bound_port)
            else:
                self._destination = (self.listen[0], bound_port)
            self._stream = open(self.path, "wb")  # noqa: SIM115  (closed in __aexit__)
            self._writer = PcapngWriter(self._stream)
            self._writer.flush()
        except BaseException:
            sock.close()
            raise
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self), sock=sock)
        logger.info("recording udp://%s:%d to %s", *self._destination, self.path)
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._transport is not None:
            self._transport.close()
        if self._stream is not None:
            self._stream.close()
        logger.debug("recorded %d datagrams (%d bytes) to %s", self.packets, self.bytes, self.path)

    @property
    def local_address(self) -> Address:
        return self._destination

    def record(self, payload: bytes, source: Address, timestamp_ns: int) -> None:
        assert self._writer is not None
        self._writer.write_udp(payload, source, self._destination, timestamp_ns)
        self._writer.flush()
        self.packets += 1
        self.bytes += len(payload)
        if self._max_packets is not None and self.packets >= self._max_packets:
            self._enough.set()

    async def run(self, duration_s: float | None = None, max_packets: int | None = None) -> int:
        """Record until ``duration_s`` passed, ``max_packets`` arrived, or cancellation."""
        self._max_packets = max_packets
        if max_packets is not None and self.packets >= max_packets:
            return self.packets
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._enough.wait(), duration_s)
        return self.packets
