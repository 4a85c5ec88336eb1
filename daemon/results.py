"""Loading takes for scoring, and the JSON document of a score or a comparison."""

from __future__ import annotations

import glob
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mocapbench.motion import SOFTWARE_VERSION, MocapbenchError, Take
from mocapbench.motion.bvh import Units, UpAxis, read_bvh
from mocapbench.scoring.pipeline import Comparison, SystemScore


class InputError(MocapbenchError):
    """Files that cannot be found or read for scoring."""


def expand_inputs(patterns: Sequence[str]) -> list[Path]:
    """Files named directly or by glob (``**`` recurses), in a stable order, each once."""
    out: list[Path] = []
    for pattern in patterns:
        matches = sorted(glob.glob(pattern, recursive=True))
        if not matches:
            raise InputError(f"no file matches {pattern!r}")
        for match in matches:
            path = Path(match)
            if path.is_file() and path not in out:
                out.append(path)
    if not out:
        raise InputError(f"no files in {', '.join(patterns)}")
    return out


def load_takes(
    paths: Sequence[Path],
    system: str,
    units: Units = "auto",
    up: UpAxis = "auto",
    progress: Callable[[Path], None] | None = None,
) -> list[tuple[str, Take]]:
    takes = []
    for path in paths:
        if path.suffix.lower() != ".bvh":
            raise InputError(f"{path}: only BVH files can be scored offline (got {path.suffix!r})")
        takes.append((str(path), read_bvh(path, units=units, up=up, system=system)))
        if progress:
            progress(path)
    return takes


def _clean(value: Any) -> Any:
    """JSON-ready: numpy scalars to Python, non-finite floats to None (JSON has no NaN)."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def score_document(
    systems: dict[str, SystemScore], comparison: Comparison | None = None
) -> dict[str, Any]:
    """The ``--json`` document: software, parameters, inputs, per-system steps and measures,
    and for a comparison the ranking and selectivity."""
    first = next(iter(systems.values()))
    inputs = [
        {
            "path": t.label,
            "system": name,
            "frames": t.frames,
            "rate_hz": t.rate_hz,
            "joints": t.joints,
            "steps": t.steps,
            "rejected": t.rejected,
            "gait_joints": t.gait_joints,
        }
        for name, score in systems.items()
        for t in score.takes
    ]
    document: dict[str, Any] = {
        "software": {"name": "mocapbench", "version": SOFTWARE_VERSION},
        "parameters": first.parameters.as_dict(),
        "inputs": inputs,
        "systems": {name: score.to_dict() for name, score in systems.items()},
    }
    if comparison is not None:
        document["ranking"] = comparison.ranking
        document["selectivity"] = comparison.selectivity
    return dict(_clean(document))
