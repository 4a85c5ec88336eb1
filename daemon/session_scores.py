"""From a session's frames file to scores: the recorded stages as Takes, and score rows.

The live session, ``rescore`` and ``salvage`` all go through here, so a score in the database
always comes from the recording on disk by one code path. A stage's scored steps are the ones
the session engine counted (warm-ups excluded), with the belt speed measured during each,
written by the runner as a ``stage_steps`` mark; only a stage without one (cut by a crash, or
recorded by an older version) has its steps found again by the offline detector.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from mocapbench.adapters.capture.framefile import FrameFileContent
from mocapbench.motion import MocapbenchError, Take
from mocapbench.scoring.gait import SCORED_STEPS, GivenStep
from mocapbench.scoring.params import ScoringParameters
from mocapbench.scoring.pipeline import SystemScore, score_system

from .results import score_set_document
from .storage import Database, ScoreRow, rows_from_score

logger = logging.getLogger(__name__)

STAGE_START = "stage_start"
STAGE_END = "stage_end"
STAGE_STEPS = "stage_steps"
#: where a lost mocap stream came back (or the session ended without it): engine's _gap_mark
STREAM_GAP = "stream_gap"


@dataclass(frozen=True)
class RecordedStage:
    """One recorded attempt of one stage, as found between its marks in the frames file."""

    index: int
    name: str
    speed_kmh: float
    attempt: int
    completed: bool  # False: interrupted (pause, abort) or cut by a crash
    take: Take
    #: how many steps the engine counted in it (None: no ``stage_steps`` mark, found offline)
    counted_steps: int | None = None


def recorded_stages(content: FrameFileContent) -> list[RecordedStage]:
    """Every stage attempt in the file, in order (an unclosed last one counts as cut)."""
    found: list[RecordedStage] = []
    open_mark: Any = None
    steps: list[dict[str, Any]] | None = None
    for mark in content.marks:
        if mark.label == STAGE_START:
            open_mark, steps = mark, None
        elif mark.label == STAGE_STEPS and open_mark is not None:
            steps = list(mark.info.get("steps") or [])
        elif mark.label == STAGE_END and open_mark is not None:
            completed = bool(mark.info.get("completed"))
            found += _stage(content, open_mark, mark.frame_index, completed, steps)
            open_mark = None
    if open_mark is not None:
        found += _stage(content, open_mark, len(content.frames), False, None)
    return found


def _stage(
    content: FrameFileContent,
    start: Any,
    stop: int,
    completed: bool,
    steps: list[dict[str, Any]] | None,
) -> list[RecordedStage]:
    if stop - start.frame_index < 2:
        return []
    info = start.info
    take = content.to_take(start=start.frame_index, stop=stop)
    speed = float(info.get("speed_kmh", 0.0))
    extra = {**take.meta.extra, "belt_speed_kmh": np.full(take.n_frames, speed)}
    if steps is not None:
        extra[SCORED_STEPS] = scored_steps_of_take(take, steps)
    take = replace(take, meta=replace(take.meta, extra=extra))
    return [
        RecordedStage(
            index=int(info.get("index", 0)),
            name=str(info.get("name", f"stage {info.get('index', 0)}")),
            speed_kmh=speed,
            attempt=int(info.get("attempt", 1)),
            completed=completed,
            take=take,
            counted_steps=None if steps is None else len(steps),
        )
    ]


def scored_steps_of_take(take: Take, steps: Sequence[dict[str, Any]]) -> list[GivenStep]:
    """The engine's counted steps (source frame numbers) as frame indices of ``take``; a step
    whose frames are not all in the take (a gap at its edge) is left out, and said so."""
    numbers = np.asarray(take.frame)
    given: list[GivenStep] = []
    for step in steps:
        first, last = int(step["start_frame"]), int(step["stop_frame"])
        start, stop = np.searchsorted(numbers, [first, last])
        if stop >= len(numbers) or numbers[start] != first or numbers[stop] != last:
            logger.warning("scored step %d..%d is not in the recording: left out", first, last)
            continue
        belt = step.get("belt_kmh")
        speed = float(belt) if belt is not None and np.isfinite(belt) else None
        given.append(GivenStep(str(step["side"]), int(start), int(stop), speed))
    return given


def usable_stages(stages: Sequence[RecordedStage], *, include_cut: bool) -> list[RecordedStage]:
    """The completed attempt of each stage (an attempt abandoned for a pause or a lost
    stream is never scored beside it); with ``include_cut`` also the last cut attempt of a
    stage that never completed (what a crash leaves)."""
    chosen: dict[int, RecordedStage] = {}
    for stage in stages:
        earlier = chosen.get(stage.index)
        if stage.completed or (include_cut and (earlier is None or not earlier.completed)):
            chosen[stage.index] = stage
    return [chosen[i] for i in sorted(chosen)]


def score_recorded(
    system: str, stages: Sequence[RecordedStage], params: ScoringParameters
) -> tuple[SystemScore, dict[int, SystemScore | str]]:
    """The pooled score of all stages, and per stage a score or why it could not be scored."""
    if not stages:
        raise MocapbenchError("the recording holds no recorded stage to score")
    pooled = score_system(system, [(s.name, s.take) for s in stages], params)
    per_stage: dict[int, SystemScore | str] = {}
    for stage in stages:
        try:
            per_stage[stage.index] = score_system(system, [(stage.name, stage.take)], params)
        except MocapbenchError as exc:
            per_stage[stage.index] = str(exc)
    return pooled, per_stage


def session_score_rows(
    pooled: SystemScore,
    per_stage: dict[int, SystemScore | str],
    stages: Sequence[RecordedStage],
    stage_ids: dict[tuple[int, int], int],
) -> list[ScoreRow]:
    """Rows of the pooled score (stage None) and of every stage that could be scored alone."""
    rows = rows_from_score(pooled)
    for stage in stages:
        result = per_stage[stage.index]
        if isinstance(result, SystemScore):
            rows += rows_from_score(result, stage_id=stage_ids.get((stage.index, stage.attempt)))
    return rows


def store_session_scores(
    db: Database,
    session_id: int,
    scored: tuple[SystemScore, dict[int, SystemScore | str]],
    stages: Sequence[RecordedStage],
    stage_ids: dict[tuple[int, int], int],
    origin: str,
) -> int:
    """The one writer of a session's score set: the rows of the pooled and per-stage scores
    and the pooled score's whole document (what reports render from); returns the set id."""
    pooled, per_stage = scored
    rows = session_score_rows(pooled, per_stage, stages, stage_ids)
    return db.add_scores(session_id, rows, origin=origin, document=score_set_document(pooled))


def store_session_scores_once(
    db: Database,
    session_id: int,
    scored: tuple[SystemScore, dict[int, SystemScore | str]],
    stages: Sequence[RecordedStage],
    stage_ids: dict[tuple[int, int], int],
    origin: str,
    params_hash: str,
) -> tuple[int, bool]:
    """``store_session_scores`` for a set with an identity (a sweep's): the same rows and
    document, added unless the session already has the set of ``origin`` and ``params_hash``;
    returns (the set id, whether this call added it)."""
    pooled, per_stage = scored
    rows = session_score_rows(pooled, per_stage, stages, stage_ids)
    return db.add_scores_once(
        session_id,
        rows,
        origin=origin,
        params_hash=params_hash,
        document=score_set_document(pooled),
    )
