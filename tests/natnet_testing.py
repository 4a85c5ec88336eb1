"""Helpers for the NatNet tests: a small skeleton and known Frames of it."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from collections.abc import Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from mocapbench.adapters.mocap.natnet import codec
from mocapbench.adapters.mocap.natnet.codec import (
    AnalogData,
    AssetData,
    AssetDescription,
    CameraDescription,
    DeviceDescription,
    ForcePlateDescription,
    FrameOfData,
    MarkerDescription,
    MarkerSetData,
    MarkerSetDescription,
    ModelDefinitions,
    RigidBodyDescription,
    RigidBodyMarkerDescription,
    SkeletonData,
    SkeletonDescription,
)
from mocapbench.adapters.mocap.natnet.emulator import NatNetEmulator
from mocapbench.motion import Frame, Skeleton


def toy_skeleton() -> Skeleton:
    return Skeleton.from_edges(
        [
            ("Hip", None, [0.0, 0.0, 0.95]),
            ("Ab", "Hip", [0.0, 0.0, 0.1]),
            ("LThigh", "Hip", [0.09, 0.0, -0.05]),
            ("LShin", "LThigh", [0.0, 0.0, -0.42]),
            ("RThigh", "Hip", [-0.09, 0.0, -0.05]),
            ("RShin", "RThigh", [0.0, 0.0, -0.42]),
        ]
    )


def toy_frames(n_joints: int = 6, seed: int = 0, first: int = 0) -> Iterator[Frame]:
    """Endless Frames with distinct, known poses (frame number i at time i / 120)."""
    rng = np.random.default_rng(seed)
    i = first
    while True:
        positions = rng.uniform(-1.0, 2.0, (n_joints, 3))
        orientations = Rotation.random(n_joints, random_state=int(rng.integers(1 << 31))).as_quat()
        valid = np.ones(n_joints, dtype=bool)
        valid[i % n_joints] = i % 7 != 0  # now and then one occluded joint
        yield Frame(i, i / 120.0, 0, positions, orientations, valid)
        i += 1


def full_frame(number: int = 42) -> FrameOfData:
    """Every block populated, with values exactly representable in float32."""
    rng = np.random.default_rng(number)

    def f32(*shape: int) -> np.ndarray:
        return rng.uniform(-2, 2, shape).astype(np.float32)

    bodies = codec.rigid_body_records([3, 4], f32(2, 3), f32(2, 4), f32(2), [1, 0])
    bones = codec.rigid_body_records((7 << 16) | np.arange(1, 22), f32(21, 3), f32(21, 4))
    markers = codec.labeled_marker_records(
        [7] * 50, range(1, 51), f32(50, 3), 0.014, codec.MODEL_SOLVED, f32(50)
    )
    return FrameOfData(
        frame_number=number,
        marker_sets=[MarkerSetData("Walker", f32(4, 3)), MarkerSetData("all", f32(2, 3))],
        unlabeled_markers=f32(3, 3),
        rigid_bodies=bodies,
        skeletons=[SkeletonData(7, bones)],
        assets=[AssetData(9, bodies[:1].copy(), markers[:3].copy())],
        labeled_markers=markers,
        force_plates=[AnalogData(1, [f32(2), f32(3)])],
        devices=[AnalogData(2, [f32(4)])],
        timecode=0x01020304,
        timecode_subframe=5,
        timestamp=12.5,
        camera_mid_exposure=10_000_000,
        camera_data_received=10_020_000,
        transmit_timestamp=10_030_000,
        precision_timestamp_seconds=1700000000,
        precision_timestamp_fraction=123,
        params=codec.IS_RECORDING | codec.TRACKED_MODELS_CHANGED,
    )


def mutate(packet: bytes, rng: np.random.Generator) -> bytes:
    """One random mutation of a datagram: flip, overwrite with an extreme value, cut, splice."""
    data = bytearray(packet)
    kind = int(rng.integers(6))
    if kind == 0 and data:  # flip a few bits
        for _ in range(int(rng.integers(1, 4))):
            data[int(rng.integers(len(data)))] ^= 1 << int(rng.integers(8))
    elif kind == 1 and len(data) >= 4:  # an extreme int32 where a count or size may sit
        at = int(rng.integers(len(data) - 3))
        value = int(rng.choice([0, 1, -1, 0x7FFFFFFF, -0x80000000, 0xFFFF, 65536]))
        data[at : at + 4] = (value & 0xFFFFFFFF).to_bytes(4, "little")
    elif kind == 2:  # truncate
        del data[int(rng.integers(len(data) + 1)) :]
    elif kind == 3:  # insert random bytes
        at = int(rng.integers(len(data) + 1))
        data[at:at] = rng.bytes(int(rng.integers(1, 16)))
    elif kind == 4 and len(data) > 1:  # delete a run
        at = int(rng.integers(len(data)))
        del data[at : at + int(rng.integers(1, 16))]
    elif len(data) > 4:  # change one payload byte, header size kept consistent
        data[int(rng.integers(4, len(data)))] = int(rng.integers(256))
        data[2:4] = ((len(data) - 4) & 0xFFFF).to_bytes(2, "little")
    return bytes(data)


def model_definitions() -> ModelDefinitions:
    bone = RigidBodyDescription(
        "Hip", 1, 0, (0.0, 0.95, 0.0), (RigidBodyMarkerDescription((0.5, 0.25, 0.0), 3, "M1"),)
    )
    return ModelDefinitions(
        (
            MarkerSetDescription("Walker", ("Walker_Hip", "Walker_Ab")),
            RigidBodyDescription("Stick", 2, -1, (0.0, 0.0, 0.0)),
            SkeletonDescription("Walker", 1, (bone, RigidBodyDescription("Ab", 2, 1, (0, 0.1, 0)))),
            ForcePlateDescription(
                1,
                "FP-1",
                0.5,
                0.375,
                (0.0, 0.0, 0.0),
                tuple(tuple(float(i == j) for j in range(12)) for i in range(12)),
                ((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)),
                2,
                1,
                ("Fx", "Fy"),
            ),
            DeviceDescription(2, "EMG", "SN9", 1, 1, ("ch1",)),
            CameraDescription("Cam 1", (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0)),
            AssetDescription(
                "Trained",
                1,
                5,
                (RigidBodyDescription("Seg", 1, -1, (0, 0, 0)),),
                (MarkerDescription("A", 1, (0.5, 0.5, 0.5), 0.015625, 0),),
            ),
        )
    )


class EmulatorThread:
    """The emulator on its own event loop in a thread, for the oracles' blocking clients."""

    def __init__(self, **options) -> None:
        self.sent: dict[int, Frame] = {}
        self.options = options
        self.ready = threading.Event()
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _frames(self):
        for frame in toy_frames():
            self.sent[frame.frame_number] = frame
            yield frame

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.emulator = NatNetEmulator(toy_skeleton(), self._frames(), **self.options)
        self.loop.run_until_complete(self.emulator.start())
        self.ready.set()
        self.loop.run_forever()
        self.loop.run_until_complete(self.emulator.stop())

    def __enter__(self) -> NatNetEmulator:
        self.thread.start()
        assert self.ready.wait(5)
        return self.emulator

    def __exit__(self, *exc) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


def wait_for(condition, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)


def stop_optitrack_sample(client) -> None:
    """The sample's data thread blocks in recvfrom (no timeout; unicast data come on the
    command socket), and closing a socket does not wake it on Linux: wake it with a datagram."""
    client.stop_threads = True
    port = client.data_socket.getsockname()[1]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as waker:
        waker.sendto(b"\0\0\0\0", ("127.0.0.1", port))
    client.data_thread.join(5)
    client.shutdown()
