"""Frames file (``.mcf``): an append-only, crash-safe record of decoded canonical Frames.

TCP and SDK sources deliver values, not datagrams that could go to pcapng, so what is recorded
is what the client decoded: the skeleton once, then every Frame as it arrived, with tag records
(marks) in stream order. The layout is documented in docs/frame-file.md; in short::

    file    = magic "\\x89MCF\\r\\n\\x1a\\n" (8 bytes), uint32 version (1), record*
    record  = header (12 bytes): "R\\xec", uint8 type, uint8 flags (0), uint32 payload length,
                                 uint32 CRC32 of the 8 bytes before it
              payload, uint32 CRC32 of type + flags + length + payload
    types   = 1 header (JSON: skeleton, meta), 2 frame (binary), 3 mark (JSON)

All integers little-endian. A frame payload is ``int64 frame_number, float64 source_time,
int64 host_time_ns``, then ``position (J,3)`` and ``orientation (J,4)`` as float64 and
``valid (J,)`` as one byte per joint. float64 because a recording must give back exactly the
values the live run used (a float32 copy would differ from the Frames that were scored, by up
to 0.06 µm at 1 m and more farther out, and break the "same Take" guarantee) and because the
bytes are cheap: 24 joints are 1.4 kB a frame, 0.35 MB/s at 250 Hz.

Every record is written with one ``write`` and flushed to the operating system at once (unless
``flush_every_s`` asks for less), so a ``kill -9`` of the writer loses nothing already written.
Reading keeps everything before a torn final record (``truncated=True``); damage anywhere else
raises :class:`FrameFileError` with the path and byte offset.
"""

from __future__ import annotations

import json
import logging
import math
import os
import struct
import time
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Self

import numpy as np

from mocapbench.motion import SOFTWARE_VERSION, Frame, MocapbenchError, Skeleton, Take, TakeMeta
from mocapbench.motion.jsonable import json_default

logger = logging.getLogger(__name__)

MAGIC = b"\x89MCF\r\n\x1a\n"  # PNG-style: catches text-mode and 7-bit transfers
FORMAT_VERSION = 1
FILE_HEADER = struct.Struct("<8sI")
RECORD_SYNC = b"R\xec"
RECORD_HEADER = struct.Struct("<2sBBII")  # sync, type, flags, payload length, header CRC
RECORD_CRC = struct.Struct("<I")
FRAME_HEAD = struct.Struct("<qdq")  # frame_number, source_time, host_time_ns
REC_HEADER, REC_FRAME, REC_MARK = 1, 2, 3
MAX_JSON_RECORD = 64 * 1024 * 1024  # a header or mark larger than this is damage, not data
SUFFIX = ".mcf"


class FrameFileError(MocapbenchError):
    """A frames file that cannot be written or read; names the path and the byte offset."""


@dataclass(frozen=True)
class FrameMark:
    """A tag in stream order: ``frame_index`` frames had been written before it."""

    label: str
    frame_index: int
    host_time_ns: int
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class FrameFileContent:
    """What a frames file holds. ``truncated``: a torn final record (a crash while writing
    it) was found and ignored; everything before it is here."""

    skeleton: Skeleton
    meta: dict[str, Any]
    frames: list[Frame]
    marks: list[FrameMark]
    truncated: bool
    path: Path | None = None

    def to_take(self, *, start: int = 0, stop: int | None = None) -> Take:
        """``frames[start:stop]`` as a Take (rate and system from the meta)."""
        rows = self.frames[start:stop]
        if not rows:
            where = f"{self.path}: " if self.path else ""
            raise FrameFileError(
                f"{where}no frames in [{start}:{stop}] ({len(self.frames)} frames in the file)"
            )
        return Take.from_frames(self.skeleton, rows, take_meta(self.meta))


def take_meta(meta: Mapping[str, Any]) -> TakeMeta:
    """The TakeMeta a frames file's meta describes (unknown keys go to ``extra``)."""
    known = {"system", "source", "rate_hz", "units", "up", "software_version"}
    rate = meta.get("rate_hz")
    return TakeMeta(
        system=str(meta.get("system", "unknown")),
        source=str(meta.get("source", "")),
        rate_hz=float(rate) if isinstance(rate, int | float) and math.isfinite(rate) else 0.0,
        units=str(meta.get("units", "m")),
        up=str(meta.get("up", "z")),
        software_version=str(meta.get("software_version", SOFTWARE_VERSION)),
        extra={k: v for k, v in meta.items() if k not in known},
    )


