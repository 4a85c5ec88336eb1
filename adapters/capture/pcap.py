"""Capture files: a pcapng writer, and a reader for pcap (µs and ns) and pcapng, either byte
order, several interfaces and sections (pure file format, no sockets).

Each packet is one whole Enhanced Packet Block written with a single ``write``: a file cut by
``kill -9`` ends with whole blocks, at most a partial last one, which the reader reports as
``truncated`` and drops instead of failing.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from mocapbench.motion import SOFTWARE_VERSION, MocapbenchError

from .packets import LINKTYPE_ETHERNET, Address, UdpDatagram, ethernet_ipv4_udp, udp_datagram

logger = logging.getLogger(__name__)

PCAPNG_SHB = 0x0A0D0D0A
PCAPNG_IDB = 0x00000001
PCAPNG_PB = 0x00000002  # obsolete Packet Block
PCAPNG_SPB = 0x00000003
PCAPNG_EPB = 0x00000006
BYTE_ORDER_MAGIC = 0x1A2B3C4D
OPT_ENDOFOPT = 0
OPT_SHB_USERAPPL = 4
OPT_IF_NAME = 2
OPT_IF_TSRESOL = 9
OPT_IF_TSOFFSET = 14
PCAP_MAGIC_US = 0xA1B2C3D4
PCAP_MAGIC_NS = 0xA1B23C4D
MAX_BLOCK_BYTES = 16 * 1024 * 1024  # far above any real packet; a larger one is corruption


class CaptureFormatError(MocapbenchError):
    """A file that is not a pcap/pcapng capture, or is corrupt (the cause is in the message)."""


@dataclass(frozen=True, slots=True)
class CapturedPacket:
    """One captured link-layer frame; ``timestamp_ns`` since the Unix epoch."""

    timestamp_ns: int
    linktype: int
    data: bytes


# -- writing ------------------------------------------------------------------------------------


def _option(code: int, value: bytes) -> bytes:
    padding = b"\0" * (-len(value) % 4)
    return struct.pack("<HH", code, len(value)) + value + padding


def _block(block_type: int, body: bytes) -> bytes:
    length = 12 + len(body)
    return struct.pack("<II", block_type, length) + body + struct.pack("<I", length)


class PcapngWriter:
    """Writes one section with one interface (nanosecond timestamps) to a binary stream."""

    def __init__(
        self,
        stream: BinaryIO,
        *,
        linktype: int = LINKTYPE_ETHERNET,
        snaplen: int = 0,
        interface_name: str = "mocapbench",
    ) -> None:
        self._stream = stream
        self._ident = 0
        application = f"mocapbench {SOFTWARE_VERSION}".encode()
        shb_options = _option(OPT_SHB_USERAPPL, application) + _option(OPT_ENDOFOPT, b"")
        # section length -1: unknown, the file is appended to as packets arrive
        shb = struct.pack("<IHHq", BYTE_ORDER_MAGIC, 1, 0, -1) + shb_options
        idb_options = (
            _option(OPT_IF_NAME, interface_name.encode())
            + _option(OPT_IF_TSRESOL, bytes([9]))
            + _option(OPT_ENDOFOPT, b"")
        )
        idb = struct.pack("<HHI", linktype, 0, snaplen) + idb_options
        stream.write(_block(PCAPNG_SHB, shb) + _block(PCAPNG_IDB, idb))

    def write_packet(self, data: bytes, timestamp_ns: int) -> None:
        """One frame of the interface's link type, in a single write."""
        header = struct.pack(
            "<IIIII", 0, (timestamp_ns >> 32) & 0xFFFFFFFF, timestamp_ns & 0xFFFFFFFF,
            len(data), len(data),
        )  # fmt: skip
        self._stream.write(_block(PCAPNG_EPB, header + data + b"\0" * (-len(data) % 4)))

    def write_udp(
        self, payload: bytes, source: Address, destination: Address, timestamp_ns: int
    ) -> None:
        """A UDP datagram with synthetic Ethernet/IPv4/UDP headers (original addresses/ports)."""
        self._ident += 1
        self.write_packet(
            ethernet_ipv4_udp(payload, source, destination, self._ident), timestamp_ns
        )

    def flush(self) -> None:
        self._stream.flush()


