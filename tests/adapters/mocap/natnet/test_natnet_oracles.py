"""Independent NatNet clients from PyPI (test-only oracles) read what our codec and emulator send.

* ``natnet`` 0.3.0 (TimSchneider42/python-natnet-client): its decoder on our bytes, and its
  client connected to the emulator by multicast.
* ``natnetsdk`` 4.1.1 (OptiTrack's own NatNetClient.py sample): its client connected to the
  emulator in unicast (its multicast data socket binds the interface address, which on Linux
  does not receive group traffic, so loopback multicast cannot reach it).
"""

from __future__ import annotations

import numpy as np
import pytest
from natnet_testing import (
    EmulatorThread,
    full_frame,
    model_definitions,
    stop_optitrack_sample,
    toy_skeleton,
    wait_for,
)

from mocapbench.adapters.mocap.natnet import codec
from mocapbench.adapters.mocap.natnet.axes import points_z_up_to_y_up, quats_z_up_to_y_up
from mocapbench.adapters.mocap.natnet.codec import Version
from mocapbench.adapters.mocap.natnet.emulator import NatNetEmulator
from mocapbench.motion import Frame

natnet = pytest.importorskip("natnet", reason="PyPI natnet 0.3.0 is a test extra")
natnetsdk_client = pytest.importorskip("natnetsdk.NatNetClient", reason="PyPI natnetsdk 4.1.1")


def decode_with_natnet(datagram: bytes, version: Version):
    buffer = natnet.packet_buffer.PacketBuffer(datagram)
    buffer.read_uint16(), buffer.read_uint16()
    return natnet.DataFrame.read_from_buffer(buffer, natnet.Version(*version))


@pytest.mark.parametrize(
    "version", [Version(2, 10), Version(3, 0), Version(4, 0), Version(4, 1)], ids=str
)
def test_natnet_0_3_decodes_our_frames_to_the_same_values(version):
    sent = full_frame(7)
    theirs = decode_with_natnet(codec.encode(sent, version), version)
    assert theirs.prefix.frame_number == 7
    assert [m.model_name for m in theirs.marker_sets] == ["Walker", "all"]
    np.testing.assert_array_equal(theirs.unlabeled_marker_pos, sent.unlabeled_markers)
    assert [rb.id_num for rb in theirs.rigid_bodies] == sent.rigid_bodies["id"].tolist()
    np.testing.assert_array_equal(
        [rb.pos for rb in theirs.rigid_bodies], sent.rigid_bodies["position"]
    )
    np.testing.assert_array_equal(
        [rb.rot for rb in theirs.rigid_bodies], sent.rigid_bodies["rotation"]
    )
    (skeleton,) = theirs.skeletons
    bones = sent.skeletons[0].bones
    assert skeleton.id_num == 7
    assert [b.id_num for b in skeleton.rigid_bodies] == bones["id"].tolist()
    np.testing.assert_array_equal([b.pos for b in skeleton.rigid_bodies], bones["position"])
    markers = theirs.labeled_markers
    assert [(m.model_id, m.marker_id) for m in markers] == [(7, i) for i in range(1, 51)]
    np.testing.assert_array_equal([m.pos for m in markers], sent.labeled_markers["position"])
    if version >= (3, 0):
        np.testing.assert_array_equal(
            [m.residual for m in markers], sent.labeled_markers["residual"]
        )
        assert theirs.suffix.stamp_transmit == sent.transmit_timestamp
    assert theirs.suffix.timestamp == sent.timestamp
    if version < (4, 0):
        # natnet 0.3.0 does not read the 4.0 precision timestamps, so its params are shifted there
        assert theirs.suffix.is_recording and theirs.suffix.tracked_models_changed
    if version >= (4, 1):
        (asset,) = theirs.assets
        assert asset.asset_id == 9 and len(asset.markers) == 3


def test_natnet_0_3_reads_our_model_definitions():
    skeleton = toy_skeleton()
    emulator = NatNetEmulator(skeleton, iter(()), command_port=0)
    for version in (Version(3, 0), Version(4, 1)):
        datagram = codec.encode(emulator.model_definitions, version)
        buffer = natnet.packet_buffer.PacketBuffer(datagram)
        buffer.read_uint16(), buffer.read_uint16()
        descs = natnet.DataDescriptions.read_from_buffer(buffer, natnet.Version(*version))
        (theirs,) = descs.skeletons
        assert theirs.name == "Walker"
        assert [b.name for b in theirs.rigid_body_descriptions] == list(skeleton.names)
        assert [b.parent_id for b in theirs.rigid_body_descriptions] == [
            p + 1 for p in skeleton.parents
        ]
        assert descs.marker_sets[0].marker_names[0] == "Walker_Hip"


def expected_bones(frame: Frame):
    return points_z_up_to_y_up(frame.position), quats_z_up_to_y_up(frame.orientation)


def test_natnet_0_3_client_streams_from_the_emulator_by_multicast():
    runner = EmulatorThread(rate_hz=200, command_port=0, data_port=0)
    with runner as emulator:
        client = natnet.NatNetClient(
            server_ip_address="127.0.0.1",
            local_ip_address="127.0.0.1",
            command_port=emulator.command_port,
            data_port=emulator.data_port,
            use_multicast=True,
        )
        received = []
        client.on_data_frame_received_event.handlers.append(received.append)
        with client:
            assert client.server_info.application_name == "Motive"
            assert str(client.protocol_version) == "4.1.0.0"
            client.run_async()
            wait_for(lambda: len(received) >= 20)
            client.stop_async()
    assert len(received) >= 20
    for frame in received:
        original = runner.sent[frame.prefix.frame_number]
        positions, rotations = expected_bones(original)
        (skeleton,) = frame.skeletons
        np.testing.assert_allclose([b.pos for b in skeleton.rigid_bodies], positions, atol=1e-6)
        np.testing.assert_allclose([b.rot for b in skeleton.rigid_bodies], rotations, atol=1e-6)
        assert [b.tracking_valid for b in skeleton.rigid_bodies] == original.valid.tolist()
        assert len(frame.labeled_markers) == len(original.valid)


