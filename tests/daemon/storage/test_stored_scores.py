"""Reports and comparisons read the stored score sets (issue 16): on a real SQLite file and a
real PostgreSQL database, from recordings the real frames-file writer wrote."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from recorded_session import run_cli, walked_recording
from sqlalchemy import inspect, text

from mocapbench.daemon.report import render_report
from mocapbench.daemon.results import score_document
from mocapbench.daemon.salvage import rescore_session, salvage_recording, score_session
from mocapbench.daemon.storage import Database, rows_from_score
from mocapbench.daemon.stored_scores import PREDATES_DOCUMENTS, report_document
from mocapbench.motion import MocapbenchError
from mocapbench.scoring.params import ScoringParameters
from mocapbench.scoring.pipeline import compare_systems

#: what a report document adds to a score document: where its numbers come from
# what a stored report adds beside the scores (timing: Table 1 of the recording row, issue 18)
PROVENANCE = ("score_sources", "score_sets", "live_vs_post_processed", "timing")


def _salvaged(db: Database, folder: Path, system: str, profile: str) -> int:
    salvaged = salvage_recording(db, walked_recording(folder, system, profile))
    assert salvaged.score_set is not None, salvaged.not_scored
    return salvaged.session_id


def _without_provenance(document: dict) -> dict:
    return {k: v for k, v in document.items() if k not in PROVENANCE}


def test_a_report_from_the_store_equals_one_from_a_fresh_score(
    db: Database, tmp_path: Path
) -> None:
    session = _salvaged(db, tmp_path / "one", "ART", "art")
    stored = report_document(db, [session])
    (score_set,) = db.session_detail(session)["score_sets"]
    assert stored["score_sources"] == {
        "ART": f"read from stored score set {score_set['id']} (salvage)"
    }
    # a 1-stage, ~20-step session: a few tens of KB (a 200-step one: docs/storage.md)
    assert 1_000 < score_set["document_bytes"] < 300_000

    _, _, pooled, _ = score_session(db, session, ScoringParameters())
    fresh = {**score_document({"ART": pooled}), "origin": "live"}
    assert _without_provenance(stored) == json.loads(json.dumps(fresh))
    assert render_report(_without_provenance(stored)) == render_report(fresh)


def test_report_and_compare_work_from_the_store_once_the_recordings_are_gone(
    db: Database, db_url: str, tmp_path: Path
) -> None:
    art = _salvaged(db, tmp_path / "art", "ART", "art")
    captury = _salvaged(db, tmp_path / "captury", "Captury", "captury")
    before = report_document(db, [art, captury])

    # the comparison from stored measures and resamples is the one of the systems scored now
    fresh = compare_systems(
        {
            name: score_session(db, sid, ScoringParameters())[2]
            for name, sid in (("ART", art), ("Captury", captury))
        }
    )
    expected = score_document({"ART": score_session(db, art, ScoringParameters())[2]}, fresh)
    for key in ("ranking", "selectivity", "selectivity_paper", "superiority"):
        assert before[key] == json.loads(json.dumps(expected[key])), key

    shutil.move(tmp_path / "art", tmp_path / "moved-away")
    shutil.rmtree(tmp_path / "captury")
    after = report_document(db, [art, captury])
    assert after == before
    page = render_report(after)
    assert "Selectivity (the paper's)" in page and "Captury" in page

    made = run_cli(
        "report",
        str(art),
        "--compare",
        str(captury),
        "-o",
        str(tmp_path / "r.html"),
        "--url",
        db_url,
    )
    assert made.returncode == 0, made.stderr
    assert "read from stored score set" in made.stdout
    assert (tmp_path / "r.html").read_text(encoding="utf-8") == page
    # verifying needs the recording: a clear error, no traceback
    checked = run_cli(
        "report", str(art), "--verify", "-o", str(tmp_path / "v.html"), "--url", db_url
    )
    assert checked.returncode != 0
    assert "Traceback" not in checked.stderr and "frames" in checked.stderr.lower()


def test_a_legacy_set_without_a_document_is_scored_again_and_says_so(
    db: Database, tmp_path: Path
) -> None:
    session = _salvaged(db, tmp_path / "one", "ART", "art")
    _, _, pooled, _ = score_session(db, session, ScoringParameters())
    legacy = db.add_scores(session, rows_from_score(pooled), origin="rescore")  # rows only
    assert db.score_document(legacy) is None
    document = report_document(db, [session])
    assert document["score_sets"] == {"ART": legacy}
    assert document["score_sources"] == {"ART": PREDATES_DOCUMENTS}
    assert PREDATES_DOCUMENTS in render_report(document)
    measures = document["systems"]["ART"]["measures"]["left"]
    assert np.isclose(measures["pca_efficiency"], pooled.sides["left"].pca.efficiency)


def test_a_score_set_is_picked_by_id_and_a_foreign_id_is_refused(
    db: Database, tmp_path: Path
) -> None:
    one = _salvaged(db, tmp_path / "one", "ART", "art")
    other = _salvaged(db, tmp_path / "two", "Captury", "captury")
    first = db.session_detail(one)["score_sets"][0]["id"]

    newest, _ = rescore_session(db, one, ScoringParameters(n_components=5))
    assert report_document(db, [one])["score_sets"] == {"ART": newest}
    assert report_document(db, [one])["parameters"]["n_components"] == 5
    picked = report_document(db, [one], score_sets=[first])
    assert picked["score_sets"] == {"ART": first}
    assert picked["parameters"]["n_components"] == ScoringParameters().n_components
    foreign = db.session_detail(other)["score_sets"][0]["id"]
    with pytest.raises(MocapbenchError, match="belong to none of sessions"):
        report_document(db, [one], score_sets=[foreign])
    with pytest.raises(MocapbenchError, match="other parameters"):
        report_document(db, [one, other])  # newest of one: 5 components; of other: 10


def test_the_document_migration_goes_down_and_up_keeping_the_score_sets(
    db: Database, tmp_path: Path
) -> None:

    session = _salvaged(db, tmp_path / "one", "ART", "art")
    (score_set,) = db.session_detail(session)["score_sets"]
    assert db.score_document(score_set["id"]) is not None
    db.downgrade("0003")
    with db.engine.connect() as connection:
        assert "score_document" not in inspect(connection).get_table_names()
        kept = connection.execute(
            text("SELECT count(*) FROM score WHERE score_set_id = :s"), {"s": score_set["id"]}
        ).scalar_one()
        assert kept == len(score_set["scores"])
    db.upgrade()
    (again,) = db.session_detail(session)["score_sets"]
    assert again["scores"] == score_set["scores"] and again["document_bytes"] is None
    assert report_document(db, [session])["score_sources"] == {"ART": PREDATES_DOCUMENTS}