# -- reading ------------------------------------------------------------------------------------


@dataclass
class _Interface:
    linktype: int
    units_per_second: int = 1_000_000
    offset_s: int = 0

    def to_ns(self, ticks: int) -> int:
        return self.offset_s * 1_000_000_000 + ticks * 1_000_000_000 // self.units_per_second


class CaptureReader:
    """Iterates the packets of a pcap or pcapng stream; ``truncated`` tells whether the file
    ended inside a packet (a writer killed mid-write), ``skipped_blocks`` counts blocks that
    carry no timestamped packet (statistics, name resolution, simple packets ...)."""

    def __init__(self, stream: BinaryIO, name: str = "capture") -> None:
        self._stream = stream
        self.name = name
        self.truncated = False
        self.skipped_blocks = 0
        self.format = ""

    def __iter__(self) -> Iterator[CapturedPacket]:
        head = self._stream.read(4)
        if len(head) < 4:
            raise CaptureFormatError(f"{self.name}: too short to be a capture file")
        if struct.unpack("<I", head)[0] == PCAPNG_SHB:
            self.format = "pcapng"
            yield from self._pcapng(head)
            return
        for endian in "<>":
            magic = struct.unpack(endian + "I", head)[0]
            if magic in (PCAP_MAGIC_US, PCAP_MAGIC_NS):
                self.format = "pcap"
                yield from self._pcap(endian, magic == PCAP_MAGIC_NS)
                return
        raise CaptureFormatError(f"{self.name}: not a pcap or pcapng file (magic {head.hex()})")

    def _read_exactly(self, size: int) -> bytes | None:
        data = self._stream.read(size)
        if len(data) < size:
            if data:
                self.truncated = True
                logger.warning("%s: ends inside a packet (%d bytes dropped)", self.name, len(data))
            return None
        return data

    # pcap: 24-byte header, then 16-byte record headers
    def _pcap(self, endian: str, nanoseconds: bool) -> Iterator[CapturedPacket]:
        header = self._read_exactly(20)
        if header is None:
            raise CaptureFormatError(f"{self.name}: pcap header is cut short")
        linktype = struct.unpack(endian + "HHiIII", header)[5] & 0x0FFFFFFF
        scale = 1 if nanoseconds else 1000
        while True:
            record = self._read_exactly(16)
            if record is None:
                return
            seconds, fraction, captured, _original = struct.unpack(endian + "IIII", record)
            if captured > MAX_BLOCK_BYTES:
                raise CaptureFormatError(f"{self.name}: corrupt pcap record ({captured} bytes)")
            data = self._read_exactly(captured)
            if data is None:
                return
            yield CapturedPacket(seconds * 1_000_000_000 + fraction * scale, linktype, data)

    # pcapng: blocks of type, length, body, length; the SHB's byte-order magic sets the order
    def _pcapng(self, first_type: bytes) -> Iterator[CapturedPacket]:
        endian = "<"
        interfaces: list[_Interface] = []
        type_bytes: bytes | None = first_type
        while True:
            if type_bytes is None:
                type_bytes = self._read_exactly(4)
                if type_bytes is None:
                    return
            length_bytes = self._read_exactly(4)
            if length_bytes is None:
                return
            prefix = b""
            if struct.unpack("<I", type_bytes)[0] == PCAPNG_SHB:  # the same in both orders
                prefix = self._read_exactly(4) or b""
                endian = self._section_endian(prefix)
                interfaces = []
            block_type = struct.unpack(endian + "I", type_bytes)[0]
            length = struct.unpack(endian + "I", length_bytes)[0]
            type_bytes = None
            if length < 12 + len(prefix) or length % 4 or length > MAX_BLOCK_BYTES:
                raise CaptureFormatError(f"{self.name}: corrupt pcapng block length {length}")
            rest = self._read_exactly(length - 8 - len(prefix))
            if rest is None:
                return
            packet = self._pcapng_block(endian, block_type, (prefix + rest)[:-4], interfaces)
            if packet is not None:
                yield packet

    def _section_endian(self, magic: bytes) -> str:
        for endian in "<>":
            if len(magic) == 4 and struct.unpack(endian + "I", magic)[0] == BYTE_ORDER_MAGIC:
                return endian
        raise CaptureFormatError(f"{self.name}: bad pcapng byte-order magic {magic.hex()}")

    def _pcapng_block(
        self, endian: str, block_type: int, body: bytes, interfaces: list[_Interface]
    ) -> CapturedPacket | None:
        try:
            if block_type == PCAPNG_SHB:
                return None
            if block_type == PCAPNG_IDB:
                interfaces.append(self._interface(endian, body))
                return None
            if block_type == PCAPNG_EPB:
                iface, high, low, captured, _ = struct.unpack_from(endian + "IIIII", body)
                return self._packet(interfaces, iface, (high << 32) | low, body[20 : 20 + captured])
            if block_type == PCAPNG_PB:
                iface, _drops, high, low, captured, _ = struct.unpack_from(endian + "HHIIII", body)
                return self._packet(interfaces, iface, (high << 32) | low, body[20 : 20 + captured])
        except struct.error:
            raise CaptureFormatError(
                f"{self.name}: block of type {block_type:#x} is too short"
            ) from None
        self.skipped_blocks += 1
        return None

    def _packet(
        self, interfaces: list[_Interface], iface: int, ticks: int, data: bytes
    ) -> CapturedPacket:
        if iface >= len(interfaces):
            raise CaptureFormatError(f"{self.name}: packet on undeclared interface {iface}")
        interface = interfaces[iface]
        return CapturedPacket(interface.to_ns(ticks), interface.linktype, data)

    def _interface(self, endian: str, body: bytes) -> _Interface:
        linktype, _reserved, _snaplen = struct.unpack_from(endian + "HHI", body)
        interface = _Interface(linktype)
        offset = 8
        while offset + 4 <= len(body):
            code, size = struct.unpack_from(endian + "HH", body, offset)
            value = body[offset + 4 : offset + 4 + size]
            offset += 4 + size + (-size % 4)
            if code == OPT_ENDOFOPT:
                break
            if code == OPT_IF_TSRESOL and size >= 1:
                exponent = value[0] & 0x7F
                interface.units_per_second = (2 if value[0] & 0x80 else 10) ** exponent
            elif code == OPT_IF_TSOFFSET and size >= 8:
                interface.offset_s = struct.unpack(endian + "q", value[:8])[0]
        return interface


@dataclass
class UdpCapture:
    """The UDP datagrams of a capture, and what was not one."""

    datagrams: list[UdpDatagram]
    not_udp: int
    truncated: bool
    format: str


def read_udp(path: Path, port: int | None = None) -> UdpCapture:
    """The UDP datagrams in ``path`` (only those to ``port`` when given), in file order."""
    datagrams: list[UdpDatagram] = []
    not_udp = 0
    try:
        stream = open(path, "rb")  # noqa: SIM115  (closed below; the reader needs it open)
    except OSError as exc:
        raise CaptureFormatError(f"cannot open {path}: {exc.strerror}") from None
    with stream:
        reader = CaptureReader(stream, str(path))
        for packet in reader:
            datagram = udp_datagram(packet.linktype, packet.data, packet.timestamp_ns)
            if datagram is None or (port is not None and datagram.destination[1] != port):
                not_udp += 1
                continue
            datagrams.append(datagram)
    return UdpCapture(datagrams, not_udp, reader.truncated, reader.format)
