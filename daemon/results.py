"""Loading takes for scoring, and the JSON document of a score or a comparison."""

from __future__ import annotations

import glob
from collections.abc import Callable, Mapping, Sequence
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


def json_ready(value: Any) -> Any:
    """JSON-ready: numpy scalars to Python, non-finite floats to None (JSON has no NaN)."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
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
    return dict(json_ready(document))


def score_set_document(score: SystemScore) -> dict[str, Any]:
    """What a score set stores beside its rows: the ``--json`` document of its pooled score,
    and each side's resampled values at ``systems.<name>.replicates.<side>.<measure>`` (what a
    comparison needs), so reports and comparisons render from the store alone."""
    document = score_document({score.system: score})
    replicates = {
        side: {measure: list(values) for measure, values in by_measure.items()}
        for side, by_measure in score.side_replicates().items()
    }
    document["systems"][score.system]["replicates"] = json_ready(replicates)
    return document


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


#: the measures whose stored pooled values a report checks against its own scoring
CHECKED_MEASURES = ("pca_efficiency", "entropy_bits", "sparc", "ldlj")


def stored_agreement(score_set: Mapping[str, Any] | None, score: SystemScore) -> str:
    """One sentence: whether ``score`` (the recording scored again, as reports and comparisons
    do) reproduces the pooled rows of the stored ``score_set``, and where it does not."""
    if score_set is None:
        return "no stored score set to check against"
    measures = score.side_measures()
    differ = []
    for row in score_set.get("scores") or []:
        measure, side = row.get("measure"), row.get("side")
        if row.get("stage_id") is not None or measure not in CHECKED_MEASURES:
            continue
        stored, now = row.get("value"), measures.get(str(side), {}).get(str(measure))
        if stored is None or now is None or not np.isfinite(now):
            continue
        if not np.isclose(stored, now, rtol=1e-9, atol=1e-12):
            differ.append(f"{measure} {side}: stored {stored:.6g}, now {now:.6g}")
    what = f"stored score set {score_set.get('id')} ({score_set.get('origin')})"
    if differ:
        return f"differs from {what}: " + "; ".join(differ)
    return f"reproduces {what}"
