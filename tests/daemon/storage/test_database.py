"""The Database API as a session uses it, on SQLite and PostgreSQL."""

from __future__ import annotations

import math
import time
from datetime import UTC, datetime, timedelta, timezone

import pytest

from mocapbench.daemon.storage import (
    Database,
    MocapSystemInfo,
    ScoreRow,
    StepRow,
    StorageError,
)

VICON = MocapSystemInfo(
    name="vicon-lab",
    vendor="Vicon",
    model="Vantage V5",
    cameras=12,
    frame_rate_hz=100.0,
    post_processing="Nexus 2.5",
)
OPTITRACK = MocapSystemInfo(name="optitrack", vendor="NaturalPoint", cameras=8)
PROTOCOL = {
    "name": "paper",
    "description": "Manns et al. 2016: 100 steps at 4 km/h, then 100 at 6 km/h",
    "stages": [
        {"name": "4kmh", "speed_kmh": 4.0, "steps": 100, "settle": {"tolerance_kmh": 0.15}},
        {"name": "6kmh", "speed_kmh": 6.0, "steps": 100, "settle": {"tolerance_kmh": 0.15}},
    ],
    "ramp": {"accel_mps2": 0.2},
    "note": "Unicode survives: Übergang, 速度",
}
CONFIG = {"source": {"kind": "vicon", "host": "127.0.0.1", "port": 801}, "time_scale": 1.0}
PARAMS = {"event_method": "zeni", "entropy_reading": "pooled-joint-mm"}


def new_session(db: Database, system: MocapSystemInfo = VICON, subject: str = "S01") -> int:
    return db.create_session(
        station_id=db.ensure_station("lab-1", hostname="bench-pc"),
        system_id=db.ensure_mocap_system(system),
        subject_id=db.ensure_subject(subject),
        operator="op-anna",
        protocol=PROTOCOL,
        config=CONFIG,
        software_version="0.1.0",
    )


def scores(value: float, stage_id: int | None = None, version: str = "0.1.0") -> list[ScoreRow]:
    return [
        ScoreRow("pca_efficiency", side, value + i, stage_id, PARAMS, version)
        for i, side in enumerate(("left", "right", "mean"))
    ] + [ScoreRow("entropy_bits", "mean", 2 * value, stage_id, PARAMS, version)]


def test_reference_rows_are_created_once(db: Database) -> None:
    assert db.ensure_station("lab-1") == db.ensure_station("lab-1", hostname="pc-2")
    assert db.ensure_station("lab-2") != db.ensure_station("lab-1")
    system_id = db.ensure_mocap_system(VICON)
    # Table 2 fields refined later: same system, updated description.
    refined = MocapSystemInfo(**{**VICON.__dict__, "cameras": 16})
    assert db.ensure_mocap_system(refined) == system_id
    assert db.ensure_subject("S01") == db.ensure_subject("S01")
    session_id = new_session(db)
    detail = db.session_detail(session_id)
    assert detail["station_hostname"] == "bench-pc"
    assert detail["system_info"] == {
        "name": "vicon-lab",
        "vendor": "Vicon",
        "model": "Vantage V5",
        "cameras": 12,  # new_session ensured VICON again
        "frame_rate_hz": 100.0,
        "post_processing": "Nexus 2.5",
    }
    assert db.status()["counts"]["station"] == 2


@pytest.mark.parametrize("code", ["Jane Doe", "", "x" * 65, "süß", "../etc"])
def test_subjects_are_pseudonymous_codes(db: Database, code: str) -> None:
    with pytest.raises(StorageError, match="pseudonymous"):
        db.ensure_subject(code)