def _record(kind: int, payload: bytes) -> bytes:
    head = struct.pack("<2sBBI", RECORD_SYNC, kind, 0, len(payload))
    header = head + RECORD_CRC.pack(zlib.crc32(head))
    crc = zlib.crc32(payload, zlib.crc32(head[2:]))
    return header + payload + RECORD_CRC.pack(crc)


class FrameFileWriter:
    """``with FrameFileWriter(path, skeleton, meta={...}) as out: out.write(frame)``.

    The header (skeleton and meta, plus the software version and the host clocks at creation,
    so monotonic ``host_time_ns`` can be placed on the wall clock) is written and flushed at
    once. ``flush_every_s`` > 0 flushes frame records at most that often (marks are always
    flushed); 0, the default, flushes every record. An existing file is replaced.
    """

    def __init__(
        self,
        path: Path,
        skeleton: Skeleton,
        *,
        meta: Mapping[str, Any] | None = None,
        flush_every_s: float = 0.0,
    ) -> None:
        self.path = Path(path)
        self.skeleton = skeleton
        self.frames = 0
        self.bytes = 0
        self.flush_every_s = flush_every_s
        self._n_joints = skeleton.n_joints
        self._last_flush = time.monotonic()
        full_meta: dict[str, Any] = {
            "software_version": SOFTWARE_VERSION,
            "host_clock": {
                "monotonic_ns": time.monotonic_ns(),
                "time_ns": time.time_ns(),
                "hostname": os.uname().nodename if hasattr(os, "uname") else "",
            },
            **(meta or {}),
        }
        header = {
            "format": "mocapbench-frames",
            "version": FORMAT_VERSION,
            "dtype": "<f8",
            "skeleton": skeleton.to_dict(),
            "meta": full_meta,
        }
        try:
            payload = json.dumps(header, default=json_default).encode()
        except (TypeError, ValueError) as exc:
            raise FrameFileError(f"{self.path}: meta cannot be stored as JSON ({exc})") from None
        try:
            self._stream: BinaryIO | None = open(self.path, "wb")  # noqa: SIM115  (closed in close)
        except OSError as exc:
            raise FrameFileError(f"cannot create {self.path}: {exc.strerror}") from None
        self._append(FILE_HEADER.pack(MAGIC, FORMAT_VERSION) + _record(REC_HEADER, payload))
        self._flush()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._stream is None

    def write(self, frame: Frame) -> None:
        """Append ``frame`` (flushed to the OS at once unless ``flush_every_s`` says less)."""
        n = self._n_joints
        position = np.ascontiguousarray(frame.position, dtype="<f8")
        orientation = np.ascontiguousarray(frame.orientation, dtype="<f8")
        valid = np.ascontiguousarray(frame.valid, dtype=np.bool_)
        if position.shape != (n, 3) or orientation.shape != (n, 4) or valid.shape != (n,):
            raise FrameFileError(
                f"{self.path}: frame {frame.frame_number} has {position.shape[0]} joints, "
                f"the skeleton {n} (position {position.shape}, orientation {orientation.shape}, "
                f"valid {valid.shape})"
            )
        payload = b"".join(
            (
                FRAME_HEAD.pack(
                    int(frame.frame_number), float(frame.source_time), int(frame.host_time_ns)
                ),
                position.tobytes(),
                orientation.tobytes(),
                valid.view(np.uint8).tobytes(),
            )
        )
        self._append(_record(REC_FRAME, payload))
        self.frames += 1
        now = time.monotonic()
        if self.flush_every_s <= 0 or now - self._last_flush >= self.flush_every_s:
            self._flush()

    def mark(self, label: str, **info: Any) -> None:
        """A tag record in stream order (e.g. a stage's start or end); always flushed."""
        body = {
            "label": label,
            "frame_index": self.frames,
            "host_time_ns": time.monotonic_ns(),
            "info": info,
        }
        try:
            payload = json.dumps(body, default=json_default).encode()
        except (TypeError, ValueError) as exc:
            raise FrameFileError(f"{self.path}: mark {label!r} is not JSON ({exc})") from None
        self._append(_record(REC_MARK, payload))
        self._flush()

    def close(self) -> None:
        stream, self._stream = self._stream, None
        if stream is None:
            return
        try:
            stream.flush()
            os.fsync(stream.fileno())
        except OSError as exc:
            raise FrameFileError(f"{self.path}: cannot finish the file ({exc.strerror})") from None
        finally:
            stream.close()
        logger.debug("%s: %d frames, %d bytes", self.path, self.frames, self.bytes)

    def _append(self, data: bytes) -> None:
        if self._stream is None:
            raise FrameFileError(f"{self.path}: the frames file is closed")
        try:
            self._stream.write(data)
        except OSError as exc:
            raise FrameFileError(
                f"{self.path}: write failed at byte {self.bytes} ({exc.strerror})"
            ) from None
        self.bytes += len(data)

    def flush(self) -> None:
        """Hand what was written to the operating system now (a ``kill -9`` keeps it)."""
        if self._stream is not None:
            self._flush()

    def _flush(self) -> None:
        assert self._stream is not None
        try:
            self._stream.flush()
        except OSError as exc:
            raise FrameFileError(f"{self.path}: flush failed ({exc.strerror})") from None
        self._last_flush = time.monotonic()


