"""OptiTrack NatNet (Motive): pure codec, asyncio client (source ``natnet``), emulated server."""

from .codec import MessageId, NatNetError, Version, decode, encode
from .wire import WireDecoder

__all__ = ["MessageId", "NatNetError", "Version", "WireDecoder", "decode", "encode"]
