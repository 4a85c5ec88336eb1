"""Link-layer frames <-> UDP datagrams: synthetic Ethernet/IPv4/UDP headers for our captures,
and UDP extraction from the link types captures commonly use (pure bytes, no sockets)."""

from __future__ import annotations

import functools
import ipaddress
import struct
from dataclasses import dataclass

from mocapbench.motion import MocapbenchError

# Link types (tcpdump.org/linktypes.html).
LINKTYPE_NULL = 0  # BSD loopback: 4-byte address family in the writer's byte order
LINKTYPE_ETHERNET = 1
LINKTYPE_RAW = 101  # raw IPv4/IPv6 (DLT_RAW is 12 or 14 on some systems)
LINKTYPE_LINUX_SLL = 113
LINKTYPE_IPV4 = 228
LINKTYPE_IPV6 = 229
LINKTYPE_LINUX_SLL2 = 276
RAW_IP_LINKTYPES = frozenset({LINKTYPE_RAW, 12, 14, LINKTYPE_IPV4, LINKTYPE_IPV6})

ETHERTYPE_IPV4 = 0x0800
ETHERTYPE_IPV6 = 0x86DD
ETHERTYPE_VLAN = (0x8100, 0x88A8)
IPPROTO_UDP = 17
MAX_UDP_PAYLOAD = 65535 - 20 - 8

Address = tuple[str, int]

_SENDER_MAC = bytes.fromhex("020000000001")  # locally administered, clearly synthetic
_RECEIVER_MAC = bytes.fromhex("020000000002")


class PacketError(MocapbenchError):
    """A datagram that cannot be put into a synthetic IPv4/UDP packet."""


@dataclass(frozen=True, slots=True)
class UdpDatagram:
    """One UDP datagram of a capture, with its capture time in ns since the Unix epoch."""

    timestamp_ns: int
    source: Address
    destination: Address
    payload: bytes


@functools.lru_cache(maxsize=256)
def _destination_mac(address: ipaddress.IPv4Address) -> bytes:
    if address.is_multicast:  # RFC 1112: 01:00:5e + low 23 bits of the group
        low = int(address) & 0x7FFFFF
        return bytes((0x01, 0x00, 0x5E)) + low.to_bytes(3, "big")
    if address == ipaddress.IPv4Address("255.255.255.255"):
        return b"\xff" * 6
    return _RECEIVER_MAC


@functools.lru_cache(maxsize=256)
def _ipv4(text: str) -> ipaddress.IPv4Address:
    """Parsed once per address: a stream repeats the same two for every datagram."""
    return ipaddress.IPv4Address(text)


def ethernet_ipv4_udp(
    payload: bytes, source: Address, destination: Address, ident: int = 0
) -> bytes:
    """``payload`` wrapped in Ethernet II, IPv4 (checksummed) and UDP (checksum 0 = none,
    which IPv4 allows) headers, so Wireshark and tshark dissect it by port."""
    if len(payload) > MAX_UDP_PAYLOAD:
        raise PacketError(
            f"a UDP payload holds at most {MAX_UDP_PAYLOAD} bytes, got {len(payload)}"
        )
    ethernet, addresses, fixed_sum = _route(source, destination)
    total_length = 28 + len(payload)  # IPv4 20 + UDP 8 + payload
    ident &= 0xFFFF
    total = fixed_sum + total_length + ident
    while total > 0xFFFF:
        total = (total & 0xFFFF) + (total >> 16)
    ip = _IP_HEAD.pack(0x45, 0, total_length, ident, 0x4000, 64, IPPROTO_UDP, ~total & 0xFFFF)
    udp = _UDP_HEAD.pack(source[1], destination[1], 8 + len(payload), 0)
    return b"".join((ethernet, ip, addresses, udp, payload))


_IP_HEAD = struct.Struct("!BBHHHBBH")  # the IPv4 header up to the addresses
_UDP_HEAD = struct.Struct("!HHHH")


