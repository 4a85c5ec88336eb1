"""Helpers for the Qualisys tests: a small skeleton, known Frames of it, a running emulator."""

from __future__ import annotations

import contextlib
import itertools
import struct
from collections.abc import AsyncIterator, Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from mocapbench.adapters.mocap.qualisys.emulator import QtmEmulator
from mocapbench.motion import Frame, Skeleton


def toy_skeleton() -> Skeleton:
    return Skeleton.from_edges(
        [
            ("Hips", None, [0.0, 0.0, 0.95]),
            ("Spine", "Hips", [0.0, 0.0, 0.1]),
            ("LeftUpLeg", "Hips", [0.09, 0.0, -0.05]),
            ("LeftLeg", "LeftUpLeg", [0.0, 0.0, -0.42]),
            ("RightUpLeg", "Hips", [-0.09, 0.0, -0.05]),
            ("RightLeg", "RightUpLeg", [0.0, 0.0, -0.42]),
        ]
    )


def toy_frames(n_joints: int = 6, seed: int = 0, first: int = 0) -> Iterator[Frame]:
    """Endless Frames with distinct, known poses (frame number i at time i / 100); now and
    then one joint is occluded."""
    rng = np.random.default_rng(seed)
    i = first
    while True:
        positions = rng.uniform(-1.0, 2.0, (n_joints, 3))
        orientations = Rotation.random(n_joints, random_state=int(rng.integers(1 << 31))).as_quat()
        valid = np.ones(n_joints, dtype=bool)
        valid[i % n_joints] = i % 7 != 0
        yield Frame(i, i / 100.0, 0, positions, orientations, valid)
        i += 1


def known_frames(count: int, seed: int = 0) -> list[Frame]:
    return list(itertools.islice(toy_frames(seed=seed), count))


@contextlib.asynccontextmanager
async def running_emulator(
    frames: list[Frame] | Iterator[Frame] | None = None,
    *,
    rate_hz: float = 200.0,
    port: int = 0,
    skeleton: Skeleton | None = None,
    first_frame_number: int = 1,
) -> AsyncIterator[QtmEmulator]:
    """An emulator on a free loopback port serving ``frames`` (default: endless toy frames)."""
    source = toy_frames() if frames is None else iter(frames)
    emulator = QtmEmulator(
        skeleton or toy_skeleton(),
        source,
        rate_hz=rate_hz,
        port=port,
        first_frame_number=first_frame_number,
    )
    async with emulator:
        yield emulator


def hand_packet(frame_number: int = 17, timestamp_us: int = 123_456_789) -> bytes:
    """A data packet with 6D, 6DRes, an unknown 3D component and a skeleton, by hand."""
    six_d = struct.pack("<iHH", 2, 3, 4)
    six_d += struct.pack("<3f9f", 1.0, 2.0, 3.0, 1, 0, 0, 0, 1, 0, 0, 0, 1)
    # the second body rotated 90° about Z; columns on the wire: (0,1,0), (-1,0,0), (0,0,1)
    six_d += struct.pack("<3f9f", 4.0, 5.0, 6.0, 0, 1, 0, -1, 0, 0, 0, 0, 1)
    six_d_res = struct.pack("<iHH", 1, 0, 0) + struct.pack(
        "<3f9ff", 7.0, 8.0, 9.0, 1, 0, 0, 0, 1, 0, 0, 0, 1, 0.25
    )
    markers = struct.pack("<IHH", 1, 0, 0) + struct.pack("<3f", 1.5, 2.5, 3.5)
    skeleton = struct.pack("<i", 2)
    skeleton += struct.pack("<i", 2)
    skeleton += struct.pack("<I3f4f", 1, 10.0, 20.0, 30.0, 0.0, 0.0, 0.0, 1.0)
    skeleton += struct.pack("<I3f4f", 2, 11.0, 21.0, 31.0, 0.0, 0.0, 1.0, 0.0)
    skeleton += struct.pack("<i", 0)
    components = [(5, six_d), (11, six_d_res), (1, markers), (18, skeleton)]
    body = struct.pack("<qII", timestamp_us, frame_number, len(components))
    for kind, payload in components:
        body += struct.pack("<II", 8 + len(payload), kind) + payload
    return struct.pack("<II", 8 + len(body), 3) + body
