"""A.R.T. DTrack: ASCII UDP codec, client (the ``dtrack`` source), emulator, wire decoder."""

from mocapbench.adapters.mocap.source import register_source

from .body import BodyDescription, BodyDescriptionError, load_body
from .client import DTrackSource
from .codec import DTrackDecodeError, DTrackFrame, decode, encode
from .emulator import DTrackEmulator
from .wire import WireDecoder

register_source("dtrack", DTrackSource)

__all__ = [
    "BodyDescription",
    "BodyDescriptionError",
    "DTrackDecodeError",
    "DTrackEmulator",
    "DTrackFrame",
    "DTrackSource",
    "WireDecoder",
    "decode",
    "encode",
    "load_body",
]