def test_a_session_exists_before_acquisition(db: Database) -> None:
    before = datetime.now(UTC)
    session_id = new_session(db)
    detail = db.session_detail(session_id)
    assert detail["state"] == "idle"
    assert detail["started_at"] is None and detail["ended_at"] is None
    assert detail["created_at"].tzinfo is not None
    assert detail["created_at"].utcoffset() == timedelta(0)
    assert before - timedelta(seconds=5) <= detail["created_at"] <= datetime.now(UTC)
    assert detail["protocol"] == PROTOCOL  # the snapshot, JSON round trip exact
    assert detail["protocol_name"] == "paper"
    assert detail["config"] == CONFIG
    assert (detail["system"], detail["subject"], detail["operator"]) == (
        "vicon-lab",
        "S01",
        "op-anna",
    )
    assert detail["stages"] == detail["recordings"] == detail["steps"] == []
    assert detail["score_sets"] == [] and detail["journal"] == []


def test_create_session_refuses_unknown_references(db: Database) -> None:
    with pytest.raises(StorageError, match="no station with id 999"):
        db.create_session(
            station_id=999,
            system_id=db.ensure_mocap_system(VICON),
            subject_id=db.ensure_subject("S01"),
            operator="op",
            protocol=PROTOCOL,
            config={},
            software_version="0.1.0",
        )


def test_states_stamp_started_and_ended(db: Database) -> None:
    session_id = new_session(db)
    db.set_session_state(session_id, "checking")
    started = db.session_detail(session_id)["started_at"]
    assert started is not None
    for state in ("ready", "ramping", "settling", "recording", "ramp_down", "scoring"):
        db.set_session_state(session_id, state)
        assert db.session_detail(session_id)["started_at"] == started  # stamped once
    assert db.session_detail(session_id)["ended_at"] is None
    db.set_session_state(session_id, "done", ended=True)
    detail = db.session_detail(session_id)
    assert detail["state"] == "done"
    assert detail["ended_at"] >= started
    with pytest.raises(StorageError, match="no session 12345"):
        db.set_session_state(12345, "done")


def test_an_abort_writes_the_state_and_its_journal_line_together(db: Database) -> None:
    session_id = new_session(db)
    db.set_session_state(session_id, "recording")
    at = datetime(2026, 12, 21, 9, 30, tzinfo=UTC)
    db.abort_session(session_id, source="recording", reason="belt drive lost", at=at, stage=1)
    detail = db.session_detail(session_id)
    assert detail["state"] == "aborted" and detail["ended_at"] is not None
    last = detail["journal"][-1]
    assert (last["source"], last["target"], last["reason"], last["stage"]) == (
        "recording",
        "aborted",
        "belt drive lost",
        1,
    )
    assert last["at"] == at
    # a session that never started is stamped started and ended by its abort
    idle = new_session(db, subject="S02")
    db.abort_session(idle, source="idle", reason="recording volume full")
    assert db.session_detail(idle)["started_at"] is not None
    with pytest.raises(StorageError, match="no session 12345"):
        db.abort_session(12345, source="idle", reason="x")
    # nothing of a refused abort is written: no journal line without its state
    with pytest.raises(StorageError, match="timezone"):
        db.abort_session(idle, source="idle", reason="x", at=datetime(2026, 1, 1))
    assert len(db.session_detail(idle)["journal"]) == 1


def test_stages_and_attempts(db: Database) -> None:
    session_id = new_session(db)
    first = db.add_stage(session_id, 0, "4kmh", 4.0, 100)
    paused = db.add_stage(session_id, 1, "6kmh", 6.0, 100)
    t0 = datetime.now(UTC)
    db.update_stage(first, started_at=t0, state="recording")
    db.update_stage(
        first,
        ended_at=t0 + timedelta(seconds=70),
        steps_recorded=100,
        state="done",
        belt_kmh_mean=3.98,
        first_frame=1200,
        last_frame=8200,
    )
    db.update_stage(paused, state="interrupted", steps_recorded=37)
    with pytest.raises(StorageError, match="already has stage 1 attempt 1"):
        db.add_stage(session_id, 1, "6kmh", 6.0, 100)
    retry = db.add_stage(session_id, 1, "6kmh", 6.0, 100, attempt=2)
    with pytest.raises(StorageError, match="unknown field"):
        db.update_stage(retry, speed_kmh=7.0)
    with pytest.raises(StorageError, match="no stage"):
        db.update_stage(987654, state="done")
    stages = db.session_detail(session_id)["stages"]
    assert [(s["index"], s["attempt"], s["state"]) for s in stages] == [
        (0, 1, "done"),
        (1, 1, "interrupted"),
        (1, 2, "pending"),
    ]
    done = stages[0]
    assert done["id"] == first
    assert done["started_at"] == t0  # microseconds and zone survive
    assert done["ended_at"] - done["started_at"] == timedelta(seconds=70)
    assert (done["steps_recorded"], done["first_frame"], done["last_frame"]) == (100, 1200, 8200)
    assert done["belt_kmh_mean"] == pytest.approx(3.98)
    assert stages[1]["steps_recorded"] == 37 and stages[2]["steps_recorded"] == 0


