"""Each scoring stage on its own, with a known answer."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from mocapbench.motion import Skeleton
from mocapbench.scoring.align import (
    StepData,
    align_quaternion_signs,
    apply_floor_transform,
    rigid_floor_alignment,
)
from mocapbench.scoring.joints import JointsNotFound, find_gait_joints, name_words
from mocapbench.scoring.measures import (
    dimensionless_jerk,
    log_dimensionless_jerk,
    pca_efficiency,
    shannon_entropy,
    sparc,
)
from mocapbench.scoring.params import JointNames, ScoringParameters
from mocapbench.scoring.warp import canonical_map, dtw_path, register_steps, resample_step, slerp

# -- rigid alignment in the floor plane -----------------------------------------------------------


def kabsch_2d(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray]:
    """Independent SVD solution of the same least-squares problem."""
    s = source[:, :2] - source[:, :2].mean(0)
    t = target[:, :2] - target[:, :2].mean(0)
    u, _, vt = np.linalg.svd(s.T @ t)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1, d]) @ u.T
    shift = target[:, :2].mean(0) - r @ source[:, :2].mean(0)
    return float(np.arctan2(r[1, 0], r[0, 0])), shift


@pytest.mark.parametrize("angle", [0.3, 2.5, -2.9, np.pi - 1e-3])
def test_rigid_alignment_recovers_a_known_transform(angle: float) -> None:
    rng = np.random.default_rng(1)
    source = rng.normal(size=(200, 3))
    c, s = np.cos(angle), np.sin(angle)
    target = source @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + [1.7, -0.4, 0.0]
    target += rng.normal(scale=1e-3, size=target.shape)
    found, shift = rigid_floor_alignment(source, target)
    assert abs(np.angle(np.exp(1j * (found - angle)))) < 1e-3
    assert np.allclose(shift, [1.7, -0.4], atol=1e-3)
    svd_angle, svd_shift = kabsch_2d(source, target)
    assert abs(np.angle(np.exp(1j * (found - svd_angle)))) < 1e-9
    assert np.allclose(shift, svd_shift, atol=1e-9)


def make_step(n: int = 40, joints: int = 3, seed: int = 0) -> StepData:
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, n)
    base = np.stack([np.sin(2 * np.pi * t * (k + 1)) for k in range(joints)], axis=1)
    positions = np.stack([base, base**2, 0.1 * base], axis=2) + rng.normal(
        scale=1e-3, size=(n, joints, 3)
    )
    rotations = Rotation.from_rotvec(positions.reshape(-1, 3) * 0.3).as_quat().reshape(n, joints, 4)
    return StepData("left", positions, rotations, t * 0.6, n / 0.6, 1, None, f"synthetic:{seed}")


def test_floor_transform_moves_points_and_root_rotation() -> None:
    step = make_step()
    moved = apply_floor_transform(step, np.pi / 2, np.array([1.0, 2.0]))
    p = step.positions[5, 1]
    assert np.allclose(moved.positions[5, 1], [-p[1] + 1.0, p[0] + 2.0, p[2]])
    expected = Rotation.from_euler("z", 90, degrees=True) * Rotation.from_quat(step.rotations[:, 0])
    assert np.allclose(np.abs(np.sum(moved.rotations[:, 0] * expected.as_quat(), 1)), 1.0)
    assert np.array_equal(moved.rotations[:, 1:], step.rotations[:, 1:])  # local rotations kept


# -- quaternion hemispheres ---------------------------------------------------------------------


def test_sign_alignment_undoes_random_flips() -> None:
    steps = [make_step(seed=k) for k in range(6)]
    rng = np.random.default_rng(5)
    flipped = [
        replace(
            s,
            rotations=s.rotations
            * np.where(rng.random(s.rotations.shape[:2]) < 0.5, -1.0, 1.0)[..., None],
        )
        for s in steps
    ]
    a = align_quaternion_signs(steps)
    b = align_quaternion_signs(flipped)
    for x, y in zip(a, b, strict=True):
        assert np.allclose(x.rotations, y.rotations)
    # every joint of every step in one hemisphere, continuous in time
    for s in b:
        assert (np.einsum("tji,tji->tj", s.rotations[1:], s.rotations[:-1]) > 0).all()


# -- time warping -------------------------------------------------------------------------------


def test_slerp_matches_scipy() -> None:
    keys = Rotation.random(2, random_state=3)
    t = np.linspace(0, 1, 11)
    expected = Slerp([0, 1], keys)(t).as_quat()
    got = slerp(np.tile(keys[0].as_quat(), (11, 1)), np.tile(keys[1].as_quat(), (11, 1)), t)
    assert np.allclose(np.abs(np.sum(got * expected, axis=1)), 1.0)


def test_dtw_path_agrees_with_dtw_python() -> None:
    dtw = pytest.importorskip("dtw")  # GPL, test-only oracle
    rng = np.random.default_rng(2)
    a = np.cumsum(rng.normal(size=(50, 6)), axis=0)
    b = np.cumsum(rng.normal(size=(44, 6)), axis=0)
    ours = dtw_path(a, b, band=10.0, penalty=0.0)  # band wide enough to be no constraint
    theirs = dtw.dtw(a, b, dist_method="sqeuclidean", step_pattern=dtw.symmetric1)
    cost = ((a[ours[:, 0]] - b[ours[:, 1]]) ** 2).sum()
    assert cost == pytest.approx(theirs.distance, rel=1e-9)
    assert (ours[0] == [0, 0]).all() and (ours[-1] == [49, 43]).all()


def test_canonical_map_is_slope_limited_and_fixed_at_the_ends() -> None:
    path = np.array(
        [(0, 0), (1, 0), (2, 0), (3, 0), (4, 1), (5, 2), (5, 3), (5, 4), (6, 5), (9, 9)]
    )
    mapping = canonical_map(path, n_step=10, n_reference=10)
    assert mapping[0] == 0.0 and mapping[-1] == pytest.approx(9.0)
    steps = np.diff(mapping)
    assert (steps > 0).all() and steps.min() >= 0.5 * 0.99 and steps.max() <= 2.0 * 1.01


def test_registration_undoes_a_known_time_warp() -> None:
    """Steps that are time-warped copies of one motion come back onto one timeline."""
    original = make_step(n=60)
    steps = []
    for k, alpha in enumerate([0.0, 0.3, -0.3, 0.2, -0.15]):
        n = 50 + 4 * k
        t = np.linspace(0, 1, n)  # a smooth warp with slopes 1 +- alpha, inside the limits
        at = (t + alpha * np.sin(2 * np.pi * t) / (2 * np.pi)) * (original.n_frames - 1)
        steps.append(replace(resample_step(original, at), source=f"warp{k}"))
    registered = register_steps(steps, ScoringParameters(warp_penalty=0.0, warp_band=0.5))
    stacked = np.stack([s.positions for s in registered.steps])
    spread_after = np.abs(stacked - stacked.mean(0)).max()
    linear = np.stack(
        [resample_step(s, np.linspace(0, s.n_frames - 1, 58)).positions for s in steps]
    )
    spread_before = np.abs(linear - linear.mean(0)).max()
    assert spread_after < 0.2 * spread_before


# -- measures -----------------------------------------------------------------------------------


def test_sparc_and_ldlj_match_the_authors_published_values() -> None:
    t = np.arange(-1, 1, 0.01)
    move = np.exp(-5 * t**2)
    assert sparc(move, 100.0) == pytest.approx(-1.41403, abs=5e-6)
    assert dimensionless_jerk(move, 100.0) == pytest.approx(-335.74684, abs=5e-5)
    assert log_dimensionless_jerk(move, 100.0) == pytest.approx(-5.81636, abs=5e-6)
    tau = np.arange(0, 1.0001, 0.01)
    minimum_jerk = 30 * tau**2 - 60 * tau**3 + 30 * tau**4
    assert sparc(minimum_jerk, 100.0) == pytest.approx(-1.40583, abs=5e-5)
    assert log_dimensionless_jerk(minimum_jerk, 100.0) == pytest.approx(-5.30163, abs=5e-5)
    assert np.isnan(sparc(np.zeros(50), 100.0))


def test_pca_efficiency_of_low_rank_data() -> None:
    rng = np.random.default_rng(0)
    scores = rng.normal(size=(80, 3))
    matrix = scores @ rng.normal(size=(3, 40)) + rng.normal(scale=1e-6, size=(80, 40))
    matrix = np.hstack([matrix, np.ones((80, 2))])  # constant columns are dropped
    result = pca_efficiency(matrix, ScoringParameters(n_components=3))
    assert result.efficiency == pytest.approx(1.0, abs=1e-9)
    assert result.dropped_columns == 2
    assert result.components_needed[0.99] <= 3
    noisy = pca_efficiency(
        matrix + rng.normal(scale=0.5, size=matrix.shape), ScoringParameters(n_components=3)
    )
    assert noisy.efficiency < result.efficiency


def test_entropy_bounds() -> None:
    uniform = np.repeat(np.arange(64.0), 10)
    assert shannon_entropy(uniform, 64) == pytest.approx(6.0)
    distinct = np.random.default_rng(1).normal(size=4096)
    assert shannon_entropy(distinct, 10**8) == pytest.approx(12.0, abs=1e-3)  # log2 N
    assert shannon_entropy(np.ones(10), 100) == 0.0


# -- joints by name -----------------------------------------------------------------------------


def skeleton_of(names: list[str]) -> Skeleton:
    return Skeleton(tuple(names), (-1, *([0] * (len(names) - 1))), np.zeros((len(names), 3)))


@pytest.mark.parametrize(
    ("names", "expected"),
    [
        (["Hips", "Foot_L", "Toes_L", "Foot_R", "Toes_R"], ("Hips", "Foot_L", "Toes_L")),
        (["Hip", "LFoot", "LToe", "RFoot", "RToe"], ("Hip", "LFoot", "LToe")),
        (
            ["Hips", "LeftFoot", "LeftToeBase", "RightFoot", "RightToeBase"],
            ("Hips", "LeftFoot", "LeftToeBase"),
        ),
        (["Pelvis", "LFoot", "LToes", "RFoot", "RToes"], ("Pelvis", "LFoot", "LToes")),
        (["Pelvis", "L_Ankle", "L_Foot", "R_Ankle", "R_Foot"], ("Pelvis", "L_Ankle", "L_Foot")),
        (
            [
                "mixamorig:Hips",
                "mixamorig:LeftFoot",
                "mixamorig:LeftToe_End",
                "mixamorig:RightFoot",
                "mixamorig:RightToe_End",
            ],
            ("mixamorig:Hips", "mixamorig:LeftFoot", "mixamorig:LeftToe_End"),
        ),
        (
            ["pelvis", "left_foot", "left_toes", "right_foot", "right_toes"],
            ("pelvis", "left_foot", "left_toes"),
        ),
    ],
)
def test_gait_joints_by_name(names: list[str], expected: tuple[str, str, str]) -> None:
    skeleton = skeleton_of(names)
    found = find_gait_joints(skeleton).names(skeleton)
    assert (found["pelvis"], found["left_foot"], found["left_toe"]) == expected
    assert found["right_foot"].lower().replace("left", "") != found["left_foot"].lower()


def test_gait_joints_overrides_and_errors() -> None:
    skeleton = skeleton_of(["Root", "A", "B", "C", "D"])
    with pytest.raises(JointsNotFound, match="no a left foot or ankle joint found"):
        find_gait_joints(skeleton)
    overrides = JointNames(
        pelvis="Root", left_foot="A", left_toe="B", right_foot="C", right_toe="D"
    )
    found = find_gait_joints(skeleton, overrides).names(skeleton)
    assert found == {
        "pelvis": "Root",
        "left_foot": "A",
        "left_toe": "B",
        "right_foot": "C",
        "right_toe": "D",
    }


def test_name_words() -> None:
    assert name_words("mixamorig:LeftToeBase") == ["left", "toe", "base"]
    assert name_words("LFoot") == ["l", "foot"]
    assert name_words("Foot_L") == ["foot", "l"]


def _sides(values: dict[str, tuple[float, float]], measure: str) -> dict:
    return {
        name: {
            "left": {measure: left},
            "right": {measure: right},
            "mean": {measure: (left + right) / 2},
        }
        for name, (left, right) in values.items()
    }


def test_paper_selectivity_is_per_system_against_the_closest_system() -> None:
    """The paper's rule, worked by hand: own |left - right| against the distance of the mean
    to the closest other system's mean; selective when that distance is >= 3 times larger."""
    from mocapbench.scoring.measures import paper_selectivity

    values = {"a": (0.990, 0.989), "b": (0.970, 0.960), "c": (0.900, 0.800)}
    result = paper_selectivity(_sides(values, "pca_efficiency"))["pca_efficiency"]
    # a: mean 0.9895, own 0.001; closest b (mean 0.965) at 0.0245 -> ratio 24.5, selective
    assert result["a"]["closest"] == "b"
    assert result["a"]["own_difference"] == pytest.approx(0.001)
    assert result["a"]["distance_to_closest"] == pytest.approx(0.0245)
    assert result["a"]["ratio"] == pytest.approx(24.5) and result["a"]["selective"]
    # b: own 0.010, closest a at 0.0245 -> 2.45, not selective (the pair statistic would
    # judge a-b by the larger difference of the two, 0.010, and call them apart: 2.45 > 1)
    assert result["b"]["closest"] == "a" and result["b"]["ratio"] == pytest.approx(2.45)
    assert not result["b"]["selective"]
    # c: own 0.100, closest b (mean 0.965 vs 0.85) at 0.115 -> 1.15
    assert result["c"]["closest"] == "b" and result["c"]["ratio"] == pytest.approx(1.15)


