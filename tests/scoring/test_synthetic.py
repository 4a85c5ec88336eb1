"""The scorer on the synthetic walker: known structure, known degradations."""

from __future__ import annotations

import itertools
from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from mocapbench.motion import Take
from mocapbench.motion.degrade import DegradationProfile
from mocapbench.motion.rotations import quat_apply, quat_multiply
from mocapbench.motion.walker import BeltSchedule, Stage, synthesize
from mocapbench.scoring.gait import cut_steps
from mocapbench.scoring.pipeline import score_system

SCHEDULE = BeltSchedule((Stage(4.0, 30), Stage(6.0, 30)))


@cache
def walk(profile: DegradationProfile | str = "ideal", seed: int = 3) -> Take:
    return synthesize(SCHEDULE, skeleton="vicon", rate_hz=100.0, seed=seed, profile=profile)


def test_steps_of_the_walker_alternate_and_carry_the_belt_speed() -> None:
    cut = cut_steps(walk())
    sides = [s.side for s in cut.steps]
    assert all(a != b for a, b in itertools.pairwise(sides))
    assert len(cut.steps) >= 56  # 60 steps walked, the first and last need both events
    speeds = [s.belt_speed_kmh for s in cut.steps]
    assert all(v is not None for v in speeds)
    assert min(speeds) == pytest.approx(4.0, abs=0.05)  # type: ignore[type-var]
    assert max(speeds) == pytest.approx(6.0, abs=0.05)  # type: ignore[type-var]


def test_toe_offs_match_the_walkers_own_events() -> None:
    take = walk()
    cut = cut_steps(take)
    truth = take.meta.extra["toe_off_s"]
    for side in ("left", "right"):
        found = take.time[cut.toe_offs[side]]
        nearest = [min(abs(np.asarray(truth[side]) - t)) for t in found]
        # Zeni's coordinate minimum sits within a few frames of the true toe-off
        assert np.median(nearest) < 0.05, side


def test_jitter_lowers_pca_efficiency_and_raises_entropy_monotonically() -> None:
    results = []
    for level in (0.0, 0.5, 1.0, 2.0, 4.0):
        profile = DegradationProfile(
            "jitter", 100.0, position_jitter_mm=level, rotation_jitter_deg=level / 2
        )
        results.append(score_system("j", [("walk", walk(profile))]).side_measures()["mean"])
    pca = [r["pca_efficiency"] for r in results]
    ent = [r["entropy_bits"] for r in results]
    assert all(a > b for a, b in itertools.pairwise(pca)), pca
    assert all(a < b for a, b in itertools.pairwise(ent)), ent


def test_sign_flips_and_rigid_transform_leave_measures_unchanged() -> None:
    take = walk(DegradationProfile("noisy", 100.0, position_jitter_mm=1.0, rotation_jitter_deg=0.5))
    angle = -2.4
    turn = np.array([0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)])
    rotation = take.rotation.copy()
    rotation[:, 0] = quat_multiply(turn, rotation[:, 0])
    flips = np.where(np.random.default_rng(9).random(rotation.shape[:2]) < 0.5, -1.0, 1.0)
    moved = replace(
        take,
        rotation=rotation * flips[..., None],
        root_position=quat_apply(turn, take.root_position) + np.array([4.0, 2.0, 0.3]),
        position=None,
        orientation=None,
    )
    before = score_system("a", [("walk", take)]).side_measures()
    after = score_system("b", [("walk", moved)]).side_measures()
    for side in ("left", "right", "mean"):
        for key in ("pca_efficiency", "entropy_bits", "sparc", "ldlj"):
            assert after[side][key] == pytest.approx(before[side][key], rel=1e-7), (side, key)


def test_profiles_rank_as_in_the_paper() -> None:
    """A.R.T. > Vicon > OptiTrack > Captury in PCA efficiency (Manns et al. 2016, Table)."""
    scores = {}
    for name in ("art", "vicon", "optitrack", "captury"):
        take = synthesize(SCHEDULE, skeleton="vicon", rate_hz=100.0, seed=2, profile=name)
        scores[name] = score_system(name, [(name, take)]).side_measures()["mean"]["pca_efficiency"]
    assert sorted(scores, key=scores.get, reverse=True) == ["art", "vicon", "optitrack", "captury"]  # type: ignore[arg-type]
