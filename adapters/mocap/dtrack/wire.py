"""``mocapbench decode --vendor dtrack``: datagrams or text files as JSON-ready objects."""

from __future__ import annotations

import dataclasses
from collections import Counter
from typing import Any

from .codec import DTrackFrame, decode


def split_frames(data: bytes) -> list[bytes]:
    """The frames in ``data``: one datagram, or a text file of several (NUL-separated, or each
    starting with an ``fr`` line)."""
    frames: list[bytes] = []
    for chunk in data.split(b"\0"):
        current: list[bytes] = []
        for line in chunk.splitlines():
            if line.startswith(b"fr ") and current:
                frames.append(b"\n".join(current))
                current = []
            if line.strip():
                current.append(line)
        if current:
            frames.append(b"\n".join(current))
    return frames


# counts sent on the line of another field: absent when that line is
_SAME_LINE = {"flysticks_calibrated": "flysticks", "humans_calibrated": "humans"}


def to_wire_dict(message: DTrackFrame) -> dict[str, Any]:
    """``message`` as plain JSON types; lines that were absent are left out."""
    fields = dataclasses.asdict(message)
    return {
        key: value
        for key, value in fields.items()
        if value is not None
        and not (key == "ignored_lines" and not value)
        and fields.get(_SAME_LINE.get(key, key)) is not None
    }


class WireDecoder:
    """Decodes DTrack payloads one by one and keeps the stream's health numbers."""

    def __init__(self) -> None:
        self.messages = 0
        self.frames_with_counter = 0
        self.dropped = 0
        self.duplicates = 0
        self.out_of_order = 0
        self.first_frame: int | None = None
        self._last_frame: int | None = None
        self._ignored: Counter[str] = Counter()

    def feed(self, payload: bytes) -> list[dict[str, Any]]:
        """Every frame in ``payload``; raises DTrackDecodeError if one is malformed."""
        messages = [decode(part) for part in split_frames(payload)]
        for message in messages:
            self._observe(message)
        return [to_wire_dict(m) for m in messages]

    def _observe(self, message: DTrackFrame) -> None:
        self.messages += 1
        self._ignored.update(message.ignored_lines)
        counter = message.frame_counter
        if counter is None:
            return
        self.frames_with_counter += 1
        last = self._last_frame
        if last is None:
            self.first_frame = counter
        elif counter == last:
            self.duplicates += 1
            return
        elif counter < last:
            self.out_of_order += 1
            return
        elif counter > last + 1:
            self.dropped += counter - last - 1
        self._last_frame = counter

    def summary(self) -> dict[str, Any]:
        return {
            "vendor": "dtrack",
            "messages": self.messages,
            "frames": self.frames_with_counter,
            "first_frame": self.first_frame,
            "last_frame": self._last_frame,
            "dropped": self.dropped,
            "duplicates": self.duplicates,
            "out_of_order": self.out_of_order,
            "ignored_lines": dict(self._ignored),
        }
