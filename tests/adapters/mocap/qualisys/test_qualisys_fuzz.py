"""Bad input: nothing but QtmDecodeError leaves the codec or the parameters reader."""

from __future__ import annotations

import contextlib
import struct
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from qualisys_testing import toy_skeleton

from mocapbench.adapters.mocap.qualisys import codec
from mocapbench.adapters.mocap.qualisys.codec import PacketSplitter, QtmDecodeError
from mocapbench.adapters.mocap.qualisys.parameters import (
    SkeletonDefinition,
    parameters_xml,
    parse_parameters,
)

from .test_qualisys_codec import hand_packet


def decode_all(data: bytes) -> None:
    with contextlib.suppress(QtmDecodeError):
        codec.decode_data(data)
    with contextlib.suppress(QtmDecodeError):
        packet = codec.decode_packet(data)
        codec.decode_data(packet.body)
    with contextlib.suppress(QtmDecodeError):
        for packet in PacketSplitter().feed(data):
            codec.decode_text(packet.body)


@settings(max_examples=400, deadline=None)
@given(data=st.binary(max_size=300))
def test_arbitrary_bytes_raise_only_qtm_decode_error(data):
    decode_all(data)


@settings(max_examples=400, deadline=None)
@given(
    kind=st.sampled_from([5, 11, 18, 1, 99]),
    count=st.integers(-(2**31), 2**31 - 1),
    payload=st.binary(max_size=200),
)
def test_components_with_any_counts_raise_only_qtm_decode_error(kind, count, payload):
    component = struct.pack("<i", count) + payload
    body = struct.pack("<qII", 1, 2, 1) + struct.pack("<II", 8 + len(component), kind) + component
    decode_all(body)


@settings(max_examples=300, deadline=None)
@given(position=st.integers(0, 10_000), value=st.integers(0, 255), cut=st.integers(0, 10_000))
def test_mutated_packets_raise_only_qtm_decode_error(position, value, cut):
    packet = bytearray(hand_packet())
    packet[position % len(packet)] = value
    decode_all(bytes(packet))
    decode_all(bytes(packet[8 : 8 + cut % len(packet)]))


XML = parameters_xml(
    frequency_hz=100,
    body_names=["a"],
    skeletons=[SkeletonDefinition.from_skeleton("s", toy_skeleton())],
)


@settings(max_examples=300, deadline=None)
@given(
    position=st.integers(0, len(XML) - 1), text=st.text(max_size=5), cut=st.integers(0, len(XML))
)
def test_mutated_parameters_raise_only_qtm_decode_error(position, text, cut):
    for document in (XML[:position] + text + XML[position + 1 :], XML[:cut]):
        with contextlib.suppress(QtmDecodeError):
            for skeleton in parse_parameters(document).skeletons:
                skeleton.to_skeleton()


SIGNALLING_NAN_F32 = struct.pack("<I", 0x7FA00000)  # exponent all ones, quiet bit clear


@pytest.mark.parametrize(
    "component",
    [
        codec.SixDComponent(np.array([[7.5, 8.5, 9.5]]), np.eye(3)[None], None),
        codec.SixDComponent(np.array([[7.5, 8.5, 9.5]]), np.eye(3)[None], np.array([0.5])),
        codec.SkeletonComponent(
            (codec.SkeletonSegments(np.array([1]), np.array([[7.5, 8.5, 9.5]]), np.eye(4)[3:]),)
        ),
    ],
)
def test_a_signalling_nan_reads_as_nan_without_a_warning(component: codec.Component) -> None:
    """Any NaN bit pattern may arrive; numpy warns when it casts a signalling one, and under
    ``-W error`` that warning escaped the decoder (found by the 100k-case fuzz run)."""
    body = codec.encode_data(codec.DataPacket(5, 9, (component,)))[8:]
    seven_and_a_half = struct.pack("<f", 7.5)
    assert body.count(seven_and_a_half) == 1
    body = body.replace(seven_and_a_half, SIGNALLING_NAN_F32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        (decoded,) = codec.decode_data(body).components
    positions = decoded.positions if isinstance(decoded, codec.SixDComponent) else None
    if positions is None:
        assert isinstance(decoded, codec.SkeletonComponent)
        positions = decoded.skeletons[0].positions
    assert np.isnan(positions[0, 0]) and positions[0, 1] == 8.5
