"""A database that stalls or goes away during a session (issue 14): the session neither stalls
nor loses anything. Real parts: the emulated station over its real protocols, a real SQLite
file locked by another connection, the real PostgreSQL server behind a TCP relay on loopback
that the test cuts."""

from __future__ import annotations

import asyncio
import contextlib
import os
import sqlite3
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from storage_testing import fresh_postgres_database
from tcp_relay import TcpRelay

from mocapbench.adapters.capture.framefile import read_frame_file
from mocapbench.daemon.live_demo import demo_settings, run_system
from mocapbench.daemon.recording import RecordingVolumeFull
from mocapbench.daemon.settings import Settings, StorageSettings
from mocapbench.daemon.storage import Database
from mocapbench.protocol.engine import SessionEngine
from mocapbench.protocol.states import SessionState, Transition

TIME_SCALE = 2.0  # what a machine shared with other test runs keeps up with


def _settings(tmp_path: Path, url: str) -> Settings:
    base = demo_settings(Settings(), tmp_path, TIME_SCALE, "short")
    # the stream checks are tested on their own (tests/protocol); a machine loaded by other test
    # runs must not stop a storage test before its fault is reached
    session = base.session.model_copy(update={"rate_tolerance": 0.9, "max_drop_fraction": 0.5})
    return base.model_copy(update={"storage": StorageSettings(url=url), "session": session})


def _journal_matches_the_engine(db: Database, session_id: int, engine: SessionEngine) -> None:
    detail = db.session_detail(session_id)
    stored = [(j["source"], j["target"], j["reason"]) for j in detail["journal"]]
    lived = [(t.source.value, t.target.value, t.reason) for t in engine.machine.journal]
    assert stored == lived
    assert detail["state"] == engine.machine.state.value


def _stage_marks(db: Database, session_id: int) -> list[str]:
    detail = db.session_detail(session_id)
    mcf = next(r for r in detail["recordings"] if r["format"] == "mcf")
    return [m.label for m in read_frame_file(Path(mcf["path"])).marks]


def test_a_database_locked_for_seconds_mid_session_stalls_nothing(tmp_path: Path) -> None:
    """Another process holds the SQLite file's write lock for 3 s as stage 2 begins. Before,
    the session's loop waited in the database call, the belt's heartbeat with it, so the
    drive's watchdog stopped the belt; now the writes wait in their own thread."""
    path = tmp_path / "locked.db"
    url = f"sqlite:///{path}"
    db = Database.from_url(url)
    db.upgrade()
    held: dict[str, float] = {}
    engines: list[SessionEngine] = []
    locked = threading.Event()
    started: list[bool] = []

    def hold_the_lock() -> None:
        other = sqlite3.connect(path, isolation_level=None)
        other.execute("BEGIN EXCLUSIVE")
        began = time.monotonic()
        locked.set()
        time.sleep(3.0)
        other.execute("COMMIT")
        other.close()
        held["s"] = time.monotonic() - began

    def on_engine(engine: SessionEngine) -> None:
        engines.append(engine)

        def on_transition(t: Transition) -> None:
            if t.target is SessionState.RAMPING and t.stage == 1 and not started:
                started.append(True)  # not waited for here: this is the session's loop
                threading.Thread(target=hold_the_lock, daemon=True).start()

        engine.machine.add_listener(on_transition)

    report = asyncio.run(
        run_system("optitrack", _settings(tmp_path, url), db, on_engine=on_engine, in_process=False)
    )
    assert report.state == "done", report.reason
    assert held.get("s", 0.0) >= 2.9  # the lock really was held, and the writes waited for it
    assert report.storage_error is None
    _journal_matches_the_engine(db, report.session_id, engines[0])
    assert _stage_marks(db, report.session_id).count("stage_end") == 2
    db.close()


