"""The ZeroMQ frame bus's messages (no sockets here: publisher.py and source.py carry them).

One PUB-side socket carries every source of a host (``mocapbench adapter`` on the mocap PC, or
the daemon's own fan-out) as multipart messages on four kinds of topic (docs/zeromq.md):

* ``frames.<source>`` — ``[topic, JSON header, position (J,3) <f8, orientation (J,4) <f8,
  valid (J,) u1]``; the header carries a per-source sequence number starting at 0, so a
  subscriber tells a message lost on the bus (a sequence gap) from a frame the mocap system
  skipped (a source frame number gap, which the Frames keep).
* ``skeleton.<source>`` — the joint hierarchy, sent when first given, on change, every
  ``skeleton_every_s`` and whenever a subscriber joins (the socket is an XPUB, which sees
  subscriptions arrive: no PUB/SUB slow-joiner wait for a late subscriber).
* ``status.<source>`` — the publisher's view (stream health of the real source).
* ``events`` — session events, and ``source_ended`` when a publisher's source stops.

Sends never block: at the high-water mark ZeroMQ drops messages for the slow subscriber
only, and the subscriber sees the drop as a sequence gap. Commands never travel over this bus:
PUB/SUB is one-way and lossy by design; control is an HTTP API call.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from mocapbench.motion import Frame, MocapbenchError, Skeleton
from mocapbench.motion.errors import DecodeError
from mocapbench.motion.jsonable import json_default

SCHEMA_VERSION = 1
FRAMES_PREFIX = "frames."
SKELETON_PREFIX = "skeleton."
STATUS_PREFIX = "status."
EVENTS_TOPIC = b"events"
SOURCE_ENDED = "source_ended"  # the event kind a publisher sends when its source stops
DEFAULT_PORT = 5556
_SOURCE_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")
_ARRAYS = (("position", 3, "<f8"), ("orientation", 4, "<f8"), ("valid", None, "|u1"))


class BusError(MocapbenchError):
    """An endpoint that cannot be bound or connected, or a message that cannot be sent."""


class BusDecodeError(DecodeError):
    """A bus message that does not follow the format (counted as malformed, skipped)."""


def topic(prefix: str, source: str) -> bytes:
    return f"{prefix}{source}".encode()


def check_source_name(source: str) -> str:
    if not _SOURCE_NAME.fullmatch(source):
        raise BusError(f"source name {source!r}: use 1-64 letters, digits, '-' or '_'")
    return source


def skeleton_id(skeleton: Skeleton) -> str:
    """A content hash: equal skeletons have equal ids across publishers and restarts."""
    text = json.dumps(skeleton.to_dict(), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def encode_document(document: Mapping[str, Any]) -> bytes:
    try:
        return json.dumps(document, default=json_default, separators=(",", ":")).encode()
    except (TypeError, ValueError) as exc:
        raise BusError(f"cannot encode a bus message: {exc}") from None


def frame_header_tail(source: str, publisher: str, ident: str, n_joints: int) -> bytes:
    constant = {
        "v": SCHEMA_VERSION,
        "kind": "frame",
        "source": source,
        "publisher": publisher,
        "skeleton": ident,
        "arrays": [
            {"name": "position", "shape": [n_joints, 3], "dtype": "<f8"},
            {"name": "orientation", "shape": [n_joints, 4], "dtype": "<f8"},
            {"name": "valid", "shape": [n_joints], "dtype": "|u1"},
        ],
    }
    return b"," + encode_document(constant)[1:]


def json_number(value: float) -> bytes:
    # repr is JSON for finite floats (shortest round-trip form); JSON has no NaN or infinity
    return repr(value).encode() if math.isfinite(value) else b"null"


def decode_frame_message(
    parts: list[bytes], recv_ns: int
) -> tuple[dict[str, Any], Frame]:  # raises BusDecodeError
    if len(parts) != 5:
        raise BusDecodeError(f"a frame message has 5 parts, got {len(parts)}")
    try:
        header = json.loads(parts[1])
        arrays = []
        specs = zip(header["arrays"], parts[2:], _ARRAYS, strict=True)
        for spec, raw, (name, width, dtype) in specs:
            if spec["name"] != name or spec["dtype"] != dtype:
                raise BusDecodeError(f"array {spec['name']!r}: expected {name} {dtype}")
            shape = tuple(int(n) for n in spec["shape"])
            if width is not None and (len(shape) != 2 or shape[1] != width):
                raise BusDecodeError(f"{name} has shape {shape}")
            arrays.append(np.frombuffer(raw, dtype=dtype).reshape(shape).copy())
        position, orientation, valid = arrays
        if not (len(position) == len(orientation) == len(valid)):
            raise BusDecodeError("arrays disagree on the number of joints")
        frame = Frame(
            frame_number=int(header["frame_number"]),
            source_time=float(header["source_time"]),
            host_time_ns=recv_ns,
            position=position.astype(np.float64, copy=False),
            orientation=orientation.astype(np.float64, copy=False),
            valid=valid.astype(bool),
        )
        int(header["seq"])
    except BusDecodeError:
        raise
    except (ValueError, KeyError, TypeError, IndexError) as exc:
        raise BusDecodeError(f"bad frame message: {exc!r}") from None
    return header, frame
