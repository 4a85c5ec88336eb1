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
        document["selectivity_paper"] = comparison.selectivity_paper
        document["superiority"] = comparison.superiority
    return dict(_clean(document))


#: score-set origins that come from the live stream (its recording), newest wins
LIVE_ORIGINS = ("live", "rescore", "salvage")
POST_PROCESSED = "post-processed"
COMPARED_MEASURES = ("pca_efficiency", "entropy_bits", "sparc", "ldlj", "steps")


def _values(score_set: dict[str, Any]) -> dict[tuple[int, str, str | None, str], float | None]:
    out: dict[tuple[int, str, str | None, str], float | None] = {}
    for score in score_set["scores"]:
        index = -1 if score["stage_index"] is None else int(score["stage_index"])
        out[(index, score["stage"] or "session", score["side"], score["measure"])] = score["value"]
    return out


def live_and_post_processed(
    score_sets: Sequence[dict[str, Any]],
) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    """The newest score set of the live stream and the newest post-processed one."""
    live = [s for s in score_sets if s["origin"] in LIVE_ORIGINS]
    post = [s for s in score_sets if s["origin"] == POST_PROCESSED]
    newest = max(live, key=lambda s: s["id"]) if live else None
    return newest, (max(post, key=lambda s: s["id"]) if post else None)


def side_by_side(score_sets: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Live and post-processed measures of one session, per stage (and the whole session) and
    side, with the difference post-processed minus live; [] unless both were scored."""
    live, post = live_and_post_processed(score_sets)
    if live is None or post is None:
        return []
    a, b = _values(live), _values(post)
    rows = []
    order = {"left": 0, "right": 1, "mean": 2}
    for key in sorted(
        set(a) & set(b), key=lambda k: (k[0], order.get(str(k[2]), 3), str(k[2]), k[3])
    ):
        index, stage, side, measure = key
        if measure not in COMPARED_MEASURES:
            continue
        x, y = a[key], b[key]
        rows.append(
            {
                "stage_index": None if index < 0 else index,
                "stage": stage,
                "side": side,
                "measure": measure,
                "live": x,
                "post_processed": y,
                "difference": None if x is None or y is None else y - x,
                "live_set": live["id"],
                "post_processed_set": post["id"],
            }
        )
    return rows
