"""Vicon Tracker "UDP Object Stream" (default port 51001): datagram <-> objects (pure).

Layout (../shared/research/protocols.md §3, from public parsers and Tracker's guide; no real
capture was available, so this is the documented layout, not one checked against Tracker):

    uint32 frame number, uint8 item count, then per item:
    uint8 item id (0 = object), uint16 item data size (72 for an object),
    char name[24] (NUL-padded), float64 translation x, y, z (mm),
    float64 rotation x, y, z (rad, Euler XYZ)

Little-endian, packed; the first name is at byte 8 and its x translation at byte 32. An item
whose id is not 0 is skipped by its size (counted in ``skipped_items``). Objects of one frame
may be split over several datagrams, each with the frame number.

Euler XYZ is read as the DataStream SDK defines it (``MatrixToEulerXYZ``: R = Rx·Ry·Rz, i.e.
intrinsic X then Y then Z, scipy's ``"XYZ"``); that Tracker's UDP stream uses the SDK's
convention is our assumption (unverified).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from mocapbench.motion.errors import DecodeError

DEFAULT_PORT = 51001
OBJECT_ITEM = 0
NAME_BYTES = 24
OBJECT_DATA_BYTES = 72
MAX_DATAGRAM_BYTES = 1024  # our emulator's split point (unverified what Tracker uses)

_HEAD = struct.Struct("<IB")
_ITEM_HEAD = struct.Struct("<BH")
_OBJECT = struct.Struct(f"<{NAME_BYTES}s6d")
ITEM_BYTES = _ITEM_HEAD.size + OBJECT_DATA_BYTES  # 75
OBJECTS_PER_DATAGRAM = (MAX_DATAGRAM_BYTES - _HEAD.size) // ITEM_BYTES


class TrackerDecodeError(DecodeError):
    """A datagram that is not a valid UDP object stream packet (the cause is in the message)."""


@dataclass(frozen=True, slots=True)
class TrackerObject:
    """One tracked object: ``translation`` in mm, ``rotation`` Euler XYZ in radians."""

    name: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class TrackerPacket:
    frame_number: int
    objects: tuple[TrackerObject, ...]
    skipped_items: int = 0


def decode(datagram: bytes) -> TrackerPacket:
    """The frame number and objects of one datagram; raises TrackerDecodeError only."""
    if len(datagram) < _HEAD.size:
        raise TrackerDecodeError(f"datagram of {len(datagram)} bytes is shorter than its header")
    frame_number, count = _HEAD.unpack_from(datagram, 0)
    pos = _HEAD.size
    objects: list[TrackerObject] = []
    skipped = 0
    for k in range(count):
        if pos + _ITEM_HEAD.size > len(datagram):
            raise TrackerDecodeError(f"item {k} of {count}: header beyond the datagram's end")
        item_id, size = _ITEM_HEAD.unpack_from(datagram, pos)
        pos += _ITEM_HEAD.size
        if pos + size > len(datagram):
            raise TrackerDecodeError(
                f"item {k} of {count}: {size} bytes claimed, {len(datagram) - pos} left"
            )
        if item_id != OBJECT_ITEM:
            skipped += 1
        elif size < OBJECT_DATA_BYTES:
            raise TrackerDecodeError(f"object item {k}: {size} bytes, needs {OBJECT_DATA_BYTES}")
        else:
            raw_name, tx, ty, tz, rx, ry, rz = _OBJECT.unpack_from(datagram, pos)
            name = raw_name.split(b"\0", 1)[0].decode("utf-8", errors="replace")
            objects.append(TrackerObject(name, (tx, ty, tz), (rx, ry, rz)))
        pos += size
    return TrackerPacket(frame_number, tuple(objects), skipped)


def encode(packet: TrackerPacket) -> bytes:
    """One datagram; a name longer than 23 bytes is cut (the field keeps a NUL)."""
    if len(packet.objects) > 255:
        raise ValueError("at most 255 items fit in one datagram; use split_frame")
    out = bytearray(_HEAD.pack(packet.frame_number, len(packet.objects)))
    for obj in packet.objects:
        name = obj.name.encode("utf-8")[: NAME_BYTES - 1]
        out += _ITEM_HEAD.pack(OBJECT_ITEM, OBJECT_DATA_BYTES)
        out += _OBJECT.pack(name, *obj.translation, *obj.rotation)
    return bytes(out)


def split_frame(frame_number: int, objects: tuple[TrackerObject, ...]) -> list[bytes]:
    """The datagrams of one frame, at most MAX_DATAGRAM_BYTES each (at least one)."""
    step = OBJECTS_PER_DATAGRAM
    chunks = [objects[i : i + step] for i in range(0, len(objects), step)] or [()]
    return [encode(TrackerPacket(frame_number, chunk)) for chunk in chunks]