def is_frame_file(head: bytes) -> bool:
    """Whether ``head`` (the first bytes of a file) starts a frames file."""
    return head[: len(MAGIC)] == MAGIC


class _Reader:
    """Walks the records of a frames file held in memory."""

    def __init__(self, path: Path, data: bytes) -> None:
        self.path = path
        self.data = data
        self.unknown_types: set[int] = set()

    def fail(self, offset: int, what: str) -> FrameFileError:
        return FrameFileError(f"{self.path}: {what} at byte {offset}")

    def records(self) -> tuple[list[tuple[int, int, memoryview]], bool]:
        """``(type, offset, payload)`` of every intact record and whether the tail was torn."""
        data, view = self.data, memoryview(self.data)
        size = len(data)
        if not (is_frame_file(data) or MAGIC.startswith(data)):
            raise FrameFileError(f"{self.path}: not a mocapbench frames file (bad magic)")
        if size < FILE_HEADER.size:
            raise self.fail(size, "file ends inside the file header (nothing recorded)")
        _, version = FILE_HEADER.unpack_from(data)
        if version != FORMAT_VERSION:
            raise FrameFileError(
                f"{self.path}: frames file version {version}; this build reads {FORMAT_VERSION}"
            )
        out: list[tuple[int, int, memoryview]] = []
        at = FILE_HEADER.size
        while at < size:
            if size - at < RECORD_HEADER.size:
                return out, True  # torn inside a record header
            sync, kind, flags, length, header_crc = RECORD_HEADER.unpack_from(data, at)
            if sync != RECORD_SYNC or zlib.crc32(view[at : at + 8]) != header_crc:
                if not any(view[at:]):
                    return out, True  # a zero-filled tail: blocks allocated, never written
                raise self.fail(at, "damaged record header")
            end = at + RECORD_HEADER.size + length + RECORD_CRC.size
            if end > size:
                return out, True  # torn inside the payload (length is CRC-checked)
            body = view[at + RECORD_HEADER.size : end - RECORD_CRC.size]
            (crc,) = RECORD_CRC.unpack_from(data, end - RECORD_CRC.size)
            expected = zlib.crc32(body, zlib.crc32(view[at + 2 : at + 8]))
            if crc != expected:
                if end == size:
                    return out, True  # the last record, not completely written
                raise self.fail(at, f"record checksum mismatch (type {kind}, {length} bytes)")
            if flags != 0:
                raise self.fail(at, f"record flags {flags:#x} unknown to this build")
            out.append((kind, at, body))
            at = end
        return out, False

    def json_record(self, offset: int, body: memoryview, what: str) -> dict[str, Any]:
        if len(body) > MAX_JSON_RECORD:
            raise self.fail(offset, f"{what} record of {len(body)} bytes")
        try:
            obj = json.loads(bytes(body))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise self.fail(offset, f"{what} record is not JSON ({exc})") from None
        if not isinstance(obj, dict):
            raise self.fail(offset, f"{what} record is not a JSON object")
        return obj


