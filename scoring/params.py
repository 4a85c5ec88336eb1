"""The one frozen parameters object of the scoring pipeline. Defaults follow the paper where its
text decides a choice and are ours elsewhere (docs/scoring.md); ``paper()`` reads it literally."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

EventMethod = Literal["zeni", "oconnor"]
EntropyReading = Literal["pooled-joint-mm", "per-dimension", "fixed-width-mm", "paper-concatenated"]
Method = Literal["ours", "paper"]
FeatureSet = Literal["rotations", "positions"]


@dataclass(frozen=True)
class JointNames:
    """Joints the step detector uses; ``None`` means "find by name" (see scoring.joints)."""

    pelvis: str | None = None
    left_foot: str | None = None
    right_foot: str | None = None
    left_toe: str | None = None
    right_toe: str | None = None


@dataclass(frozen=True)
class ScoringParameters:
    """Every choice of the pipeline. A score carries these, so it can be reproduced.

    Steps
      ``event_method``: toe-off by Zeni et al. 2008 (minimum of toe minus pelvis along the
      progression axis) or O'Connor et al. 2007 (peak of the foot centre's vertical velocity).
      ``lowpass_hz``: 4th-order zero-lag Butterworth applied to the event signals only.
      ``min_step_s``/``max_step_s``: plausible step durations; ``duration_tolerance``: steps
      further than this fraction from the median duration of their side are rejected.
      ``max_gap_frames``: a step with a longer run of dropped frames, or any missing sample
      of a joint (an occlusion that was not gap-filled), is rejected.
    Alignment and warping
      ``sign_iterations``: passes of the per-joint quaternion hemisphere alignment.
      ``warp_band``: Sakoe-Chiba band as a fraction of the reference length; ``warp_penalty``:
      cost added to each non-diagonal DTW move (the slope constraint, relative to the median
      frame distance); ``warp_smoothing``: Gaussian width (frames) of the smoothing of the
      DTW correspondences before the slope limits (1/2 to 2) apply;
      ``reference_iterations``: refinements of the medoid reference.
      ``canonical_frames``: length of the canonical timeline. Every system's steps are
      resampled to the same length so that PCA has the same columns and entropy the same
      sample count for systems of different frame rates (otherwise entropy mostly ranks
      frame rates); ``None`` keeps the median step length at the native rate.
    Measures
      ``features``: what a step vector holds for PCA — ``rotations`` (the paper: root position
      plus every joint's sign-aligned local quaternion) or ``positions`` (global joint positions).
      ``n_components`` (10 in the paper) and ``variance_thresholds`` for components needed.
      ``near_constant_std``: feature columns with a smaller standard deviation are dropped
      before scaling to unit variance (they would only amplify rounding noise).
      ``entropy_reading``/``entropy_bin_factor``/``entropy_bin_width_mm``: see scoring.measures.
      ``min_steps_per_side``: fewer usable steps is an error, not a score.
    Method
      ``method``: ``ours`` (the defaults) or ``paper``, the literal reading of Manns et al.
      2016 (:meth:`paper`): set by the preset, stored with every score.
    Uncertainty (scoring.uncertainty)
      ``bootstrap_resamples`` delete-d subsets of each side's steps (0: no intervals), drawn
      from ``bootstrap_seed`` (with the system and side names, so a score is reproducible), in
      blocks of ``bootstrap_block_steps`` consecutive steps (steps are not independent);
      ``bootstrap_level``: the coverage of the intervals.
    """

    event_method: EventMethod = "zeni"
    lowpass_hz: float = 6.0
    min_step_s: float = 0.25
    max_step_s: float = 1.5
    duration_tolerance: float = 0.3
    max_gap_frames: int = 2
    joints: JointNames = field(default_factory=JointNames)

    sign_iterations: int = 3
    warp_band: float = 0.2
    warp_penalty: float = 0.1
    warp_smoothing: float = 1.0
    reference_iterations: int = 2
    canonical_frames: int | None = 100

    features: FeatureSet = "rotations"
    n_components: int = 10
    variance_thresholds: tuple[float, ...] = (0.90, 0.99)
    near_constant_std: float = 1e-9
    entropy_reading: EntropyReading = "pooled-joint-mm"
    entropy_bin_factor: float = 1.5
    entropy_bin_width_mm: float = 1.0
    min_steps_per_side: int = 5

    bootstrap_resamples: int = 100
    bootstrap_seed: int = 0
    bootstrap_level: float = 0.95
    bootstrap_block_steps: int = 1

    method: Method = "ours"

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def paper(cls, **changes: Any) -> ScoringParameters:
        """The paper's method read literally (docs/scoring.md has each choice and its phrase):
        the §3.2 step vectors (root position and joint quaternions), entropy of every
        dimension of those vectors in ceil(1.5 * recorded steps * max|x|) bins, the bins of
        all dimensions concatenated into one entropy, native timing (no resampling to a common
        length); selectivity is the paper's per-system statistic in every comparison."""
        preset: dict[str, Any] = {
            "method": "paper",
            "features": "rotations",
            "entropy_reading": "paper-concatenated",
            "canonical_frames": None,
        }
        return cls(**{**preset, **changes})
