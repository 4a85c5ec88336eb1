"""pcapng writer and pcap/pcapng reader, checked against tshark/editcap where installed."""

from __future__ import annotations

import io
import shutil
import struct
import subprocess
from pathlib import Path

import pytest

from mocapbench.adapters.capture.packets import (
    LINKTYPE_ETHERNET,
    LINKTYPE_NULL,
    LINKTYPE_RAW,
    ethernet_ipv4_udp,
    udp_datagram,
)
from mocapbench.adapters.capture.pcap import (
    CaptureFormatError,
    CaptureReader,
    PcapngWriter,
    read_udp,
)

needs_tshark = pytest.mark.skipif(
    shutil.which("tshark") is None or shutil.which("editcap") is None,
    reason="tshark/editcap not installed (make install-tools, or apt-get install tshark)",
)

T0 = 1_765_000_000_123_456_789  # ns since the epoch, with a nanosecond part
PAYLOADS = [b"fr 1\r\n6d 0\r\n\0", b"x" * 1473, b"", b"fr 3\r\n\0"]


def write_capture(path: Path) -> None:
    with open(path, "wb") as stream:
        writer = PcapngWriter(stream)
        for i, payload in enumerate(PAYLOADS):
            writer.write_udp(payload, ("10.0.0.7", 50107), ("239.1.2.3", 5000), T0 + i * 8_333_333)


def tshark_fields(path: Path, *fields: str) -> list[list[str]]:
    args = ["tshark", "-r", str(path), "-T", "fields", "-E", "separator=|"]
    for field in fields:
        args += ["-e", field]
    out = subprocess.run(args, capture_output=True, text=True, check=True, timeout=60).stdout
    return [line.split("|") for line in out.splitlines()]


@needs_tshark
def test_tshark_reads_our_pcapng_with_addresses_ports_times_and_payloads(tmp_path: Path) -> None:
    path = tmp_path / "dtrack.pcapng"
    write_capture(path)
    rows = tshark_fields(
        path, "frame.time_epoch", "ip.src", "ip.dst", "udp.srcport", "udp.dstport",
        "udp.length", "ip.checksum.status", "eth.dst", "udp.payload",
    )  # fmt: skip
    assert len(rows) == len(PAYLOADS)
    for i, (epoch, src, dst, sport, dport, length, ip_ok, eth_dst, payload) in enumerate(rows):
        expected_ns = T0 + i * 8_333_333
        seconds, fraction = epoch.split(".")
        assert int(seconds) * 10**9 + int(fraction.ljust(9, "0")[:9]) == expected_ns
        assert (src, dst, sport, dport) == ("10.0.0.7", "239.1.2.3", "50107", "5000")
        assert int(length) == 8 + len(PAYLOADS[i])
        assert eth_dst == "01:00:5e:01:02:03"  # multicast MAC of the group
        assert ip_ok in ("", "2")  # unverified: checksum validation is off by default
        assert bytes.fromhex(payload.replace(":", "")) == PAYLOADS[i]


@needs_tshark
def test_ip_header_checksum_is_valid_for_tshark(tmp_path: Path) -> None:
    path = tmp_path / "one.pcapng"
    write_capture(path)
    out = subprocess.run(
        ["tshark", "-r", str(path), "-o", "ip.check_checksum:TRUE", "-T", "fields",
         "-e", "ip.checksum.status"],
        capture_output=True, text=True, check=True, timeout=60,
    ).stdout.split()  # fmt: skip
    assert out == ["1"] * len(PAYLOADS)  # Wireshark: 0 bad, 1 good, 2 unverified


def roundtrip_expectations(path: Path) -> None:
    capture = read_udp(path)
    assert [d.payload for d in capture.datagrams] == PAYLOADS
    assert [d.timestamp_ns for d in capture.datagrams] == [
        T0 + i * 8_333_333 for i in range(len(PAYLOADS))
    ]
    assert capture.datagrams[0].source == ("10.0.0.7", 50107)
    assert capture.datagrams[0].destination == ("239.1.2.3", 5000)


def test_our_reader_reads_our_writer(tmp_path: Path) -> None:
    path = tmp_path / "ours.pcapng"
    write_capture(path)
    roundtrip_expectations(path)
    assert read_udp(path, port=5001).datagrams == []


