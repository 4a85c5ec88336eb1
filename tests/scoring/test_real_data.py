"""The whole chain on real walking (Bandai Namco dataset-2, ../shared/fixtures)."""

from __future__ import annotations

import itertools
from dataclasses import replace
from functools import cache

import numpy as np
import pytest
from fixture_paths import BANDAI, bandai_files, require_fixtures
from scipy.spatial.transform import Rotation

from mocapbench.motion import Take
from mocapbench.motion.bvh import read_bvh
from mocapbench.motion.rotations import quat_apply, quat_multiply
from mocapbench.scoring.gait import cut_steps
from mocapbench.scoring.params import ScoringParameters
from mocapbench.scoring.pipeline import ScoringError, score_system

HEADLINE = ("pca_efficiency", "entropy_bits", "sparc", "ldlj")


@cache
def dataset2() -> tuple[tuple[str, Take], ...]:
    require_fixtures(BANDAI / "dataset-2")
    return tuple((p.name, read_bvh(p)) for p in bandai_files("dataset-2"))


def test_every_clip_yields_12_to_16_alternating_steps() -> None:
    for name, take in dataset2():
        cut = cut_steps(take)
        assert 12 <= len(cut.steps) <= 16, (name, len(cut.steps))
        sides = [s.side for s in cut.steps]
        assert all(a != b for a, b in itertools.pairwise(sides)), (name, sides)
        # consecutive steps share their boundary event
        assert all(a.stop == b.start for a, b in itertools.pairwise(cut.steps))


def test_oconnor_cross_checks_zeni_within_one_frame() -> None:
    for name, take in dataset2()[:8]:
        zeni = cut_steps(take).toe_offs
        oconnor = cut_steps(take, ScoringParameters(event_method="oconnor")).toe_offs
        for side in ("left", "right"):
            for event in zeni[side]:
                assert np.abs(oconnor[side] - event).min() <= 1, (name, side, event)


def test_scores_are_finite_and_in_range() -> None:
    score = score_system("bandai", list(dataset2()))
    measures = score.side_measures()
    for side in ("left", "right", "mean"):
        for key in HEADLINE:
            assert np.isfinite(measures[side][key]), (side, key)
        assert 0.3 < measures[side]["pca_efficiency"] < 1.0
        assert measures[side]["entropy_bits"] <= measures[side]["entropy_log2_n"] + 1e-9
    assert score.sides["left"].n_steps + score.sides["right"].n_steps >= 24 * 12
    assert score.software_version and score.parameters == ScoringParameters()


def rigid_and_flipped(take: Take, angle: float, shift: np.ndarray, seed: int) -> Take:
    """The same motion turned about the vertical, moved, with random quaternion signs."""
    turn = np.array([0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)])
    rotation = take.rotation.copy()
    rotation[:, 0] = quat_multiply(turn, rotation[:, 0])
    signs = np.where(np.random.default_rng(seed).random(rotation.shape[:2]) < 0.5, -1.0, 1.0)
    return replace(
        take,
        rotation=rotation * signs[..., None],
        root_position=quat_apply(turn, take.root_position) + shift,
    )


def test_rigid_transform_and_sign_flips_leave_every_measure_unchanged() -> None:
    takes = list(dataset2()[:8])
    moved = [
        (name, rigid_and_flipped(t, 2.2 - 0.7 * k, np.array([3.0, -1.5, 0.1 * k]), k))
        for k, (name, t) in enumerate(takes)
    ]
    before = score_system("a", takes).side_measures()
    after = score_system("b", moved).side_measures()
    for side in ("left", "right", "mean"):
        for key in HEADLINE:
            assert after[side][key] == pytest.approx(before[side][key], rel=1e-7, abs=1e-9), (
                side,
                key,
            )


