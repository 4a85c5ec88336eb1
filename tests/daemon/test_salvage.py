"""``salvage`` of a frames file written here (the real writer, the synthetic walker): a session
too short to score is restored all the same and says why (issue 14)."""

from __future__ import annotations

import itertools
import subprocess
from dataclasses import replace
from pathlib import Path

import pytest

from mocapbench.adapters.capture.framefile import FrameFileWriter, read_frame_file
from mocapbench.daemon.live_demo import CLI
from mocapbench.daemon.salvage import salvage_recording
from mocapbench.daemon.session_scores import (
    STAGE_END,
    STAGE_START,
    STREAM_GAP,
    recorded_stages,
    usable_stages,
)
from mocapbench.daemon.storage import Database
from mocapbench.daemon.timing import session_timing
from mocapbench.motion.skeletons import skeleton_template
from mocapbench.motion.walker import stream_frames

RATE = 120.0


def _short_recording(folder: Path, seconds: float, drift_ppm: float | None = None) -> Path:
    """A crashed session's folder: one stage of ``seconds`` of walking at 4 km/h; with
    ``drift_ppm`` each frame arrives on a host clock that the source's runs that much fast of."""
    folder.mkdir(parents=True)
    path = folder / "frames.mcf"
    meta = {"system": "optitrack", "subject": "S01", "operator": "test", "protocol": {}}
    frames = stream_frames(4.0, skeleton="optitrack", rate_hz=RATE, seed=3)
    with FrameFileWriter(path, skeleton_template("optitrack"), meta=meta) as out:
        out.mark(STAGE_START, index=0, name="4kmh", speed_kmh=4.0, attempt=1)
        for frame in itertools.islice(frames, round(seconds * RATE)):
            if drift_ppm is not None:
                host_s = 100.0 + frame.source_time / (1 + drift_ppm * 1e-6) + 0.002
                frame = replace(frame, host_time_ns=round(host_s * 1e9))
            out.write(frame)
        out.mark(STAGE_END, index=0, attempt=1, completed=False)
    return path


def test_a_session_too_short_to_score_is_restored_and_says_why(tmp_path: Path) -> None:
    db = Database.from_url(f"sqlite:///{tmp_path / 'db.sqlite'}")
    db.upgrade()
    _short_recording(tmp_path / "sessions" / "000001", seconds=2.0)  # 2-3 steps per side
    result = salvage_recording(db, tmp_path / "sessions" / "000001")
    assert result.score_set is None and result.score is None
    assert result.not_scored and "step" in result.not_scored
    detail = db.session_detail(result.session_id)
    assert detail["state"] == "salvaged"
    assert "not scored" in detail["journal"][-1]["reason"]
    assert detail["steps"], "the steps found are stored all the same"
    assert detail["score_sets"] == []
    timing = session_timing(detail)  # the walker's frames have no receive times
    assert timing is not None and "do not advance" in timing["error"]


def test_salvage_stores_the_timing_table_of_the_recording(tmp_path: Path) -> None:
    db = Database.from_url(f"sqlite:///{tmp_path / 'db.sqlite'}")
    db.upgrade()
    _short_recording(tmp_path / "sessions" / "000001", seconds=20.0, drift_ppm=-80.0)
    result = salvage_recording(db, tmp_path / "sessions" / "000001")
    timing = session_timing(db.session_detail(result.session_id))
    assert timing is not None and timing["frames"] == round(20.0 * RATE)
    assert timing["drift_ppm"] == pytest.approx(-80.0, abs=0.1)
    assert timing["transport_jitter"]["max_ms"] == pytest.approx(0.0, abs=1e-3)


