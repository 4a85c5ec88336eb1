"""The Captury: RemoteCaptury codec, client (the ``captury`` source) and emulated CapturyLive."""

from mocapbench.adapters.mocap.source import register_source

from .client import CapturySource
from .codec import CapturyDecodeError, decode, encode
from .emulator import DEFAULT_PORT, CapturyEmulator
from .wire import WireDecoder

register_source("captury", CapturySource)

__all__ = [
    "DEFAULT_PORT",
    "CapturyDecodeError",
    "CapturyEmulator",
    "CapturySource",
    "WireDecoder",
    "decode",
    "encode",
]