@pytest.mark.parametrize("bitstream", ["3.1", "4.1"])
def test_optitrack_sample_client_streams_from_the_emulator_by_unicast(bitstream, capsys):
    runner = EmulatorThread(rate_hz=200, command_port=0, multicast_group=None, bitstream=bitstream)
    with runner as emulator:
        client = natnetsdk_client.NatNetClient()
        client.set_server_address("127.0.0.1")
        client.set_client_address("127.0.0.1")
        client.set_use_multicast(False)
        client.set_print_level(0)
        client.command_port = emulator.command_port
        frames: list[dict] = []
        bodies: list[tuple] = []
        client.new_frame_listener = frames.append
        client.rigid_body_listener = lambda *body: bodies.append(body)
        assert client.run()
        try:
            wait_for(lambda: len(frames) >= 20)
        finally:
            stop_optitrack_sample(client)
    capsys.readouterr()  # the sample prints every frame
    assert client.get_application_name() == "Motive"
    assert client.get_nat_net_version_server()[:2] == [int(p) for p in bitstream.split(".")]
    assert len(frames) >= 20
    n_joints = toy_skeleton().n_joints
    assert all(f["skeleton_count"] == 1 and f["labeled_marker_count"] == n_joints for f in frames)
    # the rigid-body listener sees every skeleton bone: (id, position, rotation)
    numbers = [f["frame_number"] for f in frames]
    assert len(bodies) >= len(numbers) * n_joints
    for k, number in enumerate(numbers[: len(bodies) // n_joints]):
        positions, rotations = expected_bones(runner.sent[number])
        got = bodies[k * n_joints : (k + 1) * n_joints]
        assert [b[0] & 0xFFFF for b in got] == list(range(1, n_joints + 1))
        np.testing.assert_allclose([b[1] for b in got], positions, atol=1e-6)
        np.testing.assert_allclose([b[2] for b in got], rotations, atol=1e-6)


def optitrack_unpackers():
    """OptiTrack's sample decoder functions (name-mangled privates of its NatNetClient)."""
    client = natnetsdk_client.NatNetClient()
    return (
        client._NatNetClient__unpack_mocap_data,
        client._NatNetClient__unpack_data_descriptions,
    )


@pytest.mark.parametrize(
    "version", [Version(2, 10), Version(3, 0), Version(4, 0), Version(4, 1)], ids=str
)
def test_optitrack_sample_decodes_our_frames_to_the_same_values(version, capsys):
    unpack_frame, _ = optitrack_unpackers()
    sent = full_frame(11)
    payload = codec.encode_frame(sent, version)
    used, theirs = unpack_frame(payload, len(payload), version.major, version.minor)
    capsys.readouterr()
    assert used == len(payload) - 4  # everything but the end-of-data tag, which it ignores
    assert theirs.prefix_data.frame_number == 11
    bodies = theirs.rigid_body_data.rigid_body_list
    np.testing.assert_array_equal([b.pos for b in bodies], sent.rigid_bodies["position"])
    assert [b.tracking_valid for b in bodies] == [True, False]
    (skeleton,) = theirs.skeleton_data.skeleton_list
    np.testing.assert_array_equal(
        [b.rot for b in skeleton.rigid_body_list], sent.skeletons[0].bones["rotation"]
    )
    markers = theirs.labeled_marker_data.labeled_marker_list
    np.testing.assert_array_equal([m.pos for m in markers], sent.labeled_markers["position"])
    suffix = theirs.suffix_data
    assert suffix.timestamp == sent.timestamp
    assert suffix.is_recording and suffix.tracked_models_changed
    if version >= (3, 0):
        np.testing.assert_allclose(
            [m.residual for m in markers], sent.labeled_markers["residual"] * 1000.0, rtol=1e-6
        )  # the sample reports millimetres
        assert suffix.stamp_transmit == sent.transmit_timestamp
    if version >= (4, 0):
        assert suffix.prec_timestamp_secs == sent.precision_timestamp_seconds
        assert suffix.prec_timestamp_frac_secs == sent.precision_timestamp_fraction
    if version >= (4, 1):
        assert len(theirs.asset_data.asset_list) == 1


@pytest.mark.parametrize("version", [Version(3, 0), Version(4, 0), Version(4, 1)], ids=str)
def test_optitrack_sample_decodes_our_model_definitions(version, capsys):
    _, unpack_defs = optitrack_unpackers()
    sent = model_definitions()
    payload = codec.encode_model_definitions(sent, version)
    used, theirs = unpack_defs(payload, len(payload), version.major, version.minor)
    capsys.readouterr()
    assert used == len(payload)
    (skeleton,) = theirs.skeleton_list
    assert skeleton.name == b"Walker"  # the sample keeps names as bytes
    bones = skeleton.rigid_body_description_list
    assert [b.sz_name for b in bones] == [b"Hip", b"Ab"]
    assert [b.parent_id for b in bones] == [0, 1]
    if version >= (4, 0):
        assert bones[0].rb_marker_list[0].marker_name == "M1"
    assert theirs.force_plate_list[0].serial_number == b"FP-1"
    assert theirs.device_list[0].name == b"EMG"
    assert theirs.camera_list[0].name == b"Cam 1"
    assert len(theirs.asset_list) == 1
