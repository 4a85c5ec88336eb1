"""A sweep's score set has an identity (session, origin, parameters hash) that the database
keeps unique; ``add_scores_once`` adds a set only when it is absent, racing writers included.
And the session selection of ``--where`` on both kinds of database."""

from __future__ import annotations

import hashlib
import threading

import pytest
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from mocapbench.daemon.storage import Database, MocapSystemInfo, ScoreRow
from mocapbench.daemon.storage.models import ScoreSet
from mocapbench.daemon.storage.selection import parse_selection

HASH = hashlib.sha256(b"lowpass 8").hexdigest()
ROWS = [ScoreRow("pca_efficiency", "mean", 0.99, None, {"lowpass_hz": 8.0}, "test")]


def _session(db: Database, system: str = "ART", subject: str = "S01", state: str = "done") -> int:
    session = db.create_session(
        station_id=db.ensure_station("lab"),
        system_id=db.ensure_mocap_system(MocapSystemInfo(system, system)),
        subject_id=db.ensure_subject(subject),
        operator="op",
        protocol={"name": "short"},
        config={},
        software_version="test",
    )
    db.set_session_state(session, state)
    return session


def _sets(db: Database, session_id: int) -> int:
    with Session(db.engine) as session:
        return int(
            session.scalar(
                select(func.count()).select_from(ScoreSet).where(ScoreSet.session_id == session_id)
            )
            or 0
        )


def test_a_set_is_added_once_per_identity(db: Database) -> None:
    session = _session(db)
    other = _session(db, subject="S02")
    first, added = db.add_scores_once(session, ROWS, origin="sweep", params_hash=HASH)
    again, added_again = db.add_scores_once(session, ROWS, origin="sweep", params_hash=HASH)
    assert added and not added_again and again == first
    # the same parameters of another session, or another origin, are other sets
    beside, beside_added = db.add_scores_once(other, ROWS, origin="sweep", params_hash=HASH)
    assert beside_added and beside != first
    assert db.add_scores_once(session, ROWS, origin="trial", params_hash=HASH)[1]
    assert db.find_score_set(session, origin="sweep", params_hash=HASH) == first
    assert db.identified_score_sets([session, other], origin="sweep") == {
        (session, HASH): first,
        (other, HASH): beside,
    }
    # sets without identity (live, rescore) stay append-only
    db.add_scores(session, ROWS, origin="rescore")
    db.add_scores(session, ROWS, origin="rescore")
    assert _sets(db, session) == 4
    (stored,) = [s for s in db.session_detail(session)["score_sets"] if s["id"] == first]
    assert stored["params_hash"] == HASH and stored["scores"][0]["value"] == 0.99


def test_the_database_itself_refuses_a_second_set_of_one_identity(db: Database) -> None:
    session = _session(db)
    db.add_scores_once(session, ROWS, origin="sweep", params_hash=HASH)
    with Session(db.engine) as orm, pytest.raises(IntegrityError):
        orm.add(ScoreSet(session_id=session, origin="sweep", params_hash=HASH, parameters={}))
        orm.commit()
    assert _sets(db, session) == 1


def test_writers_racing_for_one_identity_store_one_set(db: Database) -> None:
    session = _session(db)
    writers = 6
    barrier = threading.Barrier(writers)
    results: list[tuple[int, bool]] = []
    errors: list[BaseException] = []

    def write() -> None:
        own = Database.from_url(db.engine.url.render_as_string(hide_password=False))
        try:
            barrier.wait()
            results.append(own.add_scores_once(session, ROWS, origin="sweep", params_hash=HASH))
        except BaseException as exc:
            errors.append(exc)
        finally:
            own.close()

    threads = [threading.Thread(target=write) for _ in range(writers)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    assert not errors, errors
    assert len(results) == writers
    assert len({set_id for set_id, _ in results}) == 1
    assert sum(added for _, added in results) == 1
    assert _sets(db, session) == 1


def test_where_selects_by_fields_with_bound_values(db: Database) -> None:
    art = _session(db, "ART", "S01")
    vicon = _session(db, "Vicon", "S01")
    aborted = _session(db, "ART", "S02", state="aborted")
    db.add_recording(art, path="/data/1/frames.mcf", format="mcf")
    db.add_recording(art, path="/data/1/again.mcf", format="mcf")
    db.add_recording(vicon, path="/data/2/capture.pcapng", format="pcapng")

    def ids(query: str) -> list[int]:
        return [int(s["id"]) for s in db.select_sessions(parse_selection(query))]

    assert ids("system=ART") == [art, aborted]
    assert ids("system=ART and state=done") == [art]
    assert ids(f"id>={vicon}") == [vicon, aborted]
    assert ids(f"id<{vicon}") == [art]
    assert ids("subject!=S01") == [aborted]
    assert ids("station=lab and operator=op") == [art, vicon, aborted]
    assert ids("system='ART; DROP TABLE session'") == []
    assert ids("id>=1") == [art, vicon, aborted]  # the table is still there
    found = {int(s["id"]): s["frames_path"] for s in db.select_sessions(parse_selection("id>=1"))}
    assert found == {art: "/data/1/frames.mcf", vicon: None, aborted: None}
