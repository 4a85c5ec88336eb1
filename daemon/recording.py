"""A session's raw recordings: the frames file of every source, and pcapng for UDP sources.

The frames file (``frames.mcf``) holds the decoded canonical frames from the start of the checks
to the end, with a mark where each stage's recording starts and ends; it is what ``rescore``
and ``salvage`` read. A UDP source's datagrams also go, byte for byte, to ``stream.pcapng``
(the evidence, replayable through the real client stack). Both are appended record by record
and flushed to the operating system in blocks, at most :data:`FLUSH_INTERVAL_S` after a
record was written (marks at once), so a ``kill -9`` of the session process leaves them
readable and loses at most the records of the last flush interval (plus any time the event
loop was held up past it).

A write that fails (the volume is full, the disk went away) stops the recording at once: the
recorder writes nothing more, keeps what is on disk readable, and tells ``on_failure`` one
line for the operator, which the runner turns into an abort — a session whose frames are not
being kept must not go on with a person walking for nothing.
"""

from __future__ import annotations

import asyncio
import errno
import hashlib
import logging
import shutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from mocapbench.adapters.capture.framefile import (
    FrameFileError,
    FrameFileWriter,
    read_frame_file,
)
from mocapbench.adapters.capture.packets import Address
from mocapbench.adapters.capture.pcap import PcapngWriter
from mocapbench.adapters.mocap.source import FrameStream
from mocapbench.motion import Frame, MocapbenchError

logger = logging.getLogger(__name__)

FRAMES_FILE = "frames.mcf"
PCAPNG_FILE = "stream.pcapng"
#: the frames-file mark before the first frame of a new numbering (the server restarted)
SEGMENT_MARK = "stream segment"
#: what was written is flushed to the operating system within this many seconds: the most a
#: ``kill -9`` of the session process can lose (one write per block instead of per frame)
FLUSH_INTERVAL_S = 0.05


@dataclass(frozen=True)
class RecordingSummary:
    path: Path
    format: str  # "mcf" | "pcapng"
    sha256: str
    bytes: int
    frames: int  # frames (mcf) or datagrams (pcapng)


class RecordingVolumeFull(MocapbenchError):
    """The recording volume has less free space than a session needs."""


def free_bytes(folder: Path) -> int:
    """Free space for an unprivileged writer on the volume that holds (or will hold) folder."""
    probe = Path(folder).absolute()
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    return shutil.disk_usage(probe).free


def _megabytes(count: int) -> str:
    return f"{count / 1e6:.0f} MB" if count >= 1e6 else f"{count} bytes"


def check_free_space(folder: Path, min_free_mb: float) -> None:
    """Refuse (RecordingVolumeFull, one line) when the volume is below the floor."""
    free = free_bytes(folder)
    if free < min_free_mb * 1e6:
        raise RecordingVolumeFull(
            f"recording volume has {_megabytes(free)} free on {Path(folder).absolute()}, below "
            f"the floor of {min_free_mb:g} MB (session.min_free_mb): free space there first"
        )


def write_failure_message(folder: Path, what: str, exc: BaseException) -> str:
    """The operator's line for a failed write: a full volume says so, with what is left."""
    try:
        free = free_bytes(folder)
    except OSError:
        free = -1
    cause = exc.__cause__ or exc.__context__ or exc
    full = isinstance(cause, OSError) and cause.errno in (errno.ENOSPC, errno.EDQUOT)
    if full or "No space left" in str(exc) or 0 <= free < 1e6:
        where = Path(folder).absolute()
        return f"recording volume full: {_megabytes(max(free, 0))} free on {where}"
    return f"recording failed: writing {what} in {folder}: {exc}"


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


