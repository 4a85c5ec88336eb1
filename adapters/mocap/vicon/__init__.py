"""Vicon DataStream (TCP 801): codec, client (the ``vicon`` source), emulated server."""

from mocapbench.adapters.mocap.source import register_source

from .client import ViconSource
from .codec import ViconDecodeError, decode, encode
from .emulator import ViconEmulator

register_source("vicon", ViconSource)

__all__ = ["ViconDecodeError", "ViconEmulator", "ViconSource", "decode", "encode"]
