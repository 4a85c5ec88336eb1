"""A MocapSource fed by UDP datagrams: what every UDP vendor client needs apart from its codec.

:class:`DatagramReader` drains a non-blocking socket on each wake-up of the event loop (asyncio's
datagram transport reads one datagram per wake-up, which at kilohertz rates costs more than the
decoding), handing each datagram on with its receive time. :class:`UdpMocapSource` listens on
one such socket (unicast, or a multicast group joined on ``interface``) and gives every datagram
to the raw :attr:`~.source.MocapSource.datagram_tap` before decoding; a vendor client subclasses
it and implements :meth:`UdpMocapSource.on_datagram`, calling :meth:`~.source.MocapSource.deliver`
with each Frame. Frames of one drained socket reach the consumer as one batch.
"""

from __future__ import annotations

import abc
import asyncio
import logging
import socket
import struct
import sys
import time
from collections.abc import Callable
from typing import Any, ClassVar

from mocapbench.adapters.net import open_udp_receiver, parse_udp_url, socket_drop_counter

from .source import MocapSource

logger = logging.getLogger(__name__)

#: datagrams read per wake-up at most, so a flood cannot starve the other tasks (the belt's)
MAX_DATAGRAMS_PER_WAKEUP = 512
#: ... and time spent per wake-up at most: decoding costs 5 µs to 0.5 ms a datagram by vendor
#: and host load, so 512 of them can hold the loop (the treadmill's heartbeat with it) for a
#: second on a busy PC. A drain cut short here reads on at the loop's next turn.
DRAIN_BUDGET_NS = 20_000_000
MAX_DATAGRAM_BYTES = 65535
#: after a drain the socket is left alone this long, so the frames that arrive meanwhile are
#: read (and handed on) together: the per-wake-up cost is paid per batch, not per frame
READ_INTERVAL_S = 0.01
#: Linux: the kernel stamps each datagram on arrival (SO_TIMESTAMPNS, CLOCK_REALTIME), so a
#: datagram read late still carries the time it arrived
_SO_TIMESTAMPNS = 35 if sys.platform == "linux" else None
_TIMESPEC = struct.Struct("@qq")
_ANCILLARY_BYTES = socket.CMSG_SPACE(_TIMESPEC.size)

#: ``on_datagram(payload, sender address, time.monotonic_ns() at receipt)``
DatagramHandler = Callable[[bytes, tuple[Any, ...], int], None]


