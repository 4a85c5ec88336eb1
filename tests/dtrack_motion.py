"""A small moving ART-Human body for client/emulator tests (independent of the walker)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from mocapbench.motion import Frame, Skeleton


def swinging_frames(skeleton: Skeleton, rate_hz: float = 100.0) -> Iterator[Frame]:
    """Every joint swings about its own Y axis; the root walks along +X at 1.1 m/s.

    Offsets are copied: Skeleton keeps them read-only and scipy's apply rejects those.
    """
    phases = np.linspace(0, np.pi, skeleton.n_joints)
    k = 0
    while True:
        t = k / rate_hz
        local = Rotation.from_euler("y", 0.4 * np.sin(2 * np.pi * 0.9 * t + phases)[:, None])
        position = np.zeros((skeleton.n_joints, 3))
        orientation: list[Rotation] = []
        for j, parent in enumerate(skeleton.parents):
            if parent < 0:
                position[j] = (1.1 * t, 0.0, 0.95)
                orientation.append(local[j])
            else:
                position[j] = position[parent] + orientation[parent].apply(
                    np.array(skeleton.offsets[j])
                )
                orientation.append(orientation[parent] * local[j])
        yield Frame(
            frame_number=k,
            source_time=t,
            host_time_ns=0,
            position=position,
            orientation=np.stack([r.as_quat() for r in orientation]),
            valid=np.ones(skeleton.n_joints, dtype=bool),
        )
        k += 1
