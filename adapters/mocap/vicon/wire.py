"""``mocapbench decode --vendor vicon``: DataStream packets (a TCP stream's bytes, one packet
or many) as JSON-ready objects, values as on the wire (millimetres, row-major matrices). A
packet's ``frame_number`` (and the summary's first/last frame) is Vicon's, the ``vicon``
source's: the FrameInfo object's wire ``m_FrameID`` + 1."""

from __future__ import annotations

from collections import Counter
from typing import Any

from mocapbench.adapters.mocap.source import StreamHealth
from mocapbench.motion.jsonable import to_jsonable

from .codec import (
    HEADER,
    FrameInfo,
    ObjectType,
    UnknownObject,
    ViconDecodeError,
    VObject,
    decode_body,
    packet_length,
    sdk_frame_number,
)


def object_name(obj: VObject) -> str:
    type_id = obj.object_type if isinstance(obj, UnknownObject) else obj.type_id
    try:
        return ObjectType(type_id).name.lower()
    except ValueError:
        return f"unknown_{type_id}"


class WireDecoder:
    """Cuts a DataStream byte stream into packets (across ``feed`` calls) and decodes them.

    A bad packet header loses the framing: ViconDecodeError names its byte offset in the
    stream and what was buffered is dropped."""

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.offset = 0  # stream offset of the buffer's first byte
        self.packets = 0
        self.objects: Counter[str] = Counter()
        self.health = StreamHealth()
        self.first_frame: int | None = None
        self.last_frame: int | None = None

    def feed(self, data: bytes) -> list[dict[str, Any]]:
        """Every complete packet in what has been fed so far."""
        buffer = self._buffer
        buffer += data
        out: list[dict[str, Any]] = []
        while len(buffer) >= HEADER.size:
            try:
                length = packet_length(bytes(buffer[: HEADER.size]))
                if len(buffer) < HEADER.size + length:
                    break
                objects = decode_body(bytes(buffer[HEADER.size : HEADER.size + length]))
            except ViconDecodeError as exc:
                at = self.offset
                self.offset += len(buffer)
                del buffer[:]
                raise ViconDecodeError(f"packet at byte {at}: {exc}") from None
            del buffer[: HEADER.size + length]
            self.offset += HEADER.size + length
            out.append(self._packet(objects))
        return out

    def _packet(self, objects: list[VObject]) -> dict[str, Any]:
        self.packets += 1
        frame_number: int | None = None
        rows = []
        for obj in objects:
            name = object_name(obj)
            self.objects[name] += 1
            if isinstance(obj, FrameInfo):
                frame_number = sdk_frame_number(obj.frame_number)
            rows.append({"object": name, **to_jsonable(obj)})
        if frame_number is not None:
            if self.first_frame is None:
                self.first_frame = frame_number
            if self.health.observe_frame(frame_number, 0):
                self.last_frame = frame_number
        return {"type": "packet", "frame_number": frame_number, "objects": rows}

    def summary(self) -> dict[str, Any]:
        return {
            "vendor": "vicon",
            "packets": self.packets,
            "objects": dict(self.objects),
            "frames": self.health.frames,
            "first_frame": self.first_frame,
            "last_frame": self.last_frame,
            "dropped": self.health.dropped,
            "duplicates": self.health.duplicates,
            "out_of_order": self.health.out_of_order,
            "pending_bytes": len(self._buffer),
        }
