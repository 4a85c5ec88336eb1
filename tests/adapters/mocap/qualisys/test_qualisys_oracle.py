"""Qualisys' own client, ``qtm-rt`` 3.1.0 from PyPI (a test-only oracle), against our emulated
QTM on loopback: it connects, negotiates 1.25, reads the parameters and streams the values the
emulator sent (skeleton global and local, 6D, 6D residual; over TCP, and UDP datagrams read
with its packet decoder)."""

from __future__ import annotations

import asyncio
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from qualisys_testing import known_frames, running_emulator, toy_skeleton
from scipy.spatial.transform import Rotation

from mocapbench.adapters.mocap.qualisys import codec
from mocapbench.adapters.mocap.qualisys.frames import frame_to_six_d

qtm_rt = pytest.importorskip("qtm_rt", reason="PyPI qtm-rt is a test extra")
from qtm_rt.packet import QRTComponentType, QRTPacket  # noqa: E402

TIMEOUT_S = 20.0
MM = 1000.0


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, TIMEOUT_S))


SENT = known_frames(5000)


def sent_frame(packet):
    return SENT[packet.framenumber - 1]  # the emulator numbers its frames from 1


async def stream(connection, components, count=20, frames="allframes"):
    packets: list = []
    done = asyncio.get_running_loop().create_future()

    def on_packet(packet):  # packets keep coming until the stop is answered: keep ``count``
        if len(packets) < count:
            packets.append(packet)
        if len(packets) == count and not done.done():
            done.set_result(None)

    assert (
        await connection.stream_frames(frames=frames, components=components, on_packet=on_packet)
        == b"Ok"
    )
    await done
    await connection.stream_frames_stop()
    return packets


def test_qtm_rt_connects_and_reads_the_parameters():
    async def scenario():
        async with running_emulator(SENT, rate_hz=200) as qtm:
            host, port = qtm.address
            connection = await qtm_rt.connect(host, port=port, version="1.25", timeout=5)
            assert connection is not None, "qtm-rt could not connect"
            try:
                answers = (
                    await connection.qtm_version(),
                    await connection.byte_order(),
                    await connection.get_state(),
                    await connection.get_parameters(["general", "6d", "skeleton"]),
                )
                async with qtm_rt.TakeControl(connection, "password"):
                    pass
            finally:
                connection.disconnect()
            return answers

    version, byte_order, state, xml = run(scenario())
    assert version.startswith(b"QTM Version is")
    assert byte_order == b"Byte order is little endian"
    assert state == qtm_rt.QRTEvent.EventConnected
    root = ET.fromstring(xml)
    assert root.tag == "QTM_Parameters_Ver_1.25"
    assert root.findtext("General/Frequency") == "200"
    skeleton = toy_skeleton()
    # the lookup Qualisys' own 6DOF example does
    assert [b.text for b in root.findall("*/Body/Name")] == list(skeleton.names)
    segments = root.findall("Skeletons/Skeleton/Segments//Segment")
    assert [s.get("Name") for s in segments] == list(skeleton.names)
    hips = segments[0].find("DefaultTransform/Position")
    assert hips is not None and float(hips.get("Z")) == pytest.approx(950.0)


def test_qtm_rt_gets_none_for_a_version_we_refuse():
    async def scenario():
        async with running_emulator(SENT) as qtm:
            return await qtm_rt.connect(*qtm.address, version="1.99", timeout=2)

    assert run(scenario()) is None  # qtm-rt's way of reporting a refused version


def test_qtm_rt_streams_the_global_skeleton_we_sent():
    async def scenario():
        async with running_emulator(SENT, rate_hz=500) as qtm:
            connection = await qtm_rt.connect(*qtm.address, version="1.25")
            try:
                return await stream(connection, ["skeleton:global"], count=50)
            finally:
                connection.disconnect()

    packets = run(scenario())
    numbers = [p.framenumber for p in packets]
    assert numbers == list(range(numbers[0], numbers[0] + 50))
    for packet in packets:
        frame = sent_frame(packet)
        assert packet.timestamp == round(frame.source_time * 1e6)
        _, (segments,) = packet.get_skeletons()
        assert [s[0] for s in segments] == list(range(1, 7))
        position = np.array([tuple(s[1]) for s in segments])
        rotation = np.array([tuple(s[2]) for s in segments])
        valid = frame.valid
        assert np.isnan(position[~valid]).all() and np.isnan(rotation[~valid]).all()
        np.testing.assert_allclose(position[valid], frame.position[valid] * MM, atol=2e-4)
        dots = np.abs(np.sum(rotation[valid] * frame.orientation[valid], axis=1))
        np.testing.assert_allclose(dots, 1.0, atol=1e-6)


