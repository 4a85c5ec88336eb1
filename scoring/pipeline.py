"""The whole chain for one system (several takes) and the comparison across systems.

steps (gait events) -> canonical heading, start at the origin -> quaternion sign alignment ->
rigid alignment + time warping onto one timeline per side -> feature matrix -> measures.
Pure functions of Takes: no files, no clocks. Every result carries its parameters and the
software version.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mocapbench.motion import SOFTWARE_VERSION, MocapbenchError, Take

from .align import StepData, align_quaternion_signs, extract_steps
from .gait import SIDES, RejectedStep, Side, StepCut, cut_steps
from .measures import (
    EntropyResult,
    Histograms,
    PCAResult,
    entropy_histograms,
    entropy_result,
    feature_matrix,
    pair_selectivity,
    paper_selectivity,
    pca_with_gram,
    ranking,
    smoothness_per_step,
)
from .params import ScoringParameters
from .uncertainty import (
    INTERVAL_MEASURES,
    Replicates,
    block_subsets,
    entropy_replicates,
    mean_replicates,
    paper_selectivity_intervals,
    pca_replicates,
    percentile_interval,
    resample_seed,
    spread_around,
    superiority,
)
from .warp import Registration, register_steps


class ScoringError(MocapbenchError):
    """Input that cannot be scored (too few steps, unequal skeletons, ...)."""


@dataclass(frozen=True)
class SideScore:
    side: str
    n_steps: int
    pca: PCAResult
    entropy: EntropyResult
    sparc: float
    ldlj: float
    step_durations: tuple[float, ...]
    registration: Registration
    replicates: Replicates = field(default_factory=lambda: Replicates({}))

    def measures(self) -> dict[str, Any]:
        return {
            "pca_efficiency": self.pca.efficiency,
            "components_needed": {f"{t:g}": n for t, n in self.pca.components_needed.items()},
            "explained_variance_ratio": [float(v) for v in self.pca.explained_ratio],
            "feature_columns": self.pca.n_columns,
            "dropped_columns": self.pca.dropped_columns,
            "entropy_bits": self.entropy.bits,
            "entropy_log2_n": self.entropy.log2_n,
            "entropy_bins": self.entropy.bins,
            "entropy_reading": self.entropy.reading,
            "sparc": self.sparc,
            "ldlj": self.ldlj,
            "canonical_frames": self.registration.reference.n_frames,
        }


@dataclass(frozen=True)
class TakeSummary:
    label: str
    frames: int
    rate_hz: float
    joints: int
    steps: int
    rejected: int
    gait_joints: dict[str, str]


@dataclass(frozen=True)
class SystemScore:
    system: str
    parameters: ScoringParameters
    takes: tuple[TakeSummary, ...]
    sides: dict[str, SideScore]
    rejected: tuple[tuple[str, RejectedStep], ...]
    software_version: str = SOFTWARE_VERSION
    belt_speeds: dict[str, list[float | None]] = field(default_factory=dict)

    def side_measures(self) -> dict[str, dict[str, float]]:
        """left, right and mean of the headline measures."""
        headline = (
            "pca_efficiency",
            "entropy_bits",
            "entropy_log2_n",
            "entropy_bins",
            "sparc",
            "ldlj",
        )
        out: dict[str, dict[str, float]] = {
            side: {k: self.sides[side].measures()[k] for k in headline} for side in SIDES
        }
        out["mean"] = {k: float(np.mean([out[s][k] for s in SIDES])) for k in headline}
        return out

    def side_replicates(self) -> dict[str, dict[str, np.ndarray]]:
        """Resampled values (estimate plus scaled deviations, scoring.uncertainty) per side and
        of the mean of the sides (each side's steps are resampled on their own; replicate r of
        the mean is the mean of both sides' r)."""
        out: dict[str, dict[str, np.ndarray]] = {
            side: self.sides[side].replicates.values for side in SIDES
        }
        out["mean"] = {
            m: (out["left"][m] + out["right"][m]) / 2.0
            for m in INTERVAL_MEASURES
            if m in out["left"] and m in out["right"]
        }
        return out

    def intervals(self) -> dict[str, dict[str, list[float]]]:
        """``[low, high]`` of every measure per side and of the mean (empty without resamples)."""
        level = self.parameters.bootstrap_level
        return {
            side: {m: list(percentile_interval(r, level)) for m, r in reps.items()}
            for side, reps in self.side_replicates().items()
        }

    def to_dict(self) -> dict[str, Any]:
        measures: dict[str, Any] = {side: self.sides[side].measures() for side in SIDES}
        measures["mean"] = self.side_measures()["mean"]
        return {
            "steps": {
                "left": self.sides["left"].n_steps,
                "right": self.sides["right"].n_steps,
                "rejected": len(self.rejected),
                "rejected_reasons": _reason_counts(self.rejected),
                "durations_s": {s: list(self.sides[s].step_durations) for s in SIDES},
                "belt_speed_kmh": self.belt_speeds,
            },
            "measures": measures,
            "intervals": self.intervals(),
            "takes": [t.__dict__ for t in self.takes],
        }


def _reason_counts(rejected: Sequence[tuple[str, RejectedStep]]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for _, step in rejected:
        key = step.reason.split(" ")[0] if step.reason[0].isdigit() else step.reason
        key = "duration" if "duration" in step.reason else key
        counts[key] = counts.get(key, 0) + 1
    return counts


Progress = Callable[[str], None]


def score_system(
    system: str,
    takes: Sequence[tuple[str, Take]],
    params: ScoringParameters | None = None,
    progress: Progress | None = None,
) -> SystemScore:
    """Score one system from its takes (``(label, take)`` pairs, e.g. file names)."""
    params = params or ScoringParameters()
    if not takes:
        raise ScoringError(f"system {system!r}: no takes to score")
    _check_same_skeleton(system, takes)
    per_side: dict[Side, list[StepData]] = {"left": [], "right": []}
    summaries, rejected = [], []
    for label, take in takes:
        cut = cut_steps(take, params)
        for step in extract_steps(take, cut, label):
            per_side[step.side].append(step)
        summaries.append(_summary(label, take, cut))
        rejected += [(label, r) for r in cut.rejected]
        if progress:
            progress(label)
    for side in SIDES:
        found = len(per_side[side])
        if found < params.min_steps_per_side:
            raise ScoringError(
                f"system {system!r}: found {found} usable {side}-stance steps "
                f"(and {len(rejected)} rejected) in {len(takes)} take(s); at least "
                f"{params.min_steps_per_side} per side are needed"
            )
    recorded = sum(len(per_side[side]) for side in SIDES)
    sides: dict[str, SideScore] = {
        side: _score_side(system, side, per_side[side], params, recorded) for side in SIDES
    }
    speeds: dict[str, list[float | None]] = {
        s: [st.belt_speed_kmh for st in per_side[s]] for s in SIDES
    }
    return SystemScore(system, params, tuple(summaries), sides, tuple(rejected), belt_speeds=speeds)


def _summary(label: str, take: Take, cut: StepCut) -> TakeSummary:
    return TakeSummary(
        label=label,
        frames=take.n_frames,
        rate_hz=take.rate_hz,
        joints=take.skeleton.n_joints,
        steps=len(cut.steps),
        rejected=len(cut.rejected),
        gait_joints=cut.joints.names(take.skeleton),
    )


def _check_same_skeleton(system: str, takes: Sequence[tuple[str, Take]]) -> None:
    first_label, first = takes[0]
    for label, take in takes[1:]:
        if not take.skeleton.same_structure(first.skeleton):
            raise ScoringError(
                f"system {system!r}: {label} has a different skeleton from {first_label} "
                f"({take.skeleton.n_joints} vs {first.skeleton.n_joints} joints, or other names "
                "or parents); one system must use one native skeleton"
            )


def _score_side(
    system: str, side: str, steps: list[StepData], params: ScoringParameters, recorded: int
) -> SideScore:
    signed = align_quaternion_signs(steps, params.sign_iterations)
    registration = register_steps(signed, params)
    warped = list(registration.steps)
    pca, gram = pca_with_gram(feature_matrix(warped, params.features), params)
    histograms = entropy_histograms(warped, params, recorded)
    entropy = entropy_result(histograms, len(warped))
    sparcs, ldljs = smoothness_per_step(signed)
    sparc_value, ldlj_value = _nanmean(sparcs), _nanmean(ldljs)
    replicates = _replicates(
        system, side, params, gram, histograms, (pca.efficiency, entropy.bits), sparcs, ldljs
    )
    return SideScore(
        side=side,
        n_steps=len(steps),
        pca=pca,
        entropy=entropy,
        sparc=sparc_value,
        ldlj=ldlj_value,
        step_durations=tuple(float(s.time[-1]) for s in steps),
        registration=registration,
        replicates=replicates,
    )


def _replicates(
    system: str,
    side: str,
    params: ScoringParameters,
    gram: np.ndarray,
    histograms: Histograms,
    pca_and_entropy: tuple[float, float],
    sparcs: np.ndarray,
    ldljs: np.ndarray,
) -> Replicates:
    """The side's resampled measures (scoring.uncertainty): after the per-step stages, only the
    measures are computed again for every selection of steps."""
    if params.bootstrap_resamples <= 0:
        return Replicates({})
    rng = resample_seed(params.bootstrap_seed, system, side)
    selections = block_subsets(
        len(histograms.starts) - 1, params.bootstrap_resamples, params.bootstrap_block_steps, rng
    )
    raw = {
        "pca_efficiency": (
            pca_and_entropy[0],
            pca_replicates(gram, selections, params.n_components),
        ),
        "entropy_bits": (pca_and_entropy[1], entropy_replicates(histograms, selections)),
        "sparc": (_nanmean(sparcs), mean_replicates(sparcs, selections)),
        "ldlj": (_nanmean(ldljs), mean_replicates(ldljs, selections)),
    }
    return Replicates({m: spread_around(e, r, selections.scale) for m, (e, r) in raw.items()})


def _nanmean(values: np.ndarray) -> float:
    return float(np.nanmean(values)) if np.isfinite(values).any() else float("nan")


@dataclass(frozen=True)
class Comparison:
    ranking: dict[str, list[str]]
    selectivity: dict[str, list[dict[str, float | str | bool]]]  # ours: neighbouring pairs
    selectivity_paper: dict[str, dict[str, dict[str, Any]]]  # per system, with its interval
    superiority: dict[str, dict[str, dict[str, dict[str, Any]]]] = field(default_factory=dict)


SideValues = dict[str, dict[str, float]]  # side (left, right, mean) -> measure -> value
SideReplicates = dict[str, dict[str, np.ndarray]]  # side -> measure -> resampled values


def compare_systems(systems: Mapping[str, SystemScore]) -> Comparison:
    """Rank order per measure, the paper's per-system selectivity (with its interval), our pair
    statistic, and per measure and ordered pair how likely A beats B (``superiority``)."""
    return compare_measures(
        {name: score.side_measures() for name, score in systems.items()},
        {name: score.side_replicates() for name, score in systems.items()},
        next(iter(systems.values())).parameters.bootstrap_level,
    )


def compare_measures(
    sides: dict[str, SideValues], replicates: dict[str, SideReplicates], level: float
) -> Comparison:
    """:func:`compare_systems` from each system's side measures and resampled values alone (as
    a stored score keeps them): the same comparison without the scores' curves."""
    order = ranking({name: s["mean"] for name, s in sides.items()})
    paper: dict[str, dict[str, dict[str, Any]]] = {
        m: dict(rows) for m, rows in paper_selectivity(sides).items()
    }
    for measure, per_system in paper_selectivity_intervals(replicates, level).items():
        for name, extra in per_system.items():
            if name in paper.get(measure, {}):
                paper[measure][name] = {**paper[measure][name], **extra}
    return Comparison(
        order,
        pair_selectivity(sides, order),
        paper,
        superiority({n: r["mean"] for n, r in replicates.items()}, sides, level),
    )
