"""A sweep on the local executor (a process pool), on SQLite and PostgreSQL: every chosen
session with every parameter set, each pair stored once; a second run does nothing and an
interrupted one, started again, does only what is missing."""

from __future__ import annotations

import os
import signal

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session
from sweep_testing import SWEEP_TOML, Recorded, store_sessions

from mocapbench.adapters.capture.framefile import read_frame_file
from mocapbench.daemon.results import score_set_document
from mocapbench.daemon.session_scores import recorded_stages, score_recorded, usable_stages
from mocapbench.daemon.storage import Database, MocapSystemInfo
from mocapbench.daemon.storage.models import ScoreSet
from mocapbench.daemon.storage.selection import parse_selection
from mocapbench.daemon.sweep import ORIGIN, TaskOutcome, execute, parse_sweep, plan_sweep

SWEEP = parse_sweep(SWEEP_TOML)


def _migrated(url: str) -> Database:
    db = Database.from_url(url)
    db.upgrade()
    return db


def _sweep_sets(db: Database) -> list[tuple[int, str | None]]:
    with Session(db.engine) as session:
        return [
            (int(sid), digest)
            for sid, digest in session.execute(
                select(ScoreSet.session_id, ScoreSet.params_hash).where(ScoreSet.origin == ORIGIN)
            )
        ]


def test_every_pair_is_stored_once_and_a_second_run_does_nothing(
    db_url: str, recordings: list[Recorded]
) -> None:
    db = _migrated(db_url)
    ids = store_sessions(db, recordings[:6])
    # one more session of the same system, without a frames recording: skipped, said so
    bare = db.create_session(
        station_id=db.ensure_station("sweep-station"),
        system_id=db.ensure_mocap_system(MocapSystemInfo("ART", "ART")),
        subject_id=db.ensure_subject("S09"),
        operator="test",
        protocol={},
        config={},
        software_version="test",
    )
    plan = plan_sweep(db, db_url, parse_selection("id>=1"), SWEEP)
    assert plan.without_frames == [bare] and plan.stored == 0 and len(plan.tasks) == 12
    run = execute(plan, "local", workers=2)
    assert [o.error for o in run.outcomes if o.error] == []
    assert run.added == 12
    stored = _sweep_sets(db)
    expected = {(sid, s.params_hash) for sid in ids for s in SWEEP.sets}
    assert sorted(stored) == sorted(expected)  # each pair once
    assert len({o.pid for o in run.outcomes}) <= 2

    again = plan_sweep(db, db_url, parse_selection("id>=1"), SWEEP)
    assert again.tasks == [] and again.stored == 12
    assert execute(again, "local", workers=2).outcomes == []

    # what is stored is what the scorer gives for that session's recording and that set
    for recorded, sid, pset in (
        (recordings[0], ids[0], SWEEP.sets[0]),
        (recordings[3], ids[3], SWEEP.sets[1]),
    ):
        stages = usable_stages(recorded_stages(read_frame_file(recorded.frames)), include_cut=False)
        pooled, _ = score_recorded(recorded.system, stages, pset.params)
        set_id = db.find_score_set(sid, origin=ORIGIN, params_hash=pset.params_hash)
        assert set_id is not None
        assert db.score_document(set_id) == _json(score_set_document(pooled))
    db.close()


def _json(document: object) -> object:
    import json

    return json.loads(json.dumps(document))


def test_an_interrupted_sweep_started_again_does_only_what_is_missing(
    db_url: str, recordings: list[Recorded]
) -> None:
    db = _migrated(db_url)
    ids = store_sessions(db, recordings[:6])
    seen: list[TaskOutcome] = []

    def interrupt_after_four(outcome: TaskOutcome) -> None:
        seen.append(outcome)
        if len(seen) == 4:
            raise KeyboardInterrupt  # as Ctrl-C in the driver

    plan = plan_sweep(db, db_url, parse_selection(f"id>={ids[0]}"), SWEEP)
    with pytest.raises(KeyboardInterrupt):
        execute(plan, "local", workers=2, on_outcome=interrupt_after_four)
    before = _sweep_sets(db)
    assert 4 <= len(before) < 12  # tasks already running when interrupted may have finished

    resumed = plan_sweep(db, db_url, parse_selection(f"id>={ids[0]}"), SWEEP)
    assert resumed.stored == len(before)
    assert {(t.session_id, t.params_hash) for t in resumed.tasks}.isdisjoint(before)
    run = execute(resumed, "local", workers=2)
    assert len(run.outcomes) == 12 - len(before)  # the tasks run: only the missing ones
    assert run.added == 12 - len(before) and not run.failed
    after = _sweep_sets(db)
    assert len(after) == len(set(after)) == 12
    with Session(db.engine) as session:
        assert session.scalar(select(func.count()).select_from(ScoreSet)) == 12
    db.close()


def test_a_pool_process_killed_mid_sweep_loses_no_result_and_duplicates_none(
    db_url: str, recordings: list[Recorded]
) -> None:
    db = _migrated(db_url)
    ids = store_sessions(db, recordings[:6])
    killed: list[int] = []

    def kill_a_pool_process(outcome: TaskOutcome) -> None:
        if not killed:  # the process that answered first is now busy with another task
            os.kill(outcome.pid, signal.SIGKILL)
            killed.append(outcome.pid)

    plan = plan_sweep(db, db_url, parse_selection(f"id>={ids[0]}"), SWEEP)
    run = execute(plan, "local", workers=2, on_outcome=kill_a_pool_process)
    assert killed
    with pytest.raises(ProcessLookupError):
        os.kill(killed[0], 0)
    assert not run.failed, [o.error for o in run.failed]
    assert len(run.outcomes) == 12  # every task answered once, the lost ones by a new pool
    after = _sweep_sets(db)
    assert sorted(after) == sorted((t.session_id, t.params_hash) for t in plan.tasks)
    db.close()