def _parse(
    path: Path,
) -> tuple[Skeleton, dict[str, Any], list[memoryview], list[FrameMark], bool, np.dtype[Any]]:
    """The header, the frame record payloads (not decoded), the marks and ``truncated``."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FrameFileError(f"cannot read {path}: {exc.strerror}") from None
    reader = _Reader(path, data)
    records, truncated = reader.records()
    if not records:
        raise reader.fail(FILE_HEADER.size, "no complete header record (nothing recorded)")
    kind, offset, body = records[0]
    if kind != REC_HEADER:
        raise reader.fail(offset, f"first record has type {kind}, not the header")
    header = reader.json_record(offset, body, "header")
    try:
        skeleton = Skeleton.from_dict(header["skeleton"])
        meta = dict(header.get("meta", {}))
        dtype = np.dtype(header.get("dtype", "<f8"))
    except (KeyError, TypeError, ValueError) as exc:
        raise reader.fail(offset, f"header record does not describe a skeleton ({exc})") from None
    n = skeleton.n_joints
    float_size = dtype.itemsize
    frame_size = FRAME_HEAD.size + 7 * n * float_size + n
    bodies: list[memoryview] = []
    marks: list[FrameMark] = []
    for kind, offset, body in records[1:]:
        if kind == REC_FRAME:
            if len(body) != frame_size:
                raise reader.fail(
                    offset, f"frame record of {len(body)} bytes; {n} joints need {frame_size}"
                )
            bodies.append(body)
        elif kind == REC_MARK:
            obj = reader.json_record(offset, body, "mark")
            try:
                marks.append(
                    FrameMark(
                        str(obj["label"]),
                        int(obj["frame_index"]),
                        int(obj["host_time_ns"]),
                        dict(obj.get("info", {})),
                    )
                )
            except (KeyError, TypeError, ValueError) as exc:
                raise reader.fail(offset, f"mark record lacks {exc}") from None
        elif kind == REC_HEADER:
            raise reader.fail(offset, "a second header record")
        elif kind not in reader.unknown_types:  # a later version's record: skip by length
            reader.unknown_types.add(kind)
            logger.info("%s: skipping records of unknown type %d", path, kind)
    if truncated:
        logger.warning("%s: torn final record ignored (the writer stopped mid-record)", path)
    return skeleton, meta, bodies, marks, truncated, dtype


def read_frame_file(path: Path) -> FrameFileContent:
    """Everything a frames file holds; a torn final record is dropped (``truncated``)."""
    skeleton, meta, bodies, marks, truncated, dtype = _parse(path)
    n = skeleton.n_joints
    frames = [_frame(body, n, dtype) for body in bodies]
    return FrameFileContent(skeleton, meta, frames, marks, truncated, Path(path))


@dataclass(frozen=True)
class FrameFileTimes:
    """A frames file's clocks without its poses: the numbers and times of every frame as
    arrays, the marks, and ``frames(start, stop)`` to decode a part of it (what the timing
    table of a long recording needs, at a fraction of ``read_frame_file``'s cost)."""

    skeleton: Skeleton
    meta: dict[str, Any]
    frame_number: np.ndarray[Any, np.dtype[np.int64]]
    source_time: np.ndarray[Any, np.dtype[np.float64]]
    host_time_ns: np.ndarray[Any, np.dtype[np.int64]]
    marks: list[FrameMark]
    truncated: bool
    _bodies: list[memoryview] = field(repr=False, default_factory=list)
    _dtype: np.dtype[Any] = field(repr=False, default=np.dtype("<f8"))

    def frames(self, start: int = 0, stop: int | None = None) -> list[Frame]:
        return [_frame(b, self.skeleton.n_joints, self._dtype) for b in self._bodies[start:stop]]


def read_frame_times(path: Path) -> FrameFileTimes:
    """The frame numbers, source times and receive times of a frames file (checked as
    ``read_frame_file`` checks it), the poses left undecoded."""
    skeleton, meta, bodies, marks, truncated, dtype = _parse(path)
    head = np.dtype([("number", "<i8"), ("source", "<f8"), ("host", "<i8")])
    heads = np.frombuffer(b"".join(b[: FRAME_HEAD.size] for b in bodies), dtype=head)
    return FrameFileTimes(
        skeleton,
        meta,
        heads["number"].astype(np.int64),
        heads["source"].astype(np.float64),
        heads["host"].astype(np.int64),
        marks,
        truncated,
        bodies,
        dtype,
    )


def _frame(body: memoryview, n: int, dtype: np.dtype[Any]) -> Frame:
    number, source_time, host_ns = FRAME_HEAD.unpack_from(body)
    at = FRAME_HEAD.size
    values = np.frombuffer(body, dtype=dtype, count=7 * n, offset=at).astype(np.float64)
    valid = np.frombuffer(body, dtype=np.uint8, count=n, offset=at + 7 * n * dtype.itemsize)
    return Frame(
        frame_number=number,
        source_time=source_time,
        host_time_ns=host_ns,
        position=values[: 3 * n].reshape(n, 3),
        orientation=values[3 * n :].reshape(n, 4),
        valid=valid.astype(bool),
    )