def test_a_postgresql_outage_mid_stage_loses_no_row_and_no_stage_mark(tmp_path: Path) -> None:
    """The server's connections are cut during the first stage's recording and refused for
    4 s. The recording keeps every stage mark, the journal and the results arrive once the
    server answers again, the operator is told meanwhile, and no traceback reaches the log."""
    with fresh_postgres_database() as direct_url:
        Database.from_url(direct_url).upgrade()
        with TcpRelay(("127.0.0.1", 5432)) as relay:
            url = direct_url.replace("127.0.0.1:5432", f"127.0.0.1:{relay.port}")
            assert url != direct_url
            db = Database.from_url(url)
            engines: list[SessionEngine] = []
            notices: list[dict[str, Any]] = []
            cut_at: list[float] = []

            def restore_later() -> None:
                time.sleep(4.0)
                relay.restore()

            def on_engine(engine: SessionEngine) -> None:
                engines.append(engine)

                def on_transition(t: Transition) -> None:
                    if t.target is SessionState.RECORDING and t.stage == 0 and not cut_at:
                        cut_at.append(time.monotonic())
                        relay.cut()
                        threading.Thread(target=restore_later, daemon=True).start()

                def on_event(event: Any) -> None:
                    if event.kind == "progress" and event.data.get("notices"):
                        notices.append(event.data["notices"])

                engine.machine.add_listener(on_transition)
                engine.add_listener(on_event)

            settings = _settings(tmp_path, url)
            report = asyncio.run(
                run_system("optitrack", settings, db, on_engine=on_engine, in_process=False)
            )
            assert cut_at, "the outage never happened"
            assert report.state == "done", report.reason
            assert report.storage_error is None
            assert report.score is not None
            assert any("database unreachable since" in n.get("database", "") for n in notices)
            _journal_matches_the_engine(db, report.session_id, engines[0])
            labels = _stage_marks(db, report.session_id)
            assert labels.count("stage_start") == 2 and labels.count("stage_end") == 2
            detail = db.session_detail(report.session_id)
            completed = [s for s in detail["stages"] if s["state"] == "completed"]
            assert len(completed) == 2 and all(s["steps_recorded"] >= 20 for s in completed)
            assert [s["origin"] for s in detail["score_sets"]] == ["live"]
            db.close()


# -- a full recording volume -------------------------------------------------------------------


@contextlib.contextmanager
def small_volume(path: Path, size: str) -> Iterator[Path]:
    """A tmpfs of ``size`` mounted at ``path`` (needs the right to mount: root, as in CI)."""
    path.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
        capture_output=True,
        text=True,
    )
    if mounted.returncode != 0:
        if os.environ.get("CI"):
            pytest.fail(f"cannot mount a tmpfs for the full-volume test: {mounted.stderr}")
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def test_a_full_recording_volume_stops_the_session_at_once_and_loses_what_was_written(
    tmp_path: Path,
) -> None:
    url = f"sqlite:///{tmp_path / 'full.db'}"
    db = Database.from_url(url)
    db.upgrade()
    with small_volume(tmp_path / "volume", "3m") as volume:
        settings = _settings(tmp_path, url)
        session = settings.session.model_copy(update={"min_free_mb": 0.0})
        settings = settings.model_copy(update={"data_dir": volume, "session": session})
        engines: list[SessionEngine] = []
        report = asyncio.run(
            run_system("optitrack", settings, db, on_engine=engines.append, in_process=False)
        )
        assert report.state == "aborted"
        assert report.reason.startswith("recording volume full: "), report.reason
        assert str(volume) in report.reason
        journal = engines[0].machine.journal
        states = [t.target.value for t in journal]
        # stopped where the volume filled: the second stage never began
        assert states.count("recording") <= 1, states
        detail = db.session_detail(report.session_id)
        assert detail["state"] == "aborted"
        assert detail["journal"][-1]["reason"] == report.reason
        mcf = next(r for r in detail["recordings"] if r["format"] == "mcf")
        content = read_frame_file(Path(mcf["path"]))  # readable up to the failure
        assert len(content.frames) == mcf["frames"] > 0
        assert mcf["sha256"] and mcf["bytes"] == Path(mcf["path"]).stat().st_size
    db.close()


def test_a_session_does_not_start_below_the_free_space_floor(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'floor.db'}"
    db = Database.from_url(url)
    db.upgrade()
    with small_volume(tmp_path / "volume", "3m") as volume:
        settings = _settings(tmp_path, url).model_copy(update={"data_dir": volume})
        with pytest.raises(RecordingVolumeFull, match=r"below the floor of 500 MB"):
            asyncio.run(run_system("optitrack", settings, db, in_process=False))
    sessions = db.list_sessions()
    assert sessions and sessions[0]["state"] == "aborted"
    db.close()