def test_the_salvage_command_prints_not_scored_and_exits_0(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    Database.from_url(url).upgrade()
    _short_recording(tmp_path / "sessions" / "000007", seconds=2.0)
    folder = str(tmp_path / "sessions" / "000007")
    run = subprocess.run(
        [*CLI, "salvage", folder, "--url", url], capture_output=True, text=True, timeout=60
    )
    output = run.stdout + run.stderr
    assert run.returncode == 0, output
    assert "salvaged 1 stage(s)" in output and "not scored:" in output
    assert "Traceback" not in output


def _session_in(db: Database, station: str, state: str, frames: Path | None = None) -> int:
    from datetime import UTC, datetime

    from mocapbench.daemon.runner import system_info
    from mocapbench.daemon.settings import SystemSettings

    session = db.create_session(
        station_id=db.ensure_station(station),
        system_id=db.ensure_mocap_system(system_info(SystemSettings(name="OptiTrack"))),
        subject_id=db.ensure_subject("S01"),
        operator="test",
        protocol={},
        config={},
        software_version="test",
    )
    if frames is not None:
        db.add_recording(session, path=str(frames), format="mcf")
    if state != "idle":
        at = datetime(2026, 12, 21, 9, 30, 5, tzinfo=UTC)
        db.add_journal(session, at=at, source="settling", target=state, reason="", stage=0)
        db.set_session_state(session, state)
    return session


def test_a_session_a_killed_station_left_running_is_closed_with_its_reason(tmp_path: Path) -> None:
    """``kill -9`` of serve's station process leaves its session ``recording`` in the database;
    the next start of that station journals why it ended, and salvage can then restore it."""
    from mocapbench.daemon.salvage import close_orphaned_sessions

    db = Database.from_url(f"sqlite:///{tmp_path / 'db.sqlite'}")
    db.upgrade()
    frames = _short_recording(tmp_path / "sessions" / "000001", seconds=2.0)
    left = _session_in(db, "station-1", "recording", frames)
    not_started = _session_in(db, "station-1", "idle")
    elsewhere = _session_in(db, "station-2", "recording")
    assert close_orphaned_sessions(db, "station-1") == [left]
    detail = db.session_detail(left)
    assert detail["state"] == "aborted" and detail["ended_at"] is not None
    entry = detail["journal"][-1]
    assert (entry["source"], entry["target"]) == ("recording", "aborted")
    assert entry["reason"].startswith(
        "the station process ended while this session was recording (killed or crashed after "
        "2026-12-21 09:30:05 UTC)"
    )
    assert "comm-loss watchdog" in entry["reason"]
    assert f"`mocapbench salvage {frames}` scores them" in entry["reason"]
    assert db.session_detail(not_started)["state"] == "idle"  # may still be started
    assert db.session_detail(elsewhere)["state"] == "recording"  # another station's
    assert close_orphaned_sessions(db, "station-1") == []  # once only
    session_meta_less = salvage_recording(db, frames)  # the file has no session id
    assert session_meta_less.frames > 0


def _recording_with_a_gap(folder: Path, second_completed: bool) -> Path:
    """Stage 0 walked at 4 km/h; its first attempt abandoned when the stream was lost (as
    the engine leaves it: ``stage_end`` not completed, then ``stream_gap`` where frames came
    back), its second attempt completed or cut by a crash (no end mark)."""
    folder.mkdir(parents=True)
    path = folder / "frames.mcf"
    meta = {"system": "optitrack", "subject": "S01", "operator": "test", "protocol": {}}
    frames = stream_frames(4.0, skeleton="optitrack", rate_hz=RATE, seed=3)
    with FrameFileWriter(path, skeleton_template("optitrack"), meta=meta) as out:
        out.mark(STAGE_START, index=0, name="4kmh", speed_kmh=4.0, attempt=1)
        for frame in itertools.islice(frames, round(6.0 * RATE)):
            out.write(frame)
            last = frame.frame_number
        out.mark(STAGE_END, index=0, attempt=1, completed=False)
        skipped = list(itertools.islice(frames, round(2.0 * RATE)))  # lost on the wire
        out.mark(STREAM_GAP, stage=0, attempt=1, last_frame=last, first_frame=None)
        out.mark(STAGE_START, index=0, name="4kmh", speed_kmh=4.0, attempt=2)
        for frame in itertools.islice(frames, round(12.0 * RATE)):
            out.write(frame)
        if second_completed:
            out.mark(STAGE_END, index=0, attempt=2, completed=True)
    assert skipped
    return path


def test_rescore_and_salvage_score_the_repeated_attempt_never_the_abandoned_one(
    tmp_path: Path,
) -> None:
    """A stage repeated after a lost stream: the abandoned attempt 1 is never scored. Before,
    salvage of a crash in attempt 2 scored attempt 1 (the first cut attempt it met)."""
    for completed in (True, False):
        folder = tmp_path / f"{completed}" / "sessions" / "000001"
        path = _recording_with_a_gap(folder, second_completed=completed)
        content = read_frame_file(path)
        found = [(s.attempt, s.completed) for s in recorded_stages(content)]
        assert found == [(1, False), (2, completed)]
        chosen = usable_stages(recorded_stages(content), include_cut=True)
        assert [(s.index, s.attempt) for s in chosen] == [(0, 2)]
        live = usable_stages(recorded_stages(content), include_cut=False)
        assert [(s.index, s.attempt) for s in live] == ([(0, 2)] if completed else [])
        db = Database.from_url(f"sqlite:///{tmp_path / f'{completed}.sqlite'}")
        db.upgrade()
        result = salvage_recording(db, folder)
        assert result.score is not None, result.not_scored
        detail = db.session_detail(result.session_id)
        scored_ids = {s["id"] for s in detail["stages"] if s["attempt"] == 2}
        (stage_2,) = [s for s in detail["stages"] if s["attempt"] == 2]
        assert stage_2["steps_recorded"] > 0
        assert {r["stage_id"] for r in detail["steps"]} == scored_ids  # attempt 2's steps only
        attempt_2_start = chosen[0].take.frame[0]
        assert all(r["start_frame"] >= attempt_2_start for r in detail["steps"])
        db.close()