def test_times_in_other_zones_are_stored_as_utc(db: Database) -> None:
    session_id = new_session(db)
    stage_id = db.add_stage(session_id, 0, "4kmh", 4.0, 100)
    local = datetime(2016, 5, 1, 14, 30, 5, 123456, tzinfo=timezone(timedelta(hours=2)))
    db.update_stage(stage_id, started_at=local)
    stored = db.session_detail(session_id)["stages"][0]["started_at"]
    assert stored == local and stored.utcoffset() == timedelta(0) and stored.hour == 12
    with pytest.raises(StorageError, match="naive datetime"):
        db.update_stage(stage_id, ended_at=datetime(2016, 5, 1, 14, 31))


def test_recordings_are_opened_then_finished(db: Database) -> None:
    session_id = new_session(db)
    stage_id = db.add_stage(session_id, 0, "4kmh", 4.0, 100)
    pcap = db.add_recording(session_id, path="sessions/1/vicon.pcapng", format="pcapng")
    mcf = db.add_recording(
        session_id, path="sessions/1/stage0.mcf", format="mcf", stage_id=stage_id
    )
    health = {"rate_hz": 99.8, "dropped": 3, "malformed": 0, "gaps": [[120, 122]]}
    db.finish_recording(pcap, sha256="ab" * 32, bytes=3_500_000_000, frames=21000, health=health)
    recordings = db.session_detail(session_id)["recordings"]
    assert [r["format"] for r in recordings] == ["pcapng", "mcf"]
    done, open_ = recordings
    assert done["id"] == pcap and open_["id"] == mcf
    assert (done["sha256"], done["bytes"], done["frames"]) == ("ab" * 32, 3_500_000_000, 21000)
    assert done["health"] == health and done["finished_at"] is not None
    assert done["stage_id"] is None and open_["stage_id"] == stage_id
    assert open_["sha256"] is None and open_["finished_at"] is None and open_["health"] == {}
    with pytest.raises(StorageError, match="format 'trc'"):
        db.add_recording(session_id, path="x.trc", format="trc")
    with pytest.raises(StorageError, match="origin 'guess'"):
        db.add_recording(session_id, path="x.bvh", format="bvh", origin="guess")
    steps = {"actions": [{"step": 1, "action": "gap fill"}], "software": "Motive 3.1"}
    bvh = db.add_recording(
        session_id,
        path="exports/000001_4kmh.bvh",
        format="bvh",
        stage_id=stage_id,
        origin="post-processed",
        post_processing=steps,
    )
    db.update_stage(stage_id, vendor_take="000001_4kmh")
    detail = db.session_detail(session_id)
    imported = {r["id"]: r for r in detail["recordings"]}[bvh]
    assert imported["origin"] == "post-processed" and imported["post_processing"] == steps
    assert {r["id"]: r for r in detail["recordings"]}[pcap]["origin"] == "live"
    assert detail["stages"][0]["vendor_take"] == "000001_4kmh"
    with pytest.raises(StorageError, match="sha256"):
        db.finish_recording(mcf, sha256="xyz", bytes=1, frames=1, health={})
    other = new_session(db, subject="S02")
    with pytest.raises(StorageError, match="not a stage of session"):
        db.add_recording(other, path="y.mcf", format="mcf", stage_id=stage_id)