@needs_tshark
@pytest.mark.parametrize("file_type", ["pcap", "nsecpcap", "pcapng"])
def test_reader_reads_files_written_by_editcap(tmp_path: Path, file_type: str) -> None:
    ours = tmp_path / "ours.pcapng"
    write_capture(ours)
    converted = tmp_path / f"converted.{file_type}"
    subprocess.run(["editcap", "-F", file_type, str(ours), str(converted)], check=True, timeout=60)
    capture = read_udp(converted)
    assert capture.format == ("pcapng" if file_type == "pcapng" else "pcap")
    assert [d.payload for d in capture.datagrams] == PAYLOADS
    stamps = [d.timestamp_ns for d in capture.datagrams]
    resolution = 1000 if file_type == "pcap" else 1  # classic pcap keeps microseconds
    assert stamps == [(T0 + i * 8_333_333) // resolution * resolution for i in range(4)]


def ip_packet(payload: bytes) -> bytes:
    return ethernet_ipv4_udp(payload, ("192.168.1.5", 4000), ("192.168.1.9", 5000))[14:]


@needs_tshark
def test_raw_ip_link_type_in_pcapng_and_pcap(tmp_path: Path) -> None:
    raw = tmp_path / "raw.pcapng"
    with open(raw, "wb") as stream:
        writer = PcapngWriter(stream, linktype=LINKTYPE_RAW)
        for i, payload in enumerate(PAYLOADS):
            writer.write_packet(ip_packet(payload), T0 + i * 1000)
    assert [r[0] for r in tshark_fields(raw, "udp.dstport")] == ["5000"] * 4
    as_pcap = tmp_path / "raw.pcap"
    subprocess.run(["editcap", "-F", "pcap", str(raw), str(as_pcap)], check=True, timeout=60)
    for path in (raw, as_pcap):
        assert [d.payload for d in read_udp(path).datagrams] == PAYLOADS


def big_endian_pcap(packets: list[bytes], linktype: int) -> bytes:
    out = struct.pack(">IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, linktype)
    for i, data in enumerate(packets):
        out += struct.pack(">IIII", 1_765_000_000 + i, 250_000, len(data), len(data)) + data
    return out


def test_big_endian_pcap_with_bsd_loopback_link_type(tmp_path: Path) -> None:
    path = tmp_path / "be.pcap"
    path.write_bytes(
        big_endian_pcap([b"\0\0\0\x02" + ip_packet(p) for p in PAYLOADS], LINKTYPE_NULL)
    )
    capture = read_udp(path)
    assert [d.payload for d in capture.datagrams] == PAYLOADS
    assert capture.datagrams[1].timestamp_ns == (1_765_000_001 * 10**9) + 250_000_000


def test_a_file_cut_inside_a_packet_keeps_the_whole_packets_before(tmp_path: Path) -> None:
    path = tmp_path / "cut.pcapng"
    write_capture(path)
    data = path.read_bytes()
    path.write_bytes(data[:-10])
    capture = read_udp(path)
    assert capture.truncated
    assert [d.payload for d in capture.datagrams] == PAYLOADS[:-1]


def test_non_udp_packets_are_counted_not_returned(tmp_path: Path) -> None:
    tcp = bytearray(ethernet_ipv4_udp(b"abc", ("1.1.1.1", 1), ("2.2.2.2", 2)))
    tcp[14 + 9] = 6  # protocol: TCP
    arp = bytes(12) + b"\x08\x06" + bytes(28)
    stream = io.BytesIO()
    writer = PcapngWriter(stream)
    writer.write_packet(bytes(tcp), T0)
    writer.write_packet(arp, T0 + 1)
    writer.write_udp(b"ok", ("1.1.1.1", 1), ("2.2.2.2", 2), T0 + 2)
    packets = list(CaptureReader(io.BytesIO(stream.getvalue())))
    assert [udp_datagram(p.linktype, p.data, p.timestamp_ns) is None for p in packets] == [
        True,
        True,
        False,
    ]
    assert packets[0].linktype == LINKTYPE_ETHERNET


@pytest.mark.parametrize(
    ("content", "cause"),
    [
        (b"", "too short"),
        (b"GIF89a....", "not a pcap or pcapng file"),
        (b"\x0a\x0d\x0d\x0a\x1c\x00\x00\x00\x00\x00\x00\x00", "byte-order magic"),
        (b"\x0a\x0d\x0d\x0a\x0d\x00\x00\x00\x4d\x3c\x2b\x1a", "block length"),
    ],
)
def test_a_file_that_is_not_a_capture_names_the_cause(
    tmp_path: Path, content: bytes, cause: str
) -> None:
    path = tmp_path / "bad.pcapng"
    path.write_bytes(content)
    with pytest.raises(CaptureFormatError, match=cause):
        read_udp(path)


def test_missing_file_is_a_user_error(tmp_path: Path) -> None:
    with pytest.raises(CaptureFormatError, match="cannot open"):
        read_udp(tmp_path / "absent.pcapng")


@pytest.mark.skipif(shutil.which("text2pcap") is None, reason="text2pcap (Wireshark) not installed")
@pytest.mark.parametrize("ip_option", [["-4", "10.1.1.1,10.1.1.2"], ["-6", "fe80::1,ff02::1"]])
def test_udp_over_ipv4_and_ipv6_from_text2pcap(tmp_path: Path, ip_option: list[str]) -> None:
    payload = b"fr 1\r\n6d 0\r\n\0"
    hexdump = tmp_path / "dump.txt"
    hexdump.write_text("0000 " + " ".join(f"{b:02x}" for b in payload) + "\n")
    path = tmp_path / "third_party.pcapng"
    subprocess.run(
        ["text2pcap", "-q", "-n", "-u", "50107,5000", *ip_option, str(hexdump), str(path)],
        check=True, timeout=60, capture_output=True,
    )  # fmt: skip
    (datagram,) = read_udp(path).datagrams
    source, destination = ip_option[1].split(",")
    assert datagram.payload == payload
    assert datagram.source == (source, 50107) and datagram.destination == (destination, 5000)