def test_qtm_rt_streams_local_segments_that_compose_to_what_we_sent():
    async def scenario():
        async with running_emulator(SENT, rate_hz=500) as qtm:
            connection = await qtm_rt.connect(*qtm.address, version="1.25")
            try:
                return await stream(connection, ["skeleton"], count=10)
            finally:
                connection.disconnect()

    parents = toy_skeleton().parents
    for packet in run(scenario()):
        frame = sent_frame(packet)
        _, (segments,) = packet.get_skeletons()
        for joint, parent in enumerate(parents):
            if parent < 0 or not (frame.valid[joint] and frame.valid[parent]):
                continue
            local_position = np.array(tuple(segments[joint][1]))
            local_rotation = Rotation.from_quat(tuple(segments[joint][2]))
            parent_rotation = Rotation.from_quat(frame.orientation[parent])
            lab = frame.position[parent] * MM + parent_rotation.apply(local_position)
            np.testing.assert_allclose(lab, frame.position[joint] * MM, atol=1e-3)
            composed = parent_rotation * local_rotation
            assert composed.approx_equal(Rotation.from_quat(frame.orientation[joint]), atol=1e-5)


def test_qtm_rt_streams_6d_and_6d_residual_bodies_we_sent():
    async def scenario():
        async with running_emulator(SENT, rate_hz=500) as qtm:
            connection = await qtm_rt.connect(*qtm.address, version="1.25")
            try:
                packets = await stream(connection, ["6d", "6dres"], count=10)
                current = await connection.get_current_frame(components=["6d"])
                return packets, current
            finally:
                connection.disconnect()

    packets, current = run(scenario())
    assert QRTComponentType.Component6d in current.components
    for packet in packets:
        frame = sent_frame(packet)
        info, bodies = packet.get_6d()
        _, bodies_res = packet.get_6d_residual()
        assert info.body_count == len(bodies) == len(bodies_res) == 6
        expected = Rotation.from_quat(
            np.where(frame.valid[:, None], frame.orientation, [0, 0, 0, 1])
        )
        for joint, ((position, matrix), (_, _, residual)) in enumerate(
            zip(bodies, bodies_res, strict=True)
        ):
            if not frame.valid[joint]:
                assert np.isnan(tuple(position)).all() and np.isnan(residual.residual)
                continue
            np.testing.assert_allclose(tuple(position), frame.position[joint] * MM, atol=2e-4)
            # QTM sends the matrix column by column
            rotation = np.array(matrix.matrix).reshape(3, 3).T
            np.testing.assert_allclose(rotation, expected[joint].as_matrix(), atol=1e-6)
            assert residual.residual == 0.5


@pytest.mark.parametrize("frames", ["frequencydivisor:2", "frequency:250"])
def test_qtm_rt_frequency_options_halve_the_stream(frames):
    async def scenario():
        async with running_emulator(SENT, rate_hz=500) as qtm:
            connection = await qtm_rt.connect(*qtm.address, version="1.25")
            try:
                return await stream(connection, ["6d"], count=6, frames=frames)
            finally:
                connection.disconnect()

    numbers = [p.framenumber for p in run(scenario())]
    assert np.diff(numbers).tolist() == [2] * 5


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.received: asyncio.Queue[bytes] = asyncio.Queue()

    def datagram_received(self, data, addr):
        self.received.put_nowait(data)


def test_udp_datagrams_decode_with_qtm_rts_packet_reader():
    async def scenario():
        loop = asyncio.get_running_loop()
        transport, sink = await loop.create_datagram_endpoint(
            _Datagrams, local_addr=("127.0.0.1", 0)
        )
        udp_port = transport.get_extra_info("sockname")[1]
        try:
            async with running_emulator(SENT, rate_hz=500) as qtm:
                connection = await qtm_rt.connect(*qtm.address, version="1.25")
                # qtm-rt streams over TCP only; it sends the UDP request as any command
                await connection._protocol.send_command(
                    f"streamframes allframes udp:{udp_port} skeleton:global 6dres", callback=False
                )
                datagrams = [await sink.received.get() for _ in range(10)]
                await connection.stream_frames_stop()
                connection.disconnect()
                return datagrams
        finally:
            transport.close()

    for datagram in run(scenario()):
        size, kind = codec.PACKET_HEADER.unpack_from(datagram)
        assert (size, kind) == (len(datagram), codec.PacketType.DATA)
        packet = QRTPacket(datagram[8:])
        frame = sent_frame(packet)
        _, (segments,) = packet.get_skeletons()
        position = np.array([tuple(s[1]) for s in segments])
        np.testing.assert_allclose(
            position[frame.valid], frame.position[frame.valid] * MM, atol=2e-4
        )
        _, bodies = packet.get_6d_residual()
        assert len(bodies) == 6


def test_qtm_rt_packet_reader_decodes_our_encoded_components():
    frame = next(f for f in SENT if not f.valid.all())
    component = frame_to_six_d(frame, residual_mm=1.25)
    data = codec.encode_data(codec.DataPacket(42, 7, (component,)))
    packet = QRTPacket(data[8:])
    assert (packet.timestamp, packet.framenumber) == (42, 7)
    _, bodies = packet.get_6d_residual()
    residuals = [b[2].residual for b in bodies]
    np.testing.assert_array_equal(np.isnan(residuals), ~frame.valid)
