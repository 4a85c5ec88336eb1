"""Scoring a session again from its recording (``rescore``), and rebuilding one after a crash
(``salvage``). Both read the frames file only; both add rows and never overwrite any."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from mocapbench.adapters.capture.framefile import FrameFileContent, read_frame_file
from mocapbench.motion import MocapbenchError
from mocapbench.scoring.gait import cut_steps
from mocapbench.scoring.params import ScoringParameters
from mocapbench.scoring.pipeline import SystemScore

from .recording import FRAMES_FILE, file_sha256
from .runner import system_info
from .score_overrides import parameters_from_dict
from .session_scores import (
    RecordedStage,
    recorded_stages,
    score_recorded,
    store_session_scores,
    usable_stages,
)
from .settings import SystemSettings
from .storage import Database, StepRow
from .timing import TIMING_KEY, recording_timing

logger = logging.getLogger(__name__)

SALVAGED = "salvaged"


def _frames_recording(detail: dict[str, Any]) -> dict[str, Any]:
    for recording in detail.get("recordings", []):
        if recording.get("format") == "mcf":
            return dict(recording)
    raise MocapbenchError(f"session {detail.get('id')}: no frames recording in the database")


def _stage_ids(detail: dict[str, Any]) -> dict[tuple[int, int], int]:
    return {
        (int(s["index"]), int(s.get("attempt", 1))): int(s["id"]) for s in detail.get("stages", [])
    }


def score_session(
    db: Database, session_id: int, params: ScoringParameters
) -> tuple[dict[str, Any], list[RecordedStage], SystemScore, dict[int, SystemScore | str]]:
    """The session's recorded stages scored from its frames file (nothing stored)."""
    detail = db.session_detail(session_id)
    path = Path(_frames_recording(detail)["path"])
    content = read_frame_file(path)
    stages = usable_stages(recorded_stages(content), include_cut=detail.get("state") != "done")
    system = str(content.meta.get("system") or detail.get("system") or "system")
    pooled, per_stage = score_recorded(system, stages, params)
    return detail, stages, pooled, per_stage


def rescore_session(
    db: Database, session_id: int, params: ScoringParameters
) -> tuple[int, SystemScore]:
    """Scores from the session's frames file with ``params``; a new score set (origin rescore)."""
    detail, stages, pooled, per_stage = score_session(db, session_id, params)
    scored = (pooled, per_stage)
    return store_session_scores(
        db, session_id, scored, stages, _stage_ids(detail), "rescore"
    ), pooled


def latest_parameters(detail: dict[str, Any]) -> ScoringParameters:
    """The parameters of the session's newest score set (defaults when never scored)."""
    sets = detail.get("score_sets") or []
    if not sets or not sets[-1].get("parameters"):
        return ScoringParameters()
    return parameters_from_dict(sets[-1]["parameters"])


@dataclass(frozen=True)
class SalvageResult:
    session_id: int
    stages: int
    frames: int
    truncated: bool
    #: None when the stages could not be scored (``not_scored`` says why)
    score_set: int | None
    score: SystemScore | None
    not_scored: str | None = None


def _frames_file(path: Path) -> Path:
    path = Path(path)
    if path.is_dir():
        path = path / FRAMES_FILE
    if not path.is_file():
        raise MocapbenchError(f"{path}: no frames file to salvage")
    return path


def _session_for(db: Database, content: FrameFileContent, path: Path) -> tuple[int, dict[str, Any]]:
    """The session the file belongs to; re-created from the file's header when the database
    does not know it (e.g. the crash happened on another station's database)."""
    meta = content.meta
    session_id = meta.get("session_id")
    if session_id is not None:
        try:
            return int(session_id), db.session_detail(int(session_id))
        except MocapbenchError:
            logger.info("session %s is not in this database: re-creating it", session_id)
    system = SystemSettings(**meta.get("system_info", {"name": meta.get("system", "system")}))
    new_id = db.create_session(
        station_id=db.ensure_station(str(meta.get("station", "unknown station"))),
        system_id=db.ensure_mocap_system(system_info(system)),
        subject_id=db.ensure_subject(str(meta.get("subject", "unknown"))),
        operator=str(meta.get("operator", "")),
        protocol=dict(meta.get("protocol", {})),
        config={"salvaged_from": str(path)},
        software_version=str(meta.get("software_version", "")),
    )
    db.add_recording(new_id, path=str(path), format="mcf")
    return new_id, db.session_detail(new_id)


def _add_missing_stages(
    db: Database, session_id: int, stages: list[RecordedStage], ids: dict[tuple[int, int], int]
) -> None:
    for stage in stages:
        if (stage.index, stage.attempt) not in ids:
            ids[(stage.index, stage.attempt)] = db.add_stage(
                session_id, stage.index, stage.name, stage.speed_kmh, 0, stage.attempt
            )


