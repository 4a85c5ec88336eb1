"""Degradation profiles: each parameter does what it says, and only that."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocapbench.motion import Take
from mocapbench.motion.degrade import DegradationProfile
from mocapbench.motion.walker import (
    BeltSchedule,
    WalkerError,
    degradation_profile,
    profile_names,
    stream_frames,
    synthesize,
)

SCHEDULE = BeltSchedule.of((4, 16))
RATE = 100.0


@pytest.fixture(scope="module")
def ideal() -> Take:
    return synthesize(SCHEDULE, rate_hz=RATE, seed=3)


def _with(**changes: object) -> Take:
    profile = DegradationProfile("test", **changes)  # type: ignore[arg-type]
    return synthesize(SCHEDULE, rate_hz=RATE, seed=3, profile=profile)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    diff = Rotation.from_quat(a.reshape(-1, 4)).inv() * Rotation.from_quat(b.reshape(-1, 4))
    return np.degrees(diff.magnitude()).reshape(a.shape[:-1])


def test_profiles_exist_with_the_papers_rates() -> None:
    assert profile_names() == ["ideal", "art", "vicon", "optitrack", "captury"]
    rates = {name: degradation_profile(name).rate_hz for name in profile_names()}
    assert rates == {"ideal": 120, "art": 250, "vicon": 150, "optitrack": 120, "captury": 50}
    assert degradation_profile("ideal").is_ideal
    assert not any(degradation_profile(n).is_ideal for n in profile_names()[1:])


def test_ideal_take_is_complete(ideal: Take) -> None:
    assert ideal.valid.all()
    assert np.isfinite(ideal.rotation).all()
    assert np.array_equal(ideal.frame, np.arange(ideal.n_frames))
    assert ideal.meta.system == "ideal"


def test_degradation_keeps_the_underlying_walk(ideal: Take) -> None:
    noisy = synthesize(SCHEDULE, rate_hz=RATE, seed=3, profile="vicon")
    assert noisy.meta.extra["toe_off_s"] == ideal.meta.extra["toe_off_s"]
    filled = np.isfinite(noisy.rotation).all(axis=(0, 2))
    assert np.median(_angle_deg(noisy.rotation, ideal.rotation)[:, filled]) < 1.0


def test_position_jitter_has_the_stated_rms(ideal: Take) -> None:
    take = _with(position_jitter_mm=2.0)
    rms_mm = 1000 * np.sqrt(np.mean((take.root_position - ideal.root_position) ** 2))
    assert rms_mm == pytest.approx(2.0, rel=0.1)
    assert np.array_equal(take.rotation, ideal.rotation)


def test_rotation_jitter_has_the_stated_rms_angle(ideal: Take) -> None:
    take = _with(rotation_jitter_deg=1.0)
    angles = _angle_deg(take.rotation, ideal.rotation)
    assert np.sqrt(np.mean(angles**2)) == pytest.approx(1.0, rel=0.1)


def test_correlated_jitter_changes_slowly(ideal: Take) -> None:
    white = _with(rotation_jitter_deg=1.0)
    slow = _with(rotation_jitter_deg=1.0, jitter_correlation_s=0.2)

    def step_change(take: Take) -> float:
        err = (
            Rotation.from_quat(take.rotation[:, 5]) * Rotation.from_quat(ideal.rotation[:, 5]).inv()
        )
        vec = err.as_rotvec()
        return float(np.abs(np.diff(vec, axis=0)).mean())

    assert step_change(slow) < 0.3 * step_change(white)


def test_lowpass_removes_most_of_white_jitter(ideal: Take) -> None:
    noisy = _with(rotation_jitter_deg=2.0)
    smoothed = _with(rotation_jitter_deg=2.0, lowpass_hz=6.0)
    raw = np.sqrt(np.mean(_angle_deg(noisy.rotation, ideal.rotation) ** 2))
    kept = np.sqrt(np.mean(_angle_deg(smoothed.rotation, ideal.rotation) ** 2))
    assert kept < 0.5 * raw


def test_occlusions_without_gap_filling_leave_nan_and_invalid(ideal: Take) -> None:
    take = _with(occlusion_rate_hz=0.5, occlusion_mean_s=0.2)
    hidden = ~take.valid
    assert 0.02 < hidden.mean() < 0.4
    assert take.valid[:, 0].all()  # the root is never lost
    missing = np.isnan(take.rotation[..., 0])
    assert missing.any() and np.all(hidden[missing])
    positions = take.global_positions()
    assert np.isnan(positions[hidden]).all(axis=-1).any()
    # a hidden joint hides everything hanging from it
    parents = np.array(take.skeleton.parents)
    assert np.all(hidden[:, 1:][hidden[:, parents[1:]]])


def test_gap_filling_interpolates_across_gaps(ideal: Take) -> None:
    take = _with(occlusion_rate_hz=0.5, occlusion_mean_s=0.2, gap_fill="linear")
    assert np.isfinite(take.rotation).all()
    assert (~take.valid).any()
    angles = _angle_deg(take.rotation, ideal.rotation)
    assert np.all(angles[take.valid] < 1e-6)
    assert np.median(angles[~take.valid]) < 10.0


def test_sign_flips_change_numbers_not_poses(ideal: Take) -> None:
    take = _with(sign_flip_rate_hz=0.5)
    flipped = np.einsum("tji,tji->tj", take.rotation, ideal.rotation) < 0
    assert 0.05 < flipped.mean() < 0.5
    assert np.allclose(take.global_positions(), ideal.global_positions(), atol=1e-9)


def test_dropped_frames_leave_gaps_in_the_numbering(ideal: Take) -> None:
    take = _with(drop_rate=0.05)
    assert take.dropped_frames == ideal.n_frames - take.n_frames
    assert take.dropped_frames / ideal.n_frames == pytest.approx(0.05, abs=0.02)
    assert take.meta.extra["belt_speed_kmh"].shape == (take.n_frames,)
    kept = take.frame
    assert np.allclose(take.rotation, ideal.rotation[kept])


def test_live_stream_degrades_causally_and_flags_gaps() -> None:
    profile = DegradationProfile(
        "live", occlusion_rate_hz=0.5, occlusion_mean_s=0.2, drop_rate=0.02, lowpass_hz=8.0,
        rotation_jitter_deg=1.0,
    )  # fmt: skip
    frames = list(itertools.islice(stream_frames(4.0, rate_hz=RATE, seed=3, profile=profile), 800))
    numbers = np.array([f.frame_number for f in frames])
    assert np.all(np.diff(numbers) >= 1) and numbers[-1] > len(frames)
    valid = np.stack([f.valid for f in frames])
    assert (~valid).any() and valid[:, 0].all()
    assert all(np.isfinite(f.position).all() for f in frames)  # gaps hold the last value


def test_bad_profiles_are_refused() -> None:
    with pytest.raises(WalkerError):
        DegradationProfile("x", gap_fill="spline")
    with pytest.raises(WalkerError):
        DegradationProfile("x", position_jitter_mm=-1.0)
    with pytest.raises(WalkerError):
        DegradationProfile("x", drop_rate=1.0)
    with pytest.raises(WalkerError):
        DegradationProfile("x", occlusion_rate_hz=1.0)
    with pytest.raises(WalkerError):
        degradation_profile("vhs")
