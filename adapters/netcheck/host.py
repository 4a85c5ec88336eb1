"""What this host's kernel says about the network a mocap stream needs: its interfaces and
addresses, which one routes to a server (or a multicast group), which process holds a port,
and which firewall rule mentions one. Linux first (ioctl, /proc, nft); elsewhere the answers
that need Linux are None, never a guess."""

from __future__ import annotations

import contextlib
import fcntl
import ipaddress
import logging
import os
import shutil
import socket
import struct
import subprocess
from dataclasses import dataclass
from pathlib import Path

logger = logging.getLogger(__name__)

_SIOCGIFADDR = 0x8915
_SIOCGIFNETMASK = 0x891B
_SIOCGIFFLAGS = 0x8913
_IFF_UP = 0x1
#: a port number no service listens on: a UDP connect() to it sends nothing
_PROBE_PORT = 9


@dataclass(frozen=True)
class Interface:
    """One local IPv4 interface (its first address, as the kernel's ioctl reports it)."""

    name: str
    address: str
    prefix_length: int
    up: bool

    @property
    def network(self) -> ipaddress.IPv4Network:
        return ipaddress.IPv4Network(f"{self.address}/{self.prefix_length}", strict=False)

    def holds(self, host: str) -> bool:
        """``host`` is on this interface's subnet."""
        try:
            return ipaddress.IPv4Address(host) in self.network
        except ValueError:
            return False

    def describe(self) -> str:
        return f"{self.name} {self.address}/{self.prefix_length}" + ("" if self.up else " (down)")


@dataclass(frozen=True)
class PortOwner:
    """A process that holds a socket bound to a port (from /proc)."""

    pid: int
    command: str

    def describe(self) -> str:
        return f"{self.command} (pid {self.pid})"


def _ioctl_address(sock: socket.socket, request: int, name: str) -> str | None:
    packed = struct.pack("256s", name.encode()[:15])
    try:
        answer = fcntl.ioctl(sock.fileno(), request, packed)
    except OSError:
        return None  # no IPv4 address on it
    return socket.inet_ntoa(answer[20:24])


def _is_up(sock: socket.socket, name: str) -> bool:
    packed = struct.pack("256s", name.encode()[:15])
    try:
        flags = struct.unpack_from("H", fcntl.ioctl(sock.fileno(), _SIOCGIFFLAGS, packed), 16)[0]
    except OSError:
        return False
    return bool(flags & _IFF_UP)


def local_interfaces() -> list[Interface]:
    """Every interface with an IPv4 address, in the kernel's order."""
    found: list[Interface] = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for _, name in socket.if_nameindex():
            address = _ioctl_address(sock, _SIOCGIFADDR, name)
            if address is None:
                continue
            netmask = _ioctl_address(sock, _SIOCGIFNETMASK, name) or "255.255.255.255"
            prefix = ipaddress.IPv4Network(f"0.0.0.0/{netmask}").prefixlen
            found.append(Interface(name, address, prefix, _is_up(sock, name)))
    return found


def route_source(destination: str, port: int = _PROBE_PORT) -> str:
    """The local address the kernel sends from to reach ``destination`` (its route lookup, as
    ``ip route get`` does; a UDP connect() sends nothing). OSError when there is no route."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.connect((destination, port))
        address: str = sock.getsockname()[0]
        return address


def interface_with_address(address: str, interfaces: list[Interface]) -> Interface | None:
    return next((i for i in interfaces if i.address == address), None)


def interface_for_subnet(host: str, interfaces: list[Interface]) -> Interface | None:
    """The interface whose subnet holds ``host`` (a directly reachable server)."""
    return next((i for i in interfaces if i.holds(host)), None)


def resolve_ipv4(host: str) -> str:
    """``host`` as a dotted IPv4 address (socket.gaierror when the name does not resolve)."""
    return socket.gethostbyname(host)


def _socket_inodes(protocol: str, port: int) -> set[str]:
    inodes: set[str] = set()
    for table in (Path(f"/proc/net/{protocol}"), Path(f"/proc/net/{protocol}6")):
        with contextlib.suppress(OSError), table.open() as lines:
            next(lines, None)  # the header
            for line in lines:
                fields = line.split()
                if len(fields) < 10:
                    continue
                local_port = int(fields[1].rsplit(":", 1)[1], 16)
                listening_or_bound = protocol == "udp" or fields[3] == "0A"  # TCP LISTEN
                if local_port == port and listening_or_bound and fields[9] != "0":
                    inodes.add(fields[9])
    return inodes


def port_owners(protocol: str, port: int) -> list[PortOwner] | None:
    """The processes holding a ``protocol`` ("udp" or "tcp") socket bound to ``port`` (TCP:
    listening); None where /proc does not tell (not Linux). A socket whose process this
    user may not inspect is reported with pid 0."""
    if not Path(f"/proc/net/{protocol}").exists():
        return None
    inodes = _socket_inodes(protocol, port)
    if not inodes:
        return []
    owners: dict[int, PortOwner] = {}
    wanted = {f"socket:[{inode}]" for inode in inodes}
    seen: set[str] = set()
    for pid_dir in Path("/proc").iterdir():
        if not pid_dir.name.isdigit():
            continue
        with contextlib.suppress(OSError):
            for fd in (pid_dir / "fd").iterdir():
                with contextlib.suppress(OSError):
                    target = os.readlink(fd)
                    if target in wanted:
                        seen.add(target)
                        pid = int(pid_dir.name)
                        command = (pid_dir / "comm").read_text().strip()
                        owners[pid] = PortOwner(pid, command)
    if seen != wanted and not owners:
        return [PortOwner(0, "a process this user may not inspect")]
    return sorted(owners.values(), key=lambda owner: owner.pid)


def firewall_rules_for(port: int) -> list[str] | None:
    """The nftables rules that drop or reject traffic to ``port`` (``nft list ruleset``, which
    shows iptables-nft rules too); None when nft is missing or may not be read."""
    nft = shutil.which("nft")
    if nft is None:
        return None
    try:
        listing = subprocess.run(
            [nft, "list", "ruleset"], capture_output=True, text=True, timeout=5, check=True
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    rules = []
    for line in listing.splitlines():
        words = line.split()
        if ("drop" in words or "reject" in words) and _mentions_port(words, port):
            rules.append(line.strip())
    return rules


def firewall_fix(port: int) -> str:
    """The fix naming the first nftables rule that drops ``port``, or "" when none does."""
    rules = firewall_rules_for(port) or []
    if not rules:
        return ""
    return f"this PC's firewall drops udp port {port} (nftables: {rules[0]!r}): remove the rule"


def _mentions_port(words: list[str], port: int) -> bool:
    for at, word in enumerate(words[:-1]):
        if word not in ("dport", "sport"):
            continue
        value = words[at + 1]
        if value == "{":  # a set: { 1510, 1511 }
            rest = words[at + 2 :]
            value = " ".join(rest[: rest.index("}")] if "}" in rest else rest)
        if _port_in(value, port):
            return True
    return False


def _port_in(text: str, port: int) -> bool:
    for part in text.replace(" ", "").strip("{},").split(","):
        low, _, high = part.strip().partition("-")
        with contextlib.suppress(ValueError):
            if int(low) <= port <= int(high or low):
                return True
    return False
