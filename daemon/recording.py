"""A session's raw recordings: the frames file of every source, and pcapng for UDP sources.

The frames file (``frames.mcf``) holds the decoded canonical frames from the start of the checks
to the end, with a mark where each stage's recording starts and ends; it is what ``rescore``
and ``salvage`` read. A UDP source's datagrams also go, byte for byte, to ``stream.pcapng``
(the evidence, replayable through the real client stack). Both are appended and flushed per
record, so a ``kill -9`` of the session process leaves them readable.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from mocapbench.adapters.capture.framefile import FrameFileWriter
from mocapbench.adapters.capture.packets import Address
from mocapbench.adapters.capture.pcap import PcapngWriter
from mocapbench.adapters.mocap.source import MocapSource
from mocapbench.motion import Frame

logger = logging.getLogger(__name__)

FRAMES_FILE = "frames.mcf"
PCAPNG_FILE = "stream.pcapng"
#: the frames-file mark before the first frame of a new numbering (the server restarted)
SEGMENT_MARK = "stream segment"


@dataclass(frozen=True)
class RecordingSummary:
    path: Path
    format: str  # "mcf" | "pcapng"
    sha256: str
    bytes: int
    frames: int  # frames (mcf) or datagrams (pcapng)


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


class SessionRecorder:
    """Hangs off the session engine's frame listener and the source's datagram tap."""

    def __init__(self, folder: Path, source: MocapSource, meta: Mapping[str, Any]) -> None:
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
        self._last_frame_number: int | None = None
        #: numberings the frames file holds after the first (a restart of the server)
        self.segments = 0
        # every source has the tap; only UDP sources call it (the pcapng opens on the first)
        source.datagram_tap = self.on_datagram

    @property
    def frames_path(self) -> Path:
        return self.folder / FRAMES_FILE

    @property
    def pcapng_path(self) -> Path | None:
        return self.folder / PCAPNG_FILE if self._pcap is not None else None

    @property
    def frames(self) -> int:
        return self._frames.frames if self._frames is not None else 0

    def on_datagram(self, payload: bytes, source: Address, local: Address, time_ns: int) -> None:
        if self._pcap is None or self._pcap_stream is None:
            self._pcap_stream = (self.folder / PCAPNG_FILE).open("wb")
            self._pcap = PcapngWriter(self._pcap_stream)
        self._pcap.write_udp(payload, source, local, time_ns)
        self._pcap_stream.flush()
        self.datagrams += 1

    def on_frame(self, frame: Frame, stage: str | None) -> None:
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

    def mark(self, label: str, **info: Any) -> None:
        """A stage boundary; kept until the frames file exists (it needs the skeleton)."""
        if self._frames is None:
            self._pending_marks.append((label, info))
        else:
            self._frames.mark(label, **info)

    def _open_frames(self) -> FrameFileWriter | None:
        skeleton = self.source.skeleton
        if skeleton is None:
            return None
        meta = {**self.meta, "rate_hz": getattr(self.source, "rate_hz", None)}
        self._frames = FrameFileWriter(self.frames_path, skeleton, meta=meta)
        for label, info in self._pending_marks:
            self._frames.mark(label, **info)
        self._pending_marks.clear()
        return self._frames

    def close(self) -> list[RecordingSummary]:
        """Close the files; their checksums and sizes, for the database."""
        self.source.datagram_tap = None
        summaries = []
        if self._frames is not None:
            self._frames.close()
            summaries.append(self._summary(self.frames_path, "mcf", self._frames.frames))
        if self._pcap_stream is not None:
            self._pcap_stream.close()
            summaries.append(self._summary(self.folder / PCAPNG_FILE, "pcapng", self.datagrams))
        return summaries

    @staticmethod
    def _summary(path: Path, fmt: str, count: int) -> RecordingSummary:
        return RecordingSummary(path, fmt, file_sha256(path), path.stat().st_size, count)
