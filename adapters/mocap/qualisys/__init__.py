"""Qualisys QTM RT protocol: codec, parameters XML, client (the ``qualisys`` source), emulator."""

from mocapbench.adapters.mocap.source import register_source

from .client import BodyPoses, QualisysSource, SkeletonChangedError
from .codec import DataPacket, QtmDecodeError, decode_data, encode_data
from .emulator import QtmEmulator
from .parameters import QtmParameters, QtmParametersError, parameters_xml, parse_parameters
from .wire import WireDecoder

register_source("qualisys", QualisysSource)

__all__ = [
    "BodyPoses",
    "DataPacket",
    "QtmDecodeError",
    "QtmEmulator",
    "QtmParameters",
    "QtmParametersError",
    "QualisysSource",
    "SkeletonChangedError",
    "WireDecoder",
    "decode_data",
    "encode_data",
    "parameters_xml",
    "parse_parameters",
]