class DatagramReader:
    """Reads every datagram waiting on ``sock`` whenever it becomes readable.

    The socket is made non-blocking and owned by the reader from :meth:`start` until
    :meth:`close`. After each drain the reader waits ``read_interval_s`` before it listens
    again (the kernel buffers what arrives meanwhile); the receive time handed on is the
    kernel's arrival stamp where the platform gives one (Linux), converted to
    ``time.monotonic_ns()``, else the time of reading. ``on_drained`` runs after each drain
    (a client that converts the frames of one read together). A socket error other than
    "nothing more to read" is logged (once per kind) and the reader waits for the next
    datagram: on UDP such errors (an ICMP port unreachable for something sent) concern one
    datagram, not the socket.
    """

    def __init__(
        self,
        sock: socket.socket,
        on_datagram: DatagramHandler,
        label: str,
        *,
        read_interval_s: float = READ_INTERVAL_S,
        on_drained: Callable[[], None] | None = None,
    ) -> None:
        sock.setblocking(False)
        self.socket = sock
        self.label = label
        self.local: tuple[Any, ...] = sock.getsockname()
        self.read_interval_s = read_interval_s
        self._on_datagram = on_datagram
        self._on_drained = on_drained
        self._loop: asyncio.AbstractEventLoop | None = None
        self._resume: asyncio.TimerHandle | None = None
        self._errors_seen: set[int | None] = set()
        self._kernel_stamps = _SO_TIMESTAMPNS is not None
        if _SO_TIMESTAMPNS is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            except OSError:
                self._kernel_stamps = False

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._listen()

    def _listen(self) -> None:
        self._resume = None
        if self._loop is not None:
            self._loop.add_reader(self.socket.fileno(), self._drain)

    def sendto(self, data: bytes, address: tuple[str, int]) -> None:
        """Send one datagram now (UDP: never blocks; a full send buffer drops it, logged)."""
        try:
            self.socket.sendto(data, address)
        except OSError as exc:
            self._note_error(exc)

    def send(self, data: bytes) -> None:
        """Send one datagram on a connected socket (as :meth:`sendto`)."""
        try:
            self.socket.send(data)
        except OSError as exc:
            self._note_error(exc)

    def close(self) -> None:
        if self._resume is not None:
            self._resume.cancel()
            self._resume = None
        if self._loop is not None and self.socket.fileno() >= 0:
            self._loop.remove_reader(self.socket.fileno())
        self._loop = None
        self.socket.close()

    def _drain(self) -> None:
        deadline_ns = time.perf_counter_ns() + DRAIN_BUDGET_NS
        if self._kernel_stamps:
            emptied = self._drain_stamped(deadline_ns)
        else:
            emptied = self._drain_unstamped(deadline_ns)
        if self._on_drained is not None:
            self._on_drained()
        loop = self._loop
        # a drain cut short keeps the reader: the rest is read at the loop's next turn, after
        # whatever else was ready (the heartbeat); an emptied socket rests read_interval_s
        if emptied and loop is not None and self.read_interval_s > 0:
            loop.remove_reader(self.socket.fileno())
            self._resume = loop.call_later(self.read_interval_s, self._listen)

    def _drain_unstamped(self, deadline_ns: int) -> bool:
        """Read until the socket is empty (True) or the budget is spent (False)."""
        receive = self.socket.recvfrom
        handle = self._on_datagram
        clock = time.perf_counter_ns
        for _ in range(MAX_DATAGRAMS_PER_WAKEUP):
            try:
                data, address = receive(MAX_DATAGRAM_BYTES)
            except (BlockingIOError, InterruptedError):
                return True
            except OSError as exc:
                self._note_error(exc)
                return True
            handle(data, address, time.monotonic_ns())
            if clock() >= deadline_ns:
                return False
        return False

    def _drain_stamped(self, deadline_ns: int) -> bool:
        """As :meth:`_drain_unstamped`, with the kernel's arrival stamps."""
        receive = self.socket.recvmsg
        handle = self._on_datagram
        unpack = _TIMESPEC.unpack_from
        clock = time.perf_counter_ns
        wall_minus_monotonic = time.time_ns() - time.monotonic_ns()
        for _ in range(MAX_DATAGRAMS_PER_WAKEUP):
            try:
                data, ancillary, _flags, address = receive(MAX_DATAGRAM_BYTES, _ANCILLARY_BYTES)
            except (BlockingIOError, InterruptedError):
                return True
            except OSError as exc:
                self._note_error(exc)
                return True
            host_ns = 0
            for level, kind, stamp in ancillary:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                    seconds, nanoseconds = unpack(stamp)
                    host_ns = seconds * 1_000_000_000 + nanoseconds - wall_minus_monotonic
            handle(data, address, host_ns or time.monotonic_ns())
            if clock() >= deadline_ns:
                return False
        return False

    def _note_error(self, exc: OSError) -> None:
        if exc.errno not in self._errors_seen:
            self._errors_seen.add(exc.errno)
            logger.warning("%s socket error: %s (logged once)", self.label, exc)


class UdpMocapSource(MocapSource):
    """Listens on ``listen`` (``udp://HOST:PORT``); subclasses decode in :meth:`on_datagram`."""

    label: ClassVar[str] = "UDP source"

    def __init__(
        self, listen: str, *, interface: str | None = None, queue_size: int = 4096
    ) -> None:
        super().__init__(queue_size=queue_size)
        self.host, self.port = parse_udp_url(listen)
        self.interface = interface
        self._reader: DatagramReader | None = None
        #: the host the newest datagram came from (a push stream names its server only so)
        self.last_sender: str | None = None

    @property
    def local_address(self) -> tuple[str, int]:
        """The bound address (useful with port 0)."""
        if self._reader is None:
            raise RuntimeError("not connected")
        host, port = self._reader.local[:2]
        return host, port

    @abc.abstractmethod
    def on_datagram(self, data: bytes, host_time_ns: int) -> None:
        """Decode one datagram (received at ``host_time_ns``) and :meth:`deliver` its Frames."""

    def sendto(self, data: bytes, address: tuple[str, int]) -> None:
        """Send a datagram from the listening socket (a firewall opener, a request)."""
        if self._reader is not None:
            self._reader.sendto(data, address)

    async def _connect(self) -> None:
        sock = open_udp_receiver(self.host, self.port, self.interface)
        self._reader = DatagramReader(sock, self._received, self.label)
        self._reader.start()
        self.health.socket_overflow_probe = socket_drop_counter(sock)
        logger.info("%s: listening on udp://%s:%d", self.label, *self.local_address)

    async def _close(self) -> None:
        self._close_socket()
        self.end_stream()

    @property
    def listening(self) -> bool:
        return self._reader is not None

    def _close_socket(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def _received(self, data: bytes, address: tuple[Any, ...], host_time_ns: int) -> None:
        self.last_sender = address[0]
        if self.datagram_tap is not None and self._reader is not None:
            self.tap_datagram(data, address, self._reader.local)
        self.on_datagram(data, host_time_ns)
