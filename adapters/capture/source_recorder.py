"""Records the decoded Frames of any MocapSource to a frames file (``mocapbench record
--source``): the TCP/SDK counterpart of the raw-datagram recorder."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from mocapbench.adapters.mocap.source import HealthSnapshot, MocapSource, SourceError

from .framefile import FrameFileWriter

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SourceRecording:
    """What a recording run wrote."""

    path: Path
    frames: int
    bytes: int
    health: HealthSnapshot
    duration_s: float


class SourceRecorder:
    """``await SourceRecorder(source, path).run(duration_s=10)``: connect ``source`` and write
    every Frame it delivers to ``path`` until ``duration_s`` (wall seconds from the
    connection), ``max_frames`` frames, the end of the stream, or cancellation (Ctrl-C); the
    file is closed cleanly in every case and ``frames``/``bytes`` say what it holds.

    The file is created once the source has described its skeleton (at connection, or with
    its first frame), so a source that never delivers leaves no empty recording behind.
    """

    def __init__(
        self,
        source: MocapSource,
        path: Path,
        *,
        meta: Mapping[str, Any] | None = None,
        flush_every_s: float = 0.0,
    ) -> None:
        self.source = source
        self.path = Path(path)
        self.meta = dict(meta or {})
        self.flush_every_s = flush_every_s
        self.writer: FrameFileWriter | None = None

    @property
    def frames(self) -> int:
        return 0 if self.writer is None else self.writer.frames

    @property
    def bytes(self) -> int:
        return 0 if self.writer is None else self.writer.bytes

    def _open_writer(self) -> FrameFileWriter:
        source = self.source
        if source.skeleton is None:
            raise SourceError(f"{source.name}: a frame arrived before any skeleton description")
        meta: dict[str, Any] = {
            "source": source.name,
            "system": source.name,
            "rate_hz": getattr(source, "rate_hz", None),
            "recorded_utc": datetime.now(UTC).isoformat(timespec="milliseconds"),
            **self.meta,
        }
        logger.info("recording %s to %s", source.name, self.path)
        return FrameFileWriter(
            self.path, source.skeleton, meta=meta, flush_every_s=self.flush_every_s
        )

    async def _consume(self, max_frames: int | None) -> None:
        if self.source.skeleton is not None:
            self.writer = self._open_writer()
        async for frame in self.source.frames():
            if self.writer is None:
                self.writer = self._open_writer()
            self.writer.write(frame)
            if max_frames is not None and self.writer.frames >= max_frames:
                return

    async def run(
        self, duration_s: float | None = None, max_frames: int | None = None
    ) -> SourceRecording:
        started = time.monotonic()
        try:
            async with self.source:
                started = time.monotonic()
                if max_frames is None or max_frames > 0:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(self._consume(max_frames), duration_s)
        finally:
            if self.writer is not None:
                self.writer.close()
        if self.writer is None:
            raise SourceError(
                f"{self.source.name}: no skeleton description and no frame received; "
                f"nothing recorded"
            )
        return SourceRecording(
            self.path,
            self.writer.frames,
            self.writer.bytes,
            self.source.health.snapshot(),
            time.monotonic() - started,
        )
