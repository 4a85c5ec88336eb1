"""Intervals over steps: resampling mechanics against direct computation, reproducibility,
narrowing with more steps, and coverage of a synthetic system's value over repeated walks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mocapbench.motion import Take
from mocapbench.motion.walker import BeltSchedule, Stage, synthesize
from mocapbench.scoring.measures import entropy_histograms, shannon_entropy
from mocapbench.scoring.params import ScoringParameters
from mocapbench.scoring.pipeline import SystemScore, compare_systems, score_system
from mocapbench.scoring.uncertainty import block_subsets, entropy_replicates, pca_replicates

MEASURES = ("pca_efficiency", "entropy_bits", "sparc", "ldlj")
CHUNKS, STEPS_PER_CHUNK = 10, 64


def test_block_subsets_keep_four_fifths_of_the_blocks_without_copies() -> None:
    subsets = block_subsets(50, 40, 5, np.random.default_rng(1))
    assert subsets.scale == pytest.approx(2.0)  # sqrt(m / d) with 8 of 10 blocks kept
    for rows in subsets.rows:
        assert len(rows) == 40 and len(set(rows.tolist())) == 40
        blocks = {int(r) // 5 for r in rows}
        assert len(blocks) == 8 and all(set(range(5 * b, 5 * b + 5)) <= set(rows) for b in blocks)


def _walk(steps: int, seed: int = 2, profile: str = "optitrack") -> Take:
    schedule = BeltSchedule((Stage(4.0, steps),))
    return synthesize(schedule, skeleton="vicon", rate_hz=60.0, seed=seed, profile=profile)


@pytest.fixture(scope="module")
def short_walk() -> Take:
    return _walk(44)


def test_resampled_measures_equal_a_direct_computation_on_the_selected_steps(
    short_walk: Take,
) -> None:
    """A replicate is the measure of its steps: entropy counted in the side's bins (numpy's
    histogram as the oracle), PCA efficiency of the selected rows scaled as the whole side
    (an SVD as the oracle)."""
    from mocapbench.scoring.align import align_quaternion_signs, extract_steps
    from mocapbench.scoring.gait import cut_steps
    from mocapbench.scoring.measures import feature_matrix, pca_with_gram
    from mocapbench.scoring.warp import register_steps

    params = ScoringParameters()
    cut = cut_steps(short_walk, params)
    steps = [s for s in extract_steps(short_walk, cut, "walk") if s.side == "left"]
    warped = list(register_steps(align_quaternion_signs(steps, 3), params).steps)
    subsets = block_subsets(len(warped), 5, 1, np.random.default_rng(3))
    histograms = entropy_histograms(warped, params)
    positions = np.stack([s.positions for s in warped]) * 1000.0
    for rows, replicate in zip(subsets.rows, entropy_replicates(histograms, subsets), strict=True):
        expected = []
        for joint, bins in enumerate(histograms.bin_counts):
            xyz = positions[:, :, joint, :]
            centred = xyz - xyz.reshape(-1, 3).mean(axis=0)
            edges = np.linspace(centred.min(), centred.max(), bins + 1)
            counts, _ = np.histogram(centred[rows].ravel(), bins=edges)
            p = counts[counts > 0] / counts.sum()
            expected.append(float(-(p * np.log2(p)).sum()) if bins >= 2 else 0.0)
        counted = histograms.per_histogram_bits(rows)
        assert counted == pytest.approx(np.array(expected), abs=1e-9)
        # the replicate adds only the first-order change of the bin width (delta method)
        assert abs(replicate - float(counted.mean())) < 0.05
    matrix = feature_matrix(warped, params.features)
    _, gram = pca_with_gram(matrix, params)
    std = matrix.std(axis=0)
    keep = std > params.near_constant_std
    for rows, replicate in zip(
        subsets.rows, pca_replicates(gram, subsets, params.n_components), strict=True
    ):
        scaled = matrix[rows][:, keep] / std[keep]
        singular = np.linalg.svd(scaled - scaled.mean(axis=0), compute_uv=False)
        share = (singular**2)[: params.n_components].sum() / (singular**2).sum()
        assert replicate == pytest.approx(share, rel=1e-9)
    assert shannon_entropy(np.arange(8.0), 8) == pytest.approx(3.0)


def test_intervals_are_reproducible_from_the_stored_seed(short_walk: Take) -> None:
    first = score_system("walker", [("walk", short_walk)])
    again = score_system("walker", [("walk", short_walk)])
    other = score_system("walker", [("walk", short_walk)], ScoringParameters(bootstrap_seed=1))
    assert first.parameters.as_dict()["bootstrap_seed"] == 0
    assert first.parameters.as_dict()["bootstrap_resamples"] == 100
    assert first.intervals() == again.intervals()
    assert first.intervals() != other.intervals()
    for side in ("left", "right", "mean"):
        for measure in MEASURES:
            low, high = first.intervals()[side][measure]
            assert low < first.side_measures()[side][measure] < high, (side, measure)
    none = score_system("walker", [("walk", short_walk)], ScoringParameters(bootstrap_resamples=0))
    assert none.intervals()["left"] == {}


@pytest.fixture(scope="module")
def one_system_many_walks() -> tuple[list[SystemScore], list[SystemScore]]:
    """One synthetic system (one seed: one body, one degradation), walked for 640 steps and
    cut into 10 walks of 64 steps, and into 2 walks of 320."""
    take = _walk(CHUNKS * STEPS_PER_CHUNK + 4, seed=7, profile="vicon")
    small = take.n_frames // CHUNKS
    big = take.n_frames // 2
    walks = [take.slice(k * small, (k + 1) * small) for k in range(CHUNKS)]
    halves = [take.slice(k * big, (k + 1) * big) for k in range(2)]
    score = lambda t: score_system("walker", [("walk", t)])  # noqa: E731
    return [score(t) for t in walks], [score(t) for t in halves]


def _width(score: SystemScore, measure: str) -> float:
    low, high = score.intervals()["mean"][measure]
    return high - low


def test_the_interval_narrows_as_one_over_root_n(
    one_system_many_walks: tuple[list[SystemScore], list[SystemScore]],
) -> None:
    walks, halves = one_system_many_walks
    steps = np.mean([w.sides["left"].n_steps for w in walks]), halves[0].sides["left"].n_steps
    expected = np.sqrt(steps[1] / steps[0])  # about sqrt(5)
    for measure in MEASURES:
        ratio = np.mean([_width(w, measure) for w in walks]) / np.mean(
            [_width(h, measure) for h in halves]
        )
        assert 0.6 * expected < ratio < 1.5 * expected, (measure, ratio, expected)


@pytest.mark.parametrize("measure", ["pca_efficiency", "sparc", "ldlj"])
def test_the_interval_covers_the_systems_value_over_repeated_walks(
    one_system_many_walks: tuple[list[SystemScore], list[SystemScore]], measure: str
) -> None:
    """The system's value at this walk length: the mean of the other walks' estimates. A 95 %
    interval covers it in 7 or more of 10 walks with probability 0.999. (Entropy is left out:
    its interval is too narrow for these persistent steps; the test below shows why.)"""
    walks, _ = one_system_many_walks
    covered = _coverage(walks, measure)
    assert covered >= 7, (measure, covered)


def _coverage(walks: list[SystemScore], measure: str) -> int:
    estimates = np.array([w.side_measures()["mean"][measure] for w in walks])
    covered = 0
    for k, walk in enumerate(walks):
        low, high = walk.intervals()["mean"][measure]
        covered += low <= np.delete(estimates, k).mean() <= high
    return covered


def test_with_independent_steps_the_entropy_interval_covers_too() -> None:
    """Why the entropy interval is narrow (docs/scoring.md): the walker's step-to-step
    variation is persistent (AR(1) over steps: latent stride factors 0.8, posture 0.95), so a
    walk's entropy moves with slow variation that resampling its own steps cannot see. The
    same system and walks with that persistence set to 0 (independent steps): the entropy
    interval covers the other walks' mean in 7 or more of 10 walks, as the others do."""
    import mocapbench.motion.walker.gait as gait

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(gait, "LATENT_PERSISTENCE", 0.0)
        patch.setattr(gait, "POSTURE_PERSISTENCE", 0.0)
        take = _walk(CHUNKS * STEPS_PER_CHUNK + 4, seed=7, profile="vicon")
    small = take.n_frames // CHUNKS
    walks = [
        score_system("walker", [("walk", take.slice(k * small, (k + 1) * small))])
        for k in range(CHUNKS)
    ]
    assert _coverage(walks, "entropy_bits") >= 7


def test_compare_gives_superiority_and_the_selectivity_interval() -> None:
    art = score_system("art", [("a", _walk(60, seed=4, profile="art"))])
    captury = score_system("captury", [("c", _walk(60, seed=4, profile="captury"))])
    comparison = compare_systems({"art": art, "captury": captury})
    better = comparison.superiority["pca_efficiency"]["art"]["captury"]
    worse = comparison.superiority["pca_efficiency"]["captury"]["art"]
    assert better["probability"] > 0.95
    assert better["probability"] + worse["probability"] == pytest.approx(1.0)
    low, high = better["difference_interval"]
    assert 0 < low <= better["difference"] <= high
    paper = comparison.selectivity_paper["pca_efficiency"]["art"]
    assert paper["ratio_interval"][0] <= paper["ratio"] <= paper["ratio_interval"][1]
    assert 0.0 <= paper["selective_probability"] <= 1.0
    assert dataclasses.asdict(art.parameters)["bootstrap_level"] == 0.95