def test_jitter_lowers_pca_efficiency_and_raises_entropy_monotonically() -> None:
    takes = list(dataset2()[:8])
    rng = np.random.default_rng(0)
    results = []
    for sigma_deg in (0.0, 0.25, 0.5, 1.0, 1.5):
        jittered = []
        for name, take in takes:
            noise = Rotation.from_rotvec(
                rng.normal(scale=np.radians(sigma_deg), size=(take.rotation.size // 4, 3))
            ).as_quat()
            jittered.append(
                (
                    name,
                    replace(
                        take,
                        rotation=quat_multiply(take.rotation, noise.reshape(take.rotation.shape)),
                    ),
                )
            )
        results.append(score_system("j", jittered).side_measures()["mean"])
    pca = [r["pca_efficiency"] for r in results]
    ent = [r["entropy_bits"] for r in results]
    assert all(a > b for a, b in itertools.pairwise(pca)), pca
    assert all(a < b for a, b in itertools.pairwise(ent)), ent


def test_too_few_steps_and_mixed_skeletons_are_clear_errors() -> None:
    short = BANDAI / "dataset-1" / "dataset-1_walk_normal_002.bvh"
    require_fixtures(short)
    with pytest.raises(ScoringError, match=r"found \d+ usable left-stance steps .* at least 5"):
        score_system("short", [("short", read_bvh(short))])
    name, take = dataset2()[0]
    fewer = replace(
        take, skeleton=replace(take.skeleton, names=(*take.skeleton.names[:-1], "Other"))
    )
    with pytest.raises(ScoringError, match="different skeleton"):
        score_system("mixed", [(name, take), ("other", fewer)])


def _with_noise(
    take: Take, rotation_deg: float, position_mm: float, rng: np.random.Generator
) -> Take:
    """Gaussian rotation noise on every joint and frame, and position noise on the pelvis (the
    fixtures carry the body's translation on Hips' position channels, joint 1)."""
    out = take
    if rotation_deg:
        size = (take.rotation.size // 4, 3)
        noise = Rotation.from_rotvec(rng.normal(scale=np.radians(rotation_deg), size=size))
        rotation = quat_multiply(take.rotation, noise.as_quat().reshape(take.rotation.shape))
        out = replace(out, rotation=rotation)
    if position_mm and out.local_translation is not None:
        moved = out.local_translation.copy()
        moved[:, 1] += rng.normal(scale=position_mm / 1000.0, size=moved[:, 1].shape)
        out = replace(out, local_translation=moved)
    return out


def _entropies(takes: list[tuple[str, Take]], readings: tuple[str, ...]) -> dict[str, float]:
    """Every reading's entropy (mean of the sides) from one cut-align-warp of ``takes``."""
    from mocapbench.scoring.align import align_quaternion_signs, extract_steps
    from mocapbench.scoring.measures import entropy
    from mocapbench.scoring.warp import register_steps

    params = ScoringParameters(bootstrap_resamples=0)
    per_side: dict[str, list] = {"left": [], "right": []}
    for name, take in takes:
        for step in extract_steps(take, cut_steps(take, params), name):
            per_side[step.side].append(step)
    out: dict[str, list[float]] = {r: [] for r in readings}
    for steps in per_side.values():
        warped = list(register_steps(align_quaternion_signs(steps, 3), params).steps)
        for reading in readings:
            out[reading].append(entropy(warped, replace(params, entropy_reading=reading)).bits)
    return {r: float(np.mean(v)) for r, v in out.items()}


QUALITY_READINGS = ("pooled-joint-mm", "fixed-width-mm")


@pytest.mark.parametrize("seed", [0, 1])
def test_entropy_rises_with_rotation_and_position_noise_for_every_quality_reading(
    seed: int,
) -> None:
    """Rotation noise 0.25-4° and pelvis position noise 1-10 mm on half the fixtures. The
    per-dimension and paper-concatenated readings are not held to this: docs/scoring.md
    shows where they fall, and they are marked there as not quality measures."""
    takes = list(dataset2()[:12])
    clean = _entropies(takes, QUALITY_READINGS)
    for kind, levels in (("rotation", (0.25, 0.5, 1.0, 2.0, 4.0)), ("position", (1, 2, 5, 10))):
        series = [clean]
        for level in levels:
            rng = np.random.default_rng([seed, int(level * 100)])
            noisy = [
                (name, _with_noise(t, level if kind == "rotation" else 0.0,
                                   level if kind == "position" else 0.0, rng))
                for name, t in takes
            ]  # fmt: skip
            series.append(_entropies(noisy, QUALITY_READINGS))
        for reading in QUALITY_READINGS:
            values = [s[reading] for s in series]
            assert all(a < b for a, b in itertools.pairwise(values)), (kind, reading, values)
