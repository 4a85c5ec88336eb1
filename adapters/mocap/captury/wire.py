"""``mocapbench decode --vendor captury``: RemoteCaptury packets (a TCP stream's bytes, or
one UDP datagram each) as JSON-ready objects, values as on the wire (millimetres, degrees).

Stateful like a client: compressed poses are unpacked once their actor's joint tree has been
seen (``values``); before that they are shown packed (``data``: its length)."""

from __future__ import annotations

import re
from collections import Counter
from typing import Any

from mocapbench.motion.jsonable import to_jsonable

from .codec import (
    Actor,
    ActorContinued,
    CapturyDecodeError,
    CompressedPose,
    PacketType,
    Pose,
    Request,
    decode,
    decompress_values,
    packet_size,
)


def _snake(name: str) -> str:
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


class WireDecoder:
    """Cuts a RemoteCaptury byte stream into packets (across ``feed`` calls) and decodes them.
    A size no packet has loses the framing: CapturyDecodeError names the byte offset."""

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.offset = 0
        self.packets: Counter[str] = Counter()
        self.poses = 0
        self.first_timestamp_us: int | None = None
        self.last_timestamp_us: int | None = None
        self.unpacked = 0
        self.left_packed = 0
        self._joints: dict[int, list[int]] = {}  # actor id -> joint parents seen so far
        self._expected: dict[int, int] = {}  # actor id -> number of joints

    def feed(self, data: bytes) -> list[dict[str, Any]]:
        buffer = self._buffer
        buffer += data
        out: list[dict[str, Any]] = []
        while True:
            at = self.offset
            try:
                size = packet_size(buffer)
                if size is None or len(buffer) < size:
                    break
                packet = bytes(buffer[:size])
                del buffer[:size]
                self.offset += size
                out.append(self._message(decode(packet)))
            except CapturyDecodeError as exc:
                if self.offset == at:  # the framing is gone: start afresh
                    self.offset += len(buffer)
                    del buffer[:]
                raise CapturyDecodeError(f"packet at byte {at}: {exc}") from None
        return out

    def _message(self, message: Any) -> dict[str, Any]:
        kind = _snake(type(message).__name__)
        if isinstance(message, Request):
            try:
                kind = PacketType(message.type).name.lower()
            except ValueError:
                kind = f"request_{message.type}"
        self.packets[kind] += 1
        obj: dict[str, Any] = {"type": kind, **to_jsonable(message)}
        if isinstance(message, Actor):
            self._joints[message.id] = [j.parent for j in message.joints]
            self._expected[message.id] = message.num_joints
        elif isinstance(message, ActorContinued):
            self._joints.setdefault(message.id, []).extend(j.parent for j in message.joints)
        elif isinstance(message, Pose | CompressedPose):
            self.poses += 1
            if self.first_timestamp_us is None:
                self.first_timestamp_us = message.timestamp_us
            self.last_timestamp_us = message.timestamp_us
            if isinstance(message, CompressedPose):
                parents = self._joints.get(message.actor)
                if parents is not None and len(parents) == self._expected.get(message.actor):
                    obj["values"] = to_jsonable(decompress_values(message.data, tuple(parents)))
                    self.unpacked += 1
                else:
                    self.left_packed += 1
        return obj

    def summary(self) -> dict[str, Any]:
        return {
            "vendor": "captury",
            "packets": dict(self.packets),
            "poses": self.poses,
            "compressed_unpacked": self.unpacked,
            "compressed_left_packed": self.left_packed,
            "first_timestamp_us": self.first_timestamp_us,
            "last_timestamp_us": self.last_timestamp_us,
            "pending_bytes": len(self._buffer),
        }