def test_steps_keep_order_belt_speed_and_rejections(db: Database) -> None:
    session_id = new_session(db)
    stage_id = db.add_stage(session_id, 0, "4kmh", 4.0, 100)
    rows = [
        StepRow("right", 100 + 60 * i, 160 + 60 * i, 1.0 + 0.6 * i, 1.6 + 0.6 * i, 4.01)
        for i in range(120)
    ]
    rows[7] = StepRow("left", 520, 700, 5.2, 7.0, float("nan"), rejected="duration outlier")
    db.add_steps(session_id, stage_id, rows)
    db.add_steps(session_id, None, [StepRow("left", 5, 50, 0.05, 0.5, None, rejected="warm-up")])
    db.add_steps(session_id, stage_id, [])  # nothing to do
    steps = db.session_detail(session_id)["steps"]
    assert len(steps) == 121
    assert [s["start_frame"] for s in steps[:3]] == [100, 160, 220]
    assert steps[7]["rejected"] == "duration outlier" and steps[7]["belt_kmh"] is None
    assert steps[7]["side"] == "left" and steps[7]["stop_s"] == pytest.approx(7.0)
    assert steps[0]["belt_kmh"] == pytest.approx(4.01) and steps[0]["rejected"] is None
    assert steps[-1]["stage_id"] is None and steps[-1]["rejected"] == "warm-up"
    assert sum(s["rejected"] is None for s in steps) == 119


def test_scores_are_never_overwritten(db: Database) -> None:
    session_id = new_session(db)
    stage_id = db.add_stage(session_id, 0, "4kmh", 4.0, 100)
    live = db.add_scores(session_id, scores(0.5) + scores(0.4, stage_id))
    time.sleep(0.01)
    again = db.add_scores(session_id, scores(0.7), origin="rescore")
    third = db.add_scores(session_id, scores(0.9, version="0.2.0"), origin="rescore")
    assert len({live, again, third}) == 3
    sets = db.session_detail(session_id)["score_sets"]
    assert [s["id"] for s in sets] == [live, again, third]
    assert [s["origin"] for s in sets] == ["live", "rescore", "rescore"]
    assert sets[0]["parameters"] == PARAMS
    assert sets[0]["created_at"] <= sets[1]["created_at"]
    first = {(r["measure"], r["side"], r["stage"]): r["value"] for r in sets[0]["scores"]}
    assert first[("pca_efficiency", "left", None)] == pytest.approx(0.5)  # untouched
    assert first[("pca_efficiency", "mean", "4kmh")] == pytest.approx(2.4)
    assert first[("entropy_bits", "mean", None)] == pytest.approx(1.0)
    assert {r["scorer_version"] for r in sets[2]["scores"]} == {"0.2.0"}
    assert db.status()["counts"]["score"] == 3 * 4 + 4
    # Latest set per origin in the results.
    (entry,) = db.results(session_id=session_id)
    assert [(s["origin"], s["id"]) for s in entry["score_sets"]] == [
        ("live", live),
        ("rescore", third),
    ]


def test_score_values_that_are_not_finite_are_null(db: Database) -> None:
    session_id = new_session(db)
    rows = [
        ScoreRow("sparc", "left", math.nan, None, PARAMS, "0.1.0"),
        ScoreRow("ldlj", "left", math.inf, None, {"other": 1}, "0.1.0"),
    ]
    set_id = db.add_scores(session_id, rows, origin="salvage")
    (score_set,) = db.session_detail(session_id)["score_sets"]
    assert score_set["id"] == set_id and score_set["origin"] == "salvage"
    assert [r["value"] for r in score_set["scores"]] == [None, None]
    assert score_set["parameters"] == {}  # rows disagree: no set-wide parameters
    assert [r["parameters"] for r in score_set["scores"]] == [PARAMS, {"other": 1}]
    with pytest.raises(StorageError, match="not a stage"):
        db.add_scores(session_id, [ScoreRow("x", None, 1.0, 424242, {}, "0.1.0")])
    assert len(db.session_detail(session_id)["score_sets"]) == 1  # the refused set left nothing