class SessionRecorder:
    """Hangs off the session engine's frame listener and the source's datagram tap."""

    def __init__(self, folder: Path, source: FrameStream, meta: Mapping[str, Any]) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.source = source
        self.meta = dict(meta)
        self._frames: FrameFileWriter | None = None
        self._pcap_stream: BinaryIO | None = None
        self._pcap: PcapngWriter | None = None
        self.datagrams = 0
        self._stage: str | None = None
        self._pending_marks: list[tuple[str, dict[str, Any]]] = []
        #: the first write failure, for the operator; nothing is written after it
        self.failure: str | None = None
        #: called once, with :attr:`failure`, when a write fails
        self.on_failure: Callable[[str], None] | None = None
        self._last_frame_number: int | None = None
        #: numberings the frames file holds after the first (a restart of the server)
        self.segments = 0
        self._flush_timer: asyncio.TimerHandle | None = None
        # every source has the tap; only UDP sources call it (the pcapng opens on the first)
        source.datagram_tap = self.on_datagram

    @property
    def frames_path(self) -> Path:
        return self.folder / FRAMES_FILE

    @property
    def frames(self) -> int:
        return self._frames.frames if self._frames is not None else 0

    def on_datagram(self, payload: bytes, source: Address, local: Address, time_ns: int) -> None:
        if self.failure is not None:
            return
        try:
            if self._pcap is None or self._pcap_stream is None:
                self._pcap_stream = (self.folder / PCAPNG_FILE).open("wb")
                self._pcap = PcapngWriter(self._pcap_stream)
            self._pcap.write_udp(payload, source, local, time_ns)
        except OSError as exc:
            self._failed(PCAPNG_FILE, exc)
            return
        self.datagrams += 1
        self._flush_soon()

    def on_frame(self, frame: Frame, stage: str | None) -> None:
        if self.failure is not None:
            return
        try:
            writer = self._frames or self._open_frames()
            if writer is None:
                return  # no skeleton yet: nothing a frame could be read back against
            last = self._last_frame_number
            if last is not None and frame.frame_number <= last:
                # a restarted server numbers anew: readers must not join the two numberings
                self.segments += 1
                writer.mark(
                    SEGMENT_MARK,
                    segment=self.segments,
                    first_frame=frame.frame_number,
                    previous_frame=last,
                )
            self._last_frame_number = frame.frame_number
            writer.write(frame)
        except (FrameFileError, OSError) as exc:
            self._failed(FRAMES_FILE, exc)
            return
        self._flush_soon()

    def _flush_soon(self) -> None:
        """Flush within :data:`FLUSH_INTERVAL_S` (at once where no event loop runs)."""
        if self._flush_timer is not None:
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            self.flush()
            return
        self._flush_timer = loop.call_later(FLUSH_INTERVAL_S, self.flush)

    def flush(self) -> None:
        """What was written, to the operating system now."""
        self._flush_timer = None
        if self.failure is not None:
            return
        try:
            if self._frames is not None:
                self._frames.flush()
        except (FrameFileError, OSError) as exc:
            self._failed(FRAMES_FILE, exc)
            return
        try:
            if self._pcap_stream is not None:
                self._pcap_stream.flush()
        except OSError as exc:
            self._failed(PCAPNG_FILE, exc)

    def mark(self, label: str, **info: Any) -> None:
        """A stage boundary; kept until the frames file exists (it needs the skeleton)."""
        if self.failure is not None:
            return
        if self._frames is None:
            self._pending_marks.append((label, info))
            return
        try:
            self._frames.mark(label, **info)
        except (FrameFileError, OSError) as exc:
            self._failed(FRAMES_FILE, exc)

    def _failed(self, what: str, exc: BaseException) -> None:
        self.failure = write_failure_message(self.folder, what, exc)
        logger.error("%s", self.failure)
        if self.on_failure is not None:
            self.on_failure(self.failure)

    def _open_frames(self) -> FrameFileWriter | None:
        skeleton = self.source.skeleton
        if skeleton is None:
            return None
        meta = {**self.meta, "rate_hz": getattr(self.source, "rate_hz", None)}
        self._frames = FrameFileWriter(
            self.frames_path, skeleton, meta=meta, flush_every_s=FLUSH_INTERVAL_S
        )
        for label, info in self._pending_marks:
            self._frames.mark(label, **info)
        self._pending_marks.clear()
        return self._frames

    def close(self) -> list[RecordingSummary]:
        """Close the files; their checksums and sizes (of what is on disk), for the database.

        Never raises for a failing volume: what was written stays readable."""
        self.source.datagram_tap = None
        if self._flush_timer is not None:
            self._flush_timer.cancel()
            self._flush_timer = None
        summaries = []
        if self._frames is not None:
            try:
                self._frames.close()
            except (FrameFileError, OSError) as exc:
                if self.failure is None:
                    self._failed(FRAMES_FILE, exc)
            summaries.append(self._summary(self.frames_path, "mcf", self._frames_on_disk()))
        if self._pcap_stream is not None:
            try:
                self._pcap_stream.close()
            except OSError as exc:
                if self.failure is None:
                    self._failed(PCAPNG_FILE, exc)
            summaries.append(self._summary(self.folder / PCAPNG_FILE, "pcapng", self.datagrams))
        return summaries

    def _frames_on_disk(self) -> int:
        """Frames written; after a failed write, those the file really holds."""
        assert self._frames is not None
        if self.failure is None:
            return self._frames.frames
        try:
            return len(read_frame_file(self.frames_path).frames)
        except MocapbenchError:
            return 0

    @staticmethod
    def _summary(path: Path, fmt: str, count: int) -> RecordingSummary:
        return RecordingSummary(path, fmt, file_sha256(path), path.stat().st_size, count)
