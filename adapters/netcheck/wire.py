"""The first exchange with a server, with the cause of a failure told apart: nothing listens
(refused), nothing answers (a firewall drops it, or the host is off), no route."""

from __future__ import annotations

import asyncio
import contextlib
import errno
import socket
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

from mocapbench.motion import MocapbenchError

RECEIVE_BYTES = 65536
T = TypeVar("T")


class NoAnswer(MocapbenchError):
    """The server did not answer; ``cause`` is "refused", "silent" or "unreachable"."""

    def __init__(self, cause: str, text: str) -> None:
        super().__init__(text)
        self.cause = cause


@dataclass(frozen=True)
class Endpoint:
    host: str
    port: int
    transport: str  # "tcp" or "udp"

    def __str__(self) -> str:
        return f"{self.transport}://{self.host}:{self.port}"


def _unreachable(endpoint: Endpoint, exc: OSError) -> NoAnswer:
    if isinstance(exc, ConnectionRefusedError):
        return NoAnswer("refused", f"nothing listens on {endpoint} (connection refused)")
    if exc.errno in (errno.EHOSTUNREACH, errno.ENETUNREACH):
        return NoAnswer("unreachable", f"{endpoint.host} is unreachable ({exc.strerror})")
    return NoAnswer("unreachable", f"cannot reach {endpoint}: {exc}")


async def tcp_connect(
    endpoint: Endpoint, timeout_s: float
) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    try:
        return await asyncio.wait_for(
            asyncio.open_connection(endpoint.host, endpoint.port), timeout_s
        )
    except TimeoutError:
        raise NoAnswer(
            "silent", f"no answer from {endpoint} within {timeout_s:g} s (connection not accepted)"
        ) from None
    except OSError as exc:
        raise _unreachable(endpoint, exc) from None


async def tcp_read(reader: asyncio.StreamReader, endpoint: Endpoint, timeout_s: float) -> bytes:
    """Some bytes the server sent (b"" when it closed the connection)."""
    try:
        return await asyncio.wait_for(reader.read(RECEIVE_BYTES), timeout_s)
    except TimeoutError:
        raise NoAnswer(
            "silent", f"{endpoint} accepted the connection but sent nothing in {timeout_s:.2g} s"
        ) from None
    except OSError as exc:
        raise _unreachable(endpoint, exc) from None


async def close_quietly(writer: asyncio.StreamWriter) -> None:
    writer.close()
    with contextlib.suppress(OSError, TimeoutError):  # the server went first: nothing to flush
        await asyncio.wait_for(writer.wait_closed(), 1.0)


async def udp_request(
    endpoint: Endpoint, payload: bytes, timeout_s: float, local_address: str | None = None
) -> bytes:
    """Send ``payload`` from an ephemeral port (on ``local_address``) and wait for the first
    datagram back; a refusal (ICMP port unreachable) is told from silence."""
    loop = asyncio.get_running_loop()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.setblocking(False)
        try:
            sock.bind((local_address or "0.0.0.0", 0))
            sock.connect((endpoint.host, endpoint.port))
            await loop.sock_sendall(sock, payload)
            return await asyncio.wait_for(loop.sock_recv(sock, RECEIVE_BYTES), timeout_s)
        except TimeoutError:
            raise NoAnswer("silent", f"no answer from {endpoint} within {timeout_s:g} s") from None
        except OSError as exc:
            raise _unreachable(endpoint, exc) from None


async def receive_datagrams(
    sock: socket.socket, seconds: float, limit: int = 10
) -> list[tuple[bytes, str]]:
    """Up to ``limit`` datagrams arriving on the bound ``sock`` within ``seconds``, with the
    address each came from."""
    loop = asyncio.get_running_loop()
    sock.setblocking(False)
    received: list[tuple[bytes, str]] = []
    deadline = loop.time() + seconds
    while len(received) < limit:
        remaining = deadline - loop.time()
        if remaining <= 0:
            break
        try:
            data, sender = await asyncio.wait_for(
                loop.sock_recvfrom(sock, RECEIVE_BYTES), remaining
            )
        except TimeoutError:
            break
        received.append((data, sender[0]))
    return received


class TcpExchange:
    """``async with TcpExchange(endpoint, timeout) as talk:`` a hello on a TCP connection:
    :meth:`send` bytes, :meth:`read_until` a parser of everything received so far says done."""

    def __init__(self, endpoint: Endpoint, timeout_s: float) -> None:
        self.endpoint = endpoint
        self.timeout_s = timeout_s
        self.received = bytearray()
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def __aenter__(self) -> TcpExchange:
        self._reader, self._writer = await tcp_connect(self.endpoint, self.timeout_s)
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        if self._writer is not None:
            await close_quietly(self._writer)

    def send(self, payload: bytes) -> None:
        assert self._writer is not None
        self._writer.write(payload)

    async def read_until(self, parse: Callable[[bytearray], T | None]) -> T:
        """``parse(received)``'s first answer that is not None; NoAnswer ("silent") when the
        server sends nothing that completes it in time or closes the connection."""
        assert self._reader is not None
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.timeout_s
        while True:
            answer = parse(self.received)
            if answer is not None:
                return answer
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise NoAnswer(
                    "silent",
                    f"{self.endpoint} accepted the connection but its answer did not come in "
                    f"{self.timeout_s:g} s",
                )
            chunk = await tcp_read(self._reader, self.endpoint, remaining)
            if not chunk:
                raise NoAnswer("closed", f"{self.endpoint} closed the connection")
            self.received += chunk
