"""Running quality: the offline measures on the stage's take so far."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from mocapbench.motion import Take
from mocapbench.motion.walker import BeltSchedule, synthesize
from mocapbench.protocol.quality import QualitySnapshot, RunningQuality
from mocapbench.scoring.gait import cut_steps
from mocapbench.scoring.params import ScoringParameters
from mocapbench.scoring.pipeline import score_system


@cache
def stage(profile: str) -> Take:
    return synthesize(BeltSchedule.of((4.0, 40)), rate_hz=120.0, profile=profile, seed=7)


@pytest.mark.parametrize("profile", ["ideal", "optitrack"])
def test_the_snapshot_is_what_score_system_gives_for_the_same_take(profile: str) -> None:
    take = stage(profile)
    snapshot = RunningQuality(profile).evaluate(take)
    assert isinstance(snapshot, QualitySnapshot)
    score = score_system(profile, [("stage", take)])
    for side in ("left", "right"):
        assert snapshot.steps[side] == score.sides[side].n_steps >= 15
        assert snapshot.pca_efficiency[side] == score.sides[side].pca.efficiency
        assert snapshot.entropy_bits[side] == score.sides[side].entropy.bits


def test_parameters_are_passed_through() -> None:
    take = stage("ideal")
    params = ScoringParameters(n_components=5, entropy_reading="per-dimension")
    snapshot = RunningQuality("ideal", params).evaluate(take)
    assert snapshot is not None
    score = score_system("ideal", [("stage", take)], params)
    assert snapshot.pca_efficiency["left"] == score.sides["left"].pca.efficiency
    default = RunningQuality("ideal").evaluate(take)
    assert default is not None and default.pca_efficiency["left"] > snapshot.pca_efficiency["left"]


def test_a_degraded_system_scores_worse_than_an_ideal_one() -> None:
    ideal = RunningQuality("ideal").evaluate(stage("ideal"))
    captury = RunningQuality("captury").evaluate(stage("captury"))
    assert ideal is not None and captury is not None
    for side in ("left", "right"):
        assert captury.pca_efficiency[side] < ideal.pca_efficiency[side] - 0.05
        assert captury.entropy_bits[side] > ideal.entropy_bits[side]


def test_too_few_steps_give_none_not_a_meaningless_number() -> None:
    take = stage("ideal")
    quality = RunningQuality("ideal")
    assert quality.min_steps_per_side == 12  # 10 components + 2: PCA is not 100 % by construction
    cut = cut_steps(take)
    # the take up to the end of the 12th right step: a side short of 12 usable steps
    rights = cut.of_side("right")
    short = take.slice(0, rights[10].stop + 1)
    assert quality.evaluate(short) is None
    assert quality.evaluate(take.slice(0, 50)) is None  # no step at all
    longer = quality.evaluate(take.slice(0, rights[14].stop + 1))
    assert longer is not None and min(longer.steps.values()) >= 12
    assert max(longer.pca_efficiency.values()) < 1.0


def test_evaluate_is_pure() -> None:
    take = stage("vicon")
    before = take.rotation.copy()
    quality = RunningQuality("vicon")
    first, second = quality.evaluate(take), quality.evaluate(take)
    assert first == second
    assert np.array_equal(take.rotation, before)
