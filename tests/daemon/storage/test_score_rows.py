"""A real SystemScore (walker take) stored as score rows and read back."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mocapbench.daemon.storage import Database, MocapSystemInfo, rows_from_score
from mocapbench.motion.walker import BeltSchedule, synthesize
from mocapbench.scoring.pipeline import SystemScore, score_system


@pytest.fixture(scope="module")
def system_score() -> SystemScore:
    take = synthesize(BeltSchedule.of((4.0, 24)), rate_hz=100.0, seed=3)
    return score_system("walker", [("4kmh", take)])


def test_a_system_score_round_trips(db: Database, system_score: SystemScore) -> None:
    session_id = db.create_session(
        station_id=db.ensure_station("lab-1"),
        system_id=db.ensure_mocap_system(MocapSystemInfo("walker", "mocapbench")),
        subject_id=db.ensure_subject("SIM-3"),
        operator="op",
        protocol={"name": "short"},
        config={},
        software_version=system_score.software_version,
    )
    stage_id = db.add_stage(session_id, 0, "4kmh", 4.0, 24)
    rows = rows_from_score(system_score, stage_id=stage_id)
    set_id = db.add_scores(session_id, rows)
    (entry,) = db.results(session_id=session_id)
    (stored,) = entry["score_sets"]
    assert stored["id"] == set_id
    # JSON: tuples come back as lists.
    assert stored["parameters"] == json.loads(json.dumps(system_score.parameters.as_dict()))
    values = {(r["side"], r["measure"]): r["value"] for r in stored["scores"]}
    measures = system_score.side_measures()
    for side in ("left", "right", "mean"):
        for measure in ("pca_efficiency", "entropy_bits", "sparc", "ldlj"):
            assert values[(side, measure)] == pytest.approx(measures[side][measure], rel=1e-12)
    for side in ("left", "right"):
        assert values[(side, "steps")] == system_score.sides[side].n_steps
    assert values[(None, "rejected_steps")] == len(system_score.rejected)
    assert {r["stage"] for r in stored["scores"]} == {"4kmh"}
    assert {r["scorer_version"] for r in stored["scores"]} == {system_score.software_version}


def test_the_bootstrap_intervals_are_stored_with_the_score_set(
    db: Database, system_score: SystemScore
) -> None:
    session_id = db.create_session(
        station_id=db.ensure_station("lab-1"),
        system_id=db.ensure_mocap_system(MocapSystemInfo("walker", "mocapbench")),
        subject_id=db.ensure_subject("SIM-4"),
        operator="op",
        protocol={"name": "short"},
        config={},
        software_version=system_score.software_version,
    )
    db.add_scores(session_id, rows_from_score(system_score))
    (entry,) = db.results(session_id=session_id)
    (stored,) = entry["score_sets"]
    assert stored["parameters"]["bootstrap_resamples"] == 100
    assert stored["parameters"]["bootstrap_seed"] == 0
    rows = {(r["side"], r["measure"]): r for r in stored["scores"]}
    intervals = system_score.intervals()
    for side in ("left", "right", "mean"):
        for measure in ("pca_efficiency", "entropy_bits", "sparc", "ldlj"):
            row = rows[(side, measure)]
            low, high = intervals[side][measure]
            if measure == "pca_efficiency":  # 12 steps a side: too few for 10 components
                assert np.isnan(low) and (row["low"], row["high"]) == (None, None)
                continue
            assert (row["low"], row["high"]) == (pytest.approx(low), pytest.approx(high))
            assert row["low"] < row["value"] < row["high"], (side, measure)
    assert rows[("left", "steps")]["low"] is None  # a count has no interval
