"""Helpers for the NatNet tests: a small skeleton and known Frames of it."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from mocapbench.motion import Frame, Skeleton
from scipy.spatial.transform import Rotation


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
