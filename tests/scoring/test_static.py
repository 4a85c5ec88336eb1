"""Spatial jitter, sway and creep of a standing subject (scoring/static.py) measured back from
poses with known white noise, a known sway and a known creep."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocapbench.scoring.static import static_table

RATE = 100.0
NAMES = ["Hips", "Spine", "Head", "LeftHand", "RightFoot"]


def standing(
    *,
    seconds: float = 10.0,
    noise_mm: float = 0.5,
    noise_deg: float = 0.3,
    sway_mm: float = 0.0,
    creep_mm_per_min: float = 0.0,
    walk_mps: float = 0.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Poses of a subject standing still: white noise of ``noise_mm`` RMS per axis on every
    joint, a common sway along x of ``sway_mm`` RMS at 0.3 Hz, a creep along y."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * RATE)) / RATE
    n_joints = len(NAMES)
    base = rng.uniform(-0.5, 0.5, (n_joints, 3)) + np.array([0.0, 0.0, 1.0])
    pos = np.repeat(base[None], len(t), axis=0)
    pos = pos + rng.normal(0, noise_mm * 1e-3, pos.shape)
    pos[:, :, 0] += (sway_mm * np.sqrt(2) * 1e-3 * np.sin(2 * np.pi * 0.3 * t))[:, None]
    pos[:, :, 1] += (creep_mm_per_min / 60e3 * t)[:, None]
    pos[:, :, 0] += (walk_mps * t)[:, None]
    angle = rng.normal(0, np.radians(noise_deg), (len(t), n_joints, 3))
    rest = Rotation.from_euler("z", rng.uniform(0, 3, (n_joints, 1)))
    quats = np.stack(
        [(rest[j] * Rotation.from_rotvec(angle[:, j])).as_quat() for j in range(n_joints)], axis=1
    )
    return t, pos, quats, np.ones((len(t), n_joints), dtype=bool)


def test_white_noise_is_measured_back_in_mm_and_degrees() -> None:
    table = static_table(NAMES, *standing(noise_mm=0.5, noise_deg=0.3))
    assert table.still
    for joint in table.joints:
        # 3-D RMS of per-axis sigma: sigma * sqrt(3); 1000 frames: a few % of sampling error
        assert joint.noise_mm == pytest.approx(0.5 * np.sqrt(3), rel=0.06)
        assert joint.total_mm == pytest.approx(0.5 * np.sqrt(3), rel=0.06)
        assert joint.noise_deg == pytest.approx(0.3 * np.sqrt(3), rel=0.06)
        assert joint.total_deg == pytest.approx(0.3 * np.sqrt(3), rel=0.06)
        assert joint.sway_mm < 0.3
        # none injected: what 10 s of 0.5 mm noise leaves, within three standard errors
        assert joint.creep_se_mm_per_min == pytest.approx(0.33 * np.sqrt(3), rel=0.15)
        assert joint.creep_mm_per_min < 3 * joint.creep_se_mm_per_min


def test_sway_is_separated_from_noise() -> None:
    table = static_table(NAMES, *standing(noise_mm=0.3, sway_mm=4.0))
    assert table.still
    for joint in table.joints:
        assert joint.noise_mm == pytest.approx(0.3 * np.sqrt(3), rel=0.08)  # sway left out
        assert joint.sway_mm == pytest.approx(4.0, rel=0.05)
        assert joint.total_mm == pytest.approx(np.hypot(4.0, 0.3 * np.sqrt(3)), rel=0.05)


def test_creep_is_measured_back() -> None:
    table = static_table(NAMES, *standing(noise_mm=0.5, creep_mm_per_min=6.0))
    assert table.median_creep_mm_per_min == pytest.approx(6.0, abs=0.5)


def test_a_walking_subject_is_not_still_and_the_table_says_so() -> None:
    table = static_table(NAMES, *standing(walk_mps=0.17))  # the walker's 0.6 km/h
    assert not table.still and "not standing still" in table.note
    assert table.fastest_joint_speed_mps == pytest.approx(0.17, rel=0.05)
    noisy = static_table(NAMES, *standing(noise_mm=3.0))  # noise is not motion
    assert noisy.still and noisy.fastest_joint_speed_mps < 0.01


def test_occluded_frames_are_left_out() -> None:
    t, pos, quats, valid = standing(noise_mm=0.5)
    valid[100:200, 1] = False
    pos[100:200, 1] = np.nan
    table = static_table(NAMES, t, pos, quats, valid)
    spine = next(j for j in table.joints if j.name == "Spine")
    assert spine.frames == len(t) - 100
    assert spine.noise_mm == pytest.approx(0.5 * np.sqrt(3), rel=0.06)
