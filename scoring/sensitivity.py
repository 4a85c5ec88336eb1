"""How much a comparison depends on the named choices (``compare --sensitivity``).

Every choice of docs/scoring.md's table that has alternatives is changed one at a time, every
system is scored again (without intervals: only the ranking is compared), and each measure's
rank order is set beside the one of the chosen parameters. A ranking that flips with a choice
the paper's text does not decide is a ranking a lab cannot defend without naming that choice.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

from mocapbench.motion import Take

from .params import ScoringParameters
from .pipeline import ScoringError, compare_systems, score_system

#: the choices with alternatives, and the values tried (``method`` applies the whole preset)
CHOICES: dict[str, tuple[Any, ...]] = {
    "method": ("ours", "paper"),
    "entropy_reading": ("pooled-joint-mm", "per-dimension", "fixed-width-mm", "paper-concatenated"),
    "canonical_frames": (100, None),
    "features": ("rotations", "positions"),
    "event_method": ("zeni", "oconnor"),
}


def variant(params: ScoringParameters, choice: str, value: Any) -> ScoringParameters:
    """``params`` with one choice changed (``method=paper``: the paper's preset over them)."""
    if choice == "method" and value == "paper":
        kept = {f: getattr(params, f) for f in ("joints", "event_method", "lowpass_hz")}
        return ScoringParameters.paper(bootstrap_resamples=0, **kept)
    if choice == "method":
        return dataclasses.replace(ScoringParameters(), joints=params.joints, bootstrap_resamples=0)
    return dataclasses.replace(params, bootstrap_resamples=0, **{choice: value})


def ranking_sensitivity(
    takes: Mapping[str, Sequence[tuple[str, Take]]],
    params: ScoringParameters,
    chosen_ranking: Mapping[str, list[str]],
) -> dict[str, dict[str, dict[str, Any]]]:
    """``out[choice][value]``: the ranking per measure with that one choice changed, which
    measures keep the chosen parameters' order (``same``), or the error that value meets."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for choice, values in CHOICES.items():
        current = params.method if choice == "method" else getattr(params, choice)
        for value in values:
            if value == current:
                continue
            changed = variant(params, choice, value)
            try:
                systems = {n: score_system(n, list(t), changed) for n, t in takes.items()}
            except ScoringError as exc:
                out.setdefault(choice, {})[str(value)] = {"error": str(exc)}
                continue
            order = compare_systems(systems).ranking
            out.setdefault(choice, {})[str(value)] = {
                "ranking": order,
                "same": {m: order.get(m) == r for m, r in chosen_ranking.items()},
            }
    return out
