"""UDP endpoints shared by the vendor clients and the recorder: ``udp://HOST:PORT`` URLs and
receiving sockets that join a multicast group when HOST is one."""

from __future__ import annotations

import contextlib
import ipaddress
import os
import socket
from collections.abc import Callable
from pathlib import Path
from urllib.parse import urlsplit

from mocapbench.motion import MocapbenchError

RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024


class EndpointError(MocapbenchError):
    """A UDP address that cannot be parsed or opened."""


def parse_udp_url(url: str) -> tuple[str, int]:
    """``udp://HOST:PORT`` (or ``HOST:PORT``) as ``(host, port)``."""
    text = url if "://" in url else f"udp://{url}"
    parts = urlsplit(text)
    if parts.scheme != "udp":
        raise EndpointError(f"{url!r}: only udp://HOST:PORT is supported")
    try:
        port = parts.port
    except ValueError:
        raise EndpointError(f"{url!r}: the port is not a number from 0 to 65535") from None
    if not parts.hostname or port is None:
        raise EndpointError(f"{url!r}: expected udp://HOST:PORT")
    return parts.hostname, port


def is_multicast(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_multicast
    except ValueError:
        return False


def open_udp_receiver(host: str, port: int, interface: str | None = None) -> socket.socket:
    """A bound, non-blocking IPv4 UDP socket; for a multicast ``host`` it joins the group on
    ``interface`` (an address of a local interface; default: the system's choice)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        if is_multicast(host):
            sock.bind(("", port))
            membership = socket.inet_aton(host) + socket.inet_aton(interface or "0.0.0.0")
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
        else:
            sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise EndpointError(f"cannot listen on udp://{host}:{port}: {exc}") from None
    sock.setblocking(False)
    return sock


def socket_drop_counter(sock: socket.socket) -> Callable[[], int] | None:
    """A function that reads how many datagrams the kernel discarded for ``sock`` because
    its receive buffer was full (Linux: the ``drops`` column of /proc/net/udp); None where
    the platform does not tell."""
    tables = [Path("/proc/net/udp"), Path("/proc/net/udp6")]
    if not tables[0].exists():
        return None
    inode = str(os.fstat(sock.fileno()).st_ino)
    drops_so_far = 0

    def drops() -> int:
        nonlocal drops_so_far
        for table in tables:
            with contextlib.suppress(OSError), table.open() as lines:
                next(lines, None)  # the header
                for line in lines:
                    fields = line.split()
                    if len(fields) > 12 and fields[9] == inode:
                        drops_so_far = int(fields[-1])
                        return drops_so_far
        return drops_so_far  # the socket is closed: its last count stands

    return drops


def open_udp_sender(target: tuple[str, int], interface: str | None = None) -> socket.socket:
    """A non-blocking UDP socket for sending to ``target``: multicast leaves through
    ``interface`` (a local address) with TTL 1 (one lab network); broadcast is allowed."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        if is_multicast(target[0]):
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
            if interface:
                sock.setsockopt(
                    socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(interface)
                )
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    except OSError as exc:
        sock.close()
        raise EndpointError(f"cannot send to udp://{target[0]}:{target[1]}: {exc}") from None
    sock.setblocking(False)
    return sock
