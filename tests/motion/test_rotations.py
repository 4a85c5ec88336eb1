"""The numpy quaternion kernels against scipy's Rotation (the reference)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocapbench.motion.rotations import (
    euler_to_quat,
    make_continuous,
    quat_apply,
    quat_conjugate,
    quat_multiply,
)


def same_rotation(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.allclose(np.abs(np.einsum("...i,...i", a, b)), 1.0, atol=1e-12))


def test_multiply_conjugate_apply_match_scipy() -> None:
    a = Rotation.random(500, random_state=1)
    b = Rotation.random(500, random_state=2)
    v = np.random.default_rng(3).normal(size=(500, 3))
    assert same_rotation(quat_multiply(a.as_quat(), b.as_quat()), (a * b).as_quat())
    assert same_rotation(quat_conjugate(a.as_quat()), a.inv().as_quat())
    assert np.allclose(quat_apply(a.as_quat(), v), a.apply(v), atol=1e-12)


@pytest.mark.parametrize("order", ["ZXY", "XYZ", "YZX", "ZYX", "zxy", "XY", "Z"])
def test_euler_matches_scipy(order: str) -> None:
    angles = np.random.default_rng(4).uniform(-180, 180, size=(200, len(order)))
    expected = Rotation.from_euler(order, angles, degrees=True).as_quat()
    assert same_rotation(euler_to_quat(order, angles), expected)


def test_make_continuous_removes_sign_jumps() -> None:
    q = Rotation.from_euler("z", np.linspace(0, 300, 50)[:, None], degrees=True).as_quat()
    flipped = q * np.where(np.arange(50) % 3 == 0, -1.0, 1.0)[:, None]
    smooth = make_continuous(flipped)
    assert (np.einsum("ti,ti->t", smooth[1:], smooth[:-1]) > 0).all()
    assert same_rotation(smooth, q)
