"""The ZeroMQ frame bus: canonical Frames between hosts (docs/zeromq.md).

``codec`` the messages, ``publisher`` the XPUB side (``mocapbench adapter``, the daemon's
fan-out), ``source`` the MocapSource that subscribes (registry name ``zmq``, opened by URL
``zmq://HOST:PORT[/SOURCE]`` like any other source).
"""

from .codec import (
    DEFAULT_PORT,
    EVENTS_TOPIC,
    SCHEMA_VERSION,
    SOURCE_ENDED,
    BusDecodeError,
    BusError,
    check_source_name,
    encode_document,
    skeleton_id,
)
from .publisher import FramePublisher
from .source import ZmqSource, parse_zmq_url

__all__ = [
    "DEFAULT_PORT",
    "EVENTS_TOPIC",
    "SCHEMA_VERSION",
    "SOURCE_ENDED",
    "BusDecodeError",
    "BusError",
    "FramePublisher",
    "ZmqSource",
    "check_source_name",
    "encode_document",
    "parse_zmq_url",
    "skeleton_id",
]
