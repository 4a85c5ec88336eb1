"""Vicon: DataStream over TCP 801 (codec, client = the ``vicon`` source, emulated server) and
Tracker's UDP object stream on port 51001 (codec, client = ``vicon-tracker``, emulator);
``vicon-sdk``: the same DataStream through Vicon's own ``vicon_dssdk``, when installed."""

from mocapbench.adapters.mocap.source import register_source

from .client import ViconSource
from .codec import ViconDecodeError, decode, encode
from .emulator import ViconEmulator
from .sdk import ViconSdkSource
from .tracker import TrackerDecodeError
from .tracker_client import ViconTrackerSource
from .tracker_emulator import ViconTrackerEmulator
from .wire import WireDecoder

register_source("vicon", ViconSource)
register_source("vicon-tracker", ViconTrackerSource)
register_source("vicon-sdk", ViconSdkSource)

__all__ = [
    "TrackerDecodeError",
    "ViconDecodeError",
    "ViconEmulator",
    "ViconSdkSource",
    "ViconSource",
    "ViconTrackerEmulator",
    "ViconTrackerSource",
    "WireDecoder",
    "decode",
    "encode",
]