def _store_offline_steps(
    db: Database,
    session_id: int,
    stages: list[RecordedStage],
    ids: dict[tuple[int, int], int],
    params: ScoringParameters,
) -> None:
    """The steps the offline detector finds: the live ones died with the process."""
    for stage in stages:
        take = stage.take
        cut = cut_steps(take, params)
        frames = take.frame
        rows = [
            StepRow(
                s.side,
                int(frames[s.start]),
                int(frames[s.stop]),
                s.start_time,
                s.stop_time,
                stage.speed_kmh,
            )
            for s in cut.steps
        ] + [
            StepRow(
                r.side,
                int(frames[r.start]),
                int(frames[r.stop]),
                float(take.time[r.start]),
                float(take.time[r.stop]),
                stage.speed_kmh,
                rejected=r.reason,
            )
            for r in cut.rejected
        ]
        stage_id = ids[(stage.index, stage.attempt)]
        db.add_steps(session_id, stage_id, rows)
        db.update_stage(
            stage_id,
            steps_recorded=len(cut.steps),
            state="completed" if stage.completed else "cut",
            first_frame=int(frames[0]),
            last_frame=int(frames[-1]),
        )


def salvage_recording(
    db: Database, path: Path, params: ScoringParameters | None = None
) -> SalvageResult:
    """A crashed session's frames file -> stages, steps, scores (origin salvage), journal."""
    params = params or ScoringParameters()
    file = _frames_file(path)
    content = read_frame_file(file)
    session_id, detail = _session_for(db, content, file)
    stages = usable_stages(recorded_stages(content), include_cut=True)
    if not stages:
        raise MocapbenchError(f"{file}: no recorded stage in it (the crash came before recording)")
    ids = _stage_ids(detail)
    _add_missing_stages(db, session_id, stages, ids)
    _store_offline_steps(db, session_id, stages, ids, params)
    system = str(content.meta.get("system") or detail.get("system") or "system")
    pooled: SystemScore | None = None
    set_id: int | None = None
    not_scored: str | None = None
    try:
        pooled, per_stage = score_recorded(system, stages, params)
    except MocapbenchError as exc:  # too few steps: the session is restored all the same
        not_scored = str(exc)
        logger.warning("session %d: not scored: %s", session_id, not_scored)
    else:
        set_id = store_session_scores(db, session_id, (pooled, per_stage), stages, ids, "salvage")
    recording = _frames_recording(db.session_detail(session_id))
    db.finish_recording(
        int(recording["id"]),
        sha256=file_sha256(file),
        bytes=file.stat().st_size,
        frames=len(content.frames),
        health={
            "salvaged": True,
            "truncated": content.truncated,
            TIMING_KEY: recording_timing(content),
        },
    )
    previous = str(detail.get("state", "unknown"))
    db.add_journal(
        session_id,
        at=datetime.now(UTC),
        source=previous,
        target=SALVAGED,
        reason=f"rebuilt from {file.name} after a crash"
        + (" (torn last record ignored)" if content.truncated else "")
        + (f"; not scored: {not_scored}" if not_scored else ""),
        stage=None,
    )
    db.set_session_state(session_id, SALVAGED, ended=True)
    return SalvageResult(
        session_id, len(stages), len(content.frames), content.truncated, set_id, pooled, not_scored
    )


#: states a session only leaves through its own station process (idle ones may still start)
_ENDED = {"idle", "done", "aborted", SALVAGED}


def close_orphaned_sessions(db: Database, station: str) -> list[int]:
    """Sessions of ``station`` left running by a station process that died (``kill -9``, a
    crash, power): each gets the abort it never wrote, in words for the operator, naming the
    frames file that ``salvage`` scores. Called when the station starts, before any session."""
    closed = []
    for summary in db.list_sessions():
        if summary["station"] != station or summary["state"] in _ENDED:
            continue
        session_id = int(summary["id"])
        detail = db.session_detail(session_id)
        journal = detail["journal"]
        last_seen = journal[-1]["at"] if journal else summary["started_at"]
        frames = [r["path"] for r in detail["recordings"] if r["format"] == "mcf"]
        db.abort_session(
            session_id,
            source=str(summary["state"]),
            reason=_orphan_reason(str(summary["state"]), last_seen, frames),
            stage=journal[-1]["stage"] if journal else None,
        )
        logger.warning(
            "session %d was left %s by a station that ended", session_id, summary["state"]
        )
        closed.append(session_id)
    return closed


def _orphan_reason(state: str, last_seen: datetime | None, frames: list[str]) -> str:
    when = f" after {last_seen:%Y-%m-%d %H:%M:%S} UTC" if last_seen is not None else ""
    kept = (
        f"the frames recorded until then are kept in {frames[0]}: "
        f"`mocapbench salvage {frames[0]}` scores them"
        if frames
        else "nothing had been recorded yet"
    )
    return (
        f"the station process ended while this session was {state} (killed or crashed{when}); "
        "the belt was left to the drive's own comm-loss watchdog, which stops it: check it "
        f"stands still; {kept}"
    )