def test_the_journal_keeps_the_order_written(db: Database) -> None:
    session_id = new_session(db)
    t0 = datetime(2026, 3, 1, 9, 0, 0, tzinfo=UTC)
    walk = [
        ("idle", "checking", "operator start", None),
        ("checking", "ready", "stream 100.0 Hz, 0 drops", None),
        ("ready", "ramping", "operator confirmed", 0),
        ("ramping", "settling", "belt at 4.0 km/h", 0),
        ("settling", "recording", "steady 3 s", 0),
        ("recording", "aborted", "e-stop", 0),
    ]
    for i, (source, target, reason, stage) in enumerate(walk):
        # Two transitions share an instant: order is the order written, not the clock's.
        at = t0 + timedelta(milliseconds=250 * (i // 2 * 2))
        db.add_journal(session_id, at=at, source=source, target=target, reason=reason, stage=stage)
    other = new_session(db, subject="S02")
    db.add_journal(other, at=t0, source="idle", target="checking", reason="x", stage=None)
    journal = db.session_detail(session_id)["journal"]
    assert [(j["source"], j["target"], j["reason"], j["stage"]) for j in journal] == walk
    assert journal[0]["at"] == t0 and journal[0]["at"].tzinfo is not None
    assert len(db.session_detail(other)["journal"]) == 1
    with pytest.raises(StorageError, match="no timezone"):
        db.add_journal(
            session_id, at=datetime(2026, 1, 1), source="a", target="b", reason="", stage=None
        )


def test_list_and_filter_sessions(db: Database) -> None:
    a = new_session(db, VICON, "S01")
    b = new_session(db, VICON, "S02")
    c = new_session(db, OPTITRACK, "S01")
    db.set_session_state(a, "done", ended=True)
    db.set_session_state(b, "aborted", ended=True)
    assert [s["id"] for s in db.list_sessions()] == [a, b, c]
    assert [s["id"] for s in db.list_sessions(system="vicon-lab")] == [a, b]
    assert [s["id"] for s in db.list_sessions(subject="S01")] == [a, c]
    assert [s["id"] for s in db.list_sessions(state="aborted")] == [b]
    assert [s["id"] for s in db.list_sessions(system="vicon-lab", subject="S01")] == [a]
    assert db.list_sessions(system="no-such-system") == []
    summary = db.list_sessions(state="idle")[0]
    assert summary["system"] == "optitrack" and summary["station"] == "lab-1"


def test_results_per_session_and_per_system(db: Database) -> None:
    a = new_session(db, VICON, "S01")
    b = new_session(db, OPTITRACK, "S02")
    c = new_session(db, VICON, "S03")  # never scored (aborted)
    stage_a = db.add_stage(a, 0, "4kmh", 4.0, 100)
    db.add_scores(a, scores(0.5) + scores(0.45, stage_a))
    db.add_scores(b, scores(0.6))
    db.set_session_state(c, "aborted", ended=True)
    everything = db.results()
    assert [e["id"] for e in everything] == [a, b, c]
    vicon = db.results(system="vicon-lab")
    assert [e["id"] for e in vicon] == [a, c]
    assert vicon[1]["score_sets"] == [] and vicon[1]["state"] == "aborted"
    (one,) = db.results(session_id=a)
    (live,) = one["score_sets"]
    by_key = {(r["stage_index"], r["side"], r["measure"]): r["value"] for r in live["scores"]}
    assert by_key[(None, "right", "pca_efficiency")] == pytest.approx(1.5)
    assert by_key[(0, "left", "pca_efficiency")] == pytest.approx(0.45)
    assert one["system"] == "vicon-lab" and one["subject"] == "S01"
    assert db.results(session_id=a, system="optitrack") == []
    with pytest.raises(StorageError, match="no session 777"):
        db.results(session_id=777)
    with pytest.raises(StorageError, match="no session 777"):
        db.session_detail(777)
