"""Running quality of a stage: the paper's measures on the take recorded so far.

So an operator sees a bad stage before it ends, the engine hands the stage's take so far to
``RunningQuality.evaluate`` every few steps (in a worker thread: it is the whole offline
chain). The numbers are exactly what ``scoring.pipeline.score_system`` gives for that take.

Too few steps gives ``None`` rather than a number: fewer than ``min_steps_per_side`` usable
steps on a side is no score at all, and with ``n_components + 1`` steps or fewer the first
``n_components`` components explain all of the variance (PCA efficiency would be 100 % by
construction), so a side needs at least ``n_components + 2`` steps. Both measures depend on
the number of steps, so a running value is a warning sign, not the stage's final score.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

from mocapbench.motion import Take
from mocapbench.scoring.gait import SIDES, StepDetectionError
from mocapbench.scoring.params import ScoringParameters
from mocapbench.scoring.pipeline import ScoringError, score_system

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class QualitySnapshot:
    """Per stance side: usable steps, PCA efficiency (fraction, higher is better) and
    Shannon entropy in bits (lower is better)."""

    steps: dict[str, int]
    pca_efficiency: dict[str, float]
    entropy_bits: dict[str, float]


class RunningQuality:
    """The measures of one system's stage from its take so far."""

    def __init__(self, system: str, params: ScoringParameters | None = None) -> None:
        self.system = system
        self.params = params or ScoringParameters()

    @property
    def min_steps_per_side(self) -> int:
        """Steps a side needs before its PCA efficiency means anything."""
        return max(self.params.min_steps_per_side, self.params.n_components + 2)

    def evaluate(self, take: Take) -> QualitySnapshot | None:
        """The snapshot for ``take``, or ``None`` while a side has too few steps. Pure (no
        state is changed), so it may run in a thread."""
        # a running value has no interval (the snapshot shows none): skip the resampling
        params = replace(self.params, bootstrap_resamples=0)
        needed = self.min_steps_per_side
        if params.min_steps_per_side < needed:
            params = replace(params, min_steps_per_side=needed)
        try:
            score = score_system(self.system, [("stage", take)], params)
        except (ScoringError, StepDetectionError) as exc:
            # one take of one skeleton: the only scoring error left is "too few steps"
            log.debug("running quality of %s: %s", self.system, exc)
            return None
        return QualitySnapshot(
            steps={s: score.sides[s].n_steps for s in SIDES},
            pca_efficiency={s: float(score.sides[s].pca.efficiency) for s in SIDES},
            entropy_bits={s: float(score.sides[s].entropy.bits) for s in SIDES},
        )