@functools.lru_cache(maxsize=256)
def _route(source: Address, destination: Address) -> tuple[bytes, bytes, int]:
    """What a stream repeats for every datagram: the Ethernet header, the two addresses, and
    the sum of the IPv4 header words that do not change (the checksum adds the rest)."""
    try:
        src_ip = _ipv4(source[0])
        dst_ip = _ipv4(destination[0])
    except ValueError as exc:
        raise PacketError(f"not an IPv4 address: {exc}") from None
    ethernet = _destination_mac(dst_ip) + _SENDER_MAC + struct.pack("!H", ETHERTYPE_IPV4)
    addresses = src_ip.packed + dst_ip.packed
    fixed = _IP_HEAD.pack(0x45, 0, 0, 0, 0x4000, 64, IPPROTO_UDP, 0) + addresses
    return ethernet, addresses, sum(struct.unpack("!10H", fixed))


def _udp(transport: bytes, src_ip: str, dst_ip: str, timestamp_ns: int) -> UdpDatagram | None:
    if len(transport) < 8:
        return None
    src_port, dst_port, length = struct.unpack_from("!HHH", transport)
    if length < 8:
        return None
    payload = transport[8:length]  # a snap length may have cut it: keep what was captured
    return UdpDatagram(timestamp_ns, (src_ip, src_port), (dst_ip, dst_port), payload)


def _from_ip(packet: bytes, timestamp_ns: int) -> UdpDatagram | None:
    if not packet:
        return None
    version = packet[0] >> 4
    if version == 4:
        if len(packet) < 20:
            return None
        header_len = (packet[0] & 0x0F) * 4
        total_len, flags_fragment, protocol = struct.unpack_from("!H2xHxB", packet, 2)
        if protocol != IPPROTO_UDP or header_len < 20 or flags_fragment & 0x3FFF:
            return None  # not UDP, or a fragment (no reassembly)
        end = min(total_len, len(packet)) if total_len >= header_len else len(packet)
        src = str(ipaddress.IPv4Address(packet[12:16]))
        dst = str(ipaddress.IPv4Address(packet[16:20]))
        return _udp(packet[header_len:end], src, dst, timestamp_ns)
    if version == 6:
        if len(packet) < 40 or packet[6] != IPPROTO_UDP:
            return None  # extension headers are not followed
        src = str(ipaddress.IPv6Address(packet[8:24]))
        dst = str(ipaddress.IPv6Address(packet[24:40]))
        return _udp(packet[40:], src, dst, timestamp_ns)
    return None


def _from_ethertype(ethertype: int, rest: bytes, timestamp_ns: int) -> UdpDatagram | None:
    while ethertype in ETHERTYPE_VLAN and len(rest) >= 4:
        ethertype = struct.unpack_from("!H", rest, 2)[0]
        rest = rest[4:]
    if ethertype in (ETHERTYPE_IPV4, ETHERTYPE_IPV6):
        return _from_ip(rest, timestamp_ns)
    return None


def udp_datagram(linktype: int, frame: bytes, timestamp_ns: int) -> UdpDatagram | None:
    """The UDP datagram in one captured frame, or None when it is not UDP over IP."""
    if linktype == LINKTYPE_ETHERNET and len(frame) >= 14:
        return _from_ethertype(struct.unpack_from("!H", frame, 12)[0], frame[14:], timestamp_ns)
    if linktype in RAW_IP_LINKTYPES:
        return _from_ip(frame, timestamp_ns)
    if linktype == LINKTYPE_NULL and len(frame) >= 4:
        return _from_ip(frame[4:], timestamp_ns)  # the IP version nibble tells v4 from v6
    if linktype == LINKTYPE_LINUX_SLL and len(frame) >= 16:
        return _from_ethertype(struct.unpack_from("!H", frame, 14)[0], frame[16:], timestamp_ns)
    if linktype == LINKTYPE_LINUX_SLL2 and len(frame) >= 20:
        return _from_ethertype(struct.unpack_from("!H", frame, 0)[0], frame[20:], timestamp_ns)
    return None
