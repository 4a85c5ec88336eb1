"""A small XDF writer for tests (pyxdf reads only): the chunk layout of the XDF specification
(sccn/xdf wiki, "Specifications"): magic ``XDF:``, then chunks of [length-byte count][length]
[tag uint16][content]; FileHeader (1), StreamHeader (2), Samples (3), ClockOffset (4) and
StreamFooter (6). Numeric samples only, each with its time stamp. Checked against pyxdf in
tests/adapters/lsl/test_xdf.py: what is written here is what pyxdf reads."""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FILE_HEADER, STREAM_HEADER, SAMPLES, CLOCK_OFFSET, STREAM_FOOTER = 1, 2, 3, 4, 6
FORMATS = {"double64": "<f8", "float32": "<f4", "int32": "<i4", "int16": "<i2"}


def _varlen(value: int) -> bytes:
    """XDF's variable-length integer: one byte saying 1, 4 or 8, then the value."""
    if value < 256:
        return struct.pack("<BB", 1, value)
    if value < 2**32:
        return struct.pack("<BI", 4, value)
    return struct.pack("<BQ", 8, value)


def _chunk(tag: int, content: bytes) -> bytes:
    return _varlen(len(content) + 2) + struct.pack("<H", tag) + content


@dataclass
class XdfStreamData:
    """One stream: its ``<info>`` header XML, samples (T, C), time stamps, clock offsets as
    (collection time, offset value) pairs."""

    stream_id: int
    header_xml: str
    samples: np.ndarray
    time_stamps: np.ndarray
    channel_format: str = "double64"
    clock_offsets: Sequence[tuple[float, float]] = field(default_factory=list)


def write_xdf(path: Path, streams: Sequence[XdfStreamData], chunk_samples: int = 50) -> None:
    out = bytearray(b"XDF:")
    out += _chunk(FILE_HEADER, b'<?xml version="1.0"?><info><version>1.0</version></info>')
    for s in streams:
        out += _chunk(STREAM_HEADER, struct.pack("<I", s.stream_id) + s.header_xml.encode())
    for s in streams:
        dtype = np.dtype(FORMATS[s.channel_format])
        for start in range(0, len(s.samples), chunk_samples):
            rows = s.samples[start : start + chunk_samples]
            body = bytearray(struct.pack("<I", s.stream_id) + _varlen(len(rows)))
            for row, stamp in zip(rows, s.time_stamps[start : start + chunk_samples], strict=True):
                body += struct.pack("<Bd", 8, float(stamp)) + np.asarray(row, dtype).tobytes()
            out += _chunk(SAMPLES, bytes(body))
        for when, value in s.clock_offsets:
            out += _chunk(CLOCK_OFFSET, struct.pack("<Idd", s.stream_id, when, value))
    for s in streams:
        footer = (
            f'<?xml version="1.0"?><info><first_timestamp>{s.time_stamps[0]!r}</first_timestamp>'
            f"<last_timestamp>{s.time_stamps[-1]!r}</last_timestamp>"
            f"<sample_count>{len(s.samples)}</sample_count></info>"
        )
        out += _chunk(STREAM_FOOTER, struct.pack("<I", s.stream_id) + footer.encode())
    path.write_bytes(bytes(out))


def stream_header(
    name: str,
    kind: str,
    channel_count: int,
    rate: float,
    channel_format: str = "double64",
    desc: str = "",
    source_id: str = "",
) -> str:
    return (
        f'<?xml version="1.0"?><info><name>{name}</name><type>{kind}</type>'
        f"<channel_count>{channel_count}</channel_count><nominal_srate>{rate!r}</nominal_srate>"
        f"<channel_format>{channel_format}</channel_format><source_id>{source_id}</source_id>"
        f"<desc>{desc}</desc></info>"
    )