def test_paper_selectivity_threshold_is_three_inclusive() -> None:
    from mocapbench.scoring.measures import paper_selectivity

    values = {"a": (1.0, 2.0), "b": (4.5, 4.5)}  # a: own 1, mean 1.5; b at 4.5: distance 3
    result = paper_selectivity(_sides(values, "ldlj"))["ldlj"]
    assert result["a"]["ratio"] == pytest.approx(3.0) and result["a"]["selective"]
    assert result["b"]["ratio"] == float("inf") and result["b"]["selective"]


def test_paper_entropy_concatenates_every_dimensions_bins_into_one_entropy() -> None:
    """Worked by hand: two dimensions, four steps; each dimension in ceil(1.5 * recorded
    steps * max|x|) bins over its [min, max]; one distribution over all six bins."""
    from mocapbench.scoring.measures import _histograms

    first = np.array([0.0, 0.0, 1.0, 1.0])  # 1.5 * 2 recorded steps * 1 -> 3 bins: counts 2, 0, 2
    second = np.array([0.0, 0.25, 0.5, 0.5])  # 1.5 * 2 * 0.5 -> 2 bins: counts 1, 3
    histograms = _histograms([first[:, None], second[:, None]], [3, 2], "paper-concatenated", 1)
    from dataclasses import replace

    histograms = replace(histograms, concatenated=True)
    p = np.array([2, 2, 1, 3]) / 8.0
    assert histograms.bits() == pytest.approx(float(-(p * np.log2(p)).sum()))


def test_the_paper_preset_names_itself_and_reads_the_text() -> None:
    from mocapbench.daemon.score_overrides import parse_overrides

    paper = ScoringParameters.paper()
    assert paper.as_dict()["method"] == "paper"
    assert (paper.features, paper.entropy_reading, paper.canonical_frames) == (
        "rotations",
        "paper-concatenated",
        None,
    )
    assert ScoringParameters().method == "ours"
    assert parse_overrides(["method=paper"]) == paper
    assert parse_overrides(["method=paper", "canonical_frames=100"]).canonical_frames == 100
