"""Whole measuring sessions over real sockets: each vendor's emulated server, an emulated belt
drive on its real protocol (Modbus TCP, Trackmaster serial on a pty pair, CiA 402 on the
virtual CAN bus), the real clients, SafeTreadmill, the engine, the recorder and a real database
(SQLite and PostgreSQL). The short protocol (20 + 20 steps) at 8x real time keeps each one
within seconds."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest
from storage_testing import database_url

from mocapbench.adapters.capture.framefile import read_frame_file
from mocapbench.adapters.capture.pcap import read_udp
from mocapbench.daemon.api.hub import SourceHub
from mocapbench.daemon.emulated import PAPER_SYSTEMS, emulated_belt, emulated_mocap, walker_frames
from mocapbench.daemon.hardware import open_mocap_source
from mocapbench.daemon.live_demo import confirm_when_ready, demo_settings, run_system
from mocapbench.daemon.recording import file_sha256
from mocapbench.daemon.runner import SessionRequest, SessionRunner
from mocapbench.daemon.salvage import rescore_session
from mocapbench.daemon.settings import Settings, StorageSettings
from mocapbench.daemon.storage import Database
from mocapbench.scoring.params import ScoringParameters

TIME_SCALE = 4.0

# (system, belt drive, database, time scale): every vendor, every belt protocol, both databases;
# everything runs in this one process, so the time scale keeps frames/s within what it can carry
STATIONS = [
    ("optitrack", "modbus-tcp", "sqlite", TIME_SCALE),
    ("art", "canopen", "sqlite", 2.0),
    ("vicon", "trackmaster", "postgresql", 2.5),
    ("captury", "modbus-tcp", "postgresql", TIME_SCALE),
    ("qualisys", "modbus-tcp", "sqlite", TIME_SCALE),
]


def _settings(tmp_path: Path, url: str, time_scale: float = TIME_SCALE) -> Settings:
    base = demo_settings(Settings(), tmp_path, time_scale, "short")
    # the 5 % rate check is tested on its own (tests/protocol); here a loaded shared machine
    # must not fail a whole-system test because an emulator caught up in a burst
    session = base.session.model_copy(update={"rate_tolerance": 0.25})
    return base.model_copy(update={"storage": StorageSettings(url=url), "session": session})


@pytest.mark.parametrize(("system", "belt", "backend", "time_scale"), STATIONS)
def test_a_whole_session_reaches_done_with_scores(
    system: str, belt: str, backend: str, time_scale: float, tmp_path: Path
) -> None:
    with database_url(backend, tmp_path) as url:
        settings = _settings(tmp_path, url, time_scale)
        db = Database.from_url(url)
        db.upgrade()
        report = asyncio.run(run_system(system, settings, db, belt_kind=belt))
        assert report.state == "done", report.reason
        assert report.score is not None
        # rescoring from the recording with the same parameters reproduces the live scores
        set_id, rescored = rescore_session(db, report.session_id, ScoringParameters())
        detail = db.session_detail(report.session_id)
        db.close()
    live_set, again = detail["score_sets"]
    assert (live_set["origin"], again["origin"], again["id"]) == ("live", "rescore", set_id)
    assert [(r["measure"], r["side"], r["stage_id"], r["value"]) for r in live_set["scores"]] == [
        (r["measure"], r["side"], r["stage_id"], r["value"]) for r in again["scores"]
    ]
    assert rescored.side_measures() == report.score.side_measures()
    assert detail["state"] == "done"
    journal = [(j["source"], j["target"]) for j in detail["journal"]]
    assert journal[0] == ("idle", "checking")
    assert journal[-1] == ("scoring", "done")
    assert ("recording", "ramping") in journal  # stage 1 -> stage 2
    # both stages recorded their steps (warm-up discarded), left and right alternating
    stages = {s["index"]: s for s in detail["stages"] if s["state"] == "completed"}
    assert sorted(stages) == [0, 1]
    for stage in stages.values():
        assert stage["steps_recorded"] >= 20
    sides = [s["side"] for s in detail["steps"] if s["rejected"] is None]
    assert sides.count("left") >= 18 and sides.count("right") >= 18
    # the scores are of exactly the counted steps, warm-ups excluded (one definition)
    counted = {side: sides.count(side) for side in ("left", "right")}
    assert {side: report.score.sides[side].n_steps for side in counted} == counted
    # scores: pooled (stage None) and per stage, PCA efficiency a fraction
    scores = live_set["scores"]
    pooled = {(s["measure"], s["side"]): s["value"] for s in scores if s["stage_id"] is None}
    assert 0.3 < pooled[("pca_efficiency", "mean")] <= 1.0
    assert {s["stage_index"] for s in scores if s["stage_id"] is not None} == {0, 1}
    # the recording on disk is the one the database describes
    recordings = {r["format"]: r for r in detail["recordings"]}
    mcf = recordings["mcf"]
    assert file_sha256(Path(mcf["path"])) == mcf["sha256"]
    content = read_frame_file(Path(mcf["path"]))
    assert not content.truncated and len(content.frames) == mcf["frames"]
    labels = [m.label for m in content.marks]
    assert labels.count("stage_start") == 2 and labels.count("stage_end") == 2
    # each stage's scored steps are in the recording, with the belt speed measured during each
    marked = [m.info for m in content.marks if m.label == "stage_steps"]
    assert [len(m["steps"]) for m in marked] == [s["steps_recorded"] for s in stages.values()]
    measured = [st["belt_kmh"] for m in marked for st in m["steps"]]
    assert all(abs(v - 5.0) < 1.3 for v in measured)  # 4 and 6 km/h stages, as read back
    # the database's steps are those steps, with the same measured speeds
    assert [s["belt_kmh"] for s in detail["steps"]] == pytest.approx(measured)
    if system in ("optitrack", "art"):  # UDP sources: the datagrams too, byte for byte
        pcap = read_udp(Path(recordings["pcapng"]["path"]))
        assert len(pcap.datagrams) == recordings["pcapng"]["frames"] > 0


class EndWatchingDatabase(Database):
    """The real database, noting what a session's rows hold when the session is marked ended
    (``serve``'s API shows that row: a client that sees ``done`` reads the scores next)."""

    seen_at_end: dict[str, Any] | None = None

    def set_session_state(self, session_id: int, state: str, *, ended: bool = False) -> None:
        if ended:
            self.seen_at_end = self.session_detail(session_id)
        super().set_session_state(session_id, state, ended=ended)


def test_a_session_reads_done_only_once_its_recordings_steps_and_scores_are_stored(
    tmp_path: Path,
) -> None:
    url = f"sqlite:///{tmp_path / 'lab.db'}"
    db = EndWatchingDatabase.from_url(url)
    assert isinstance(db, EndWatchingDatabase)
    db.upgrade()
    report = asyncio.run(run_system("optitrack", _settings(tmp_path, url), db))
    db.close()
    assert report.state == "done", report.reason
    before = db.seen_at_end
    assert before is not None, "the session was never marked ended"
    assert before["state"] == "scoring"  # the row still said so while the rest was written
    assert [s["origin"] for s in before["score_sets"]] == ["live"]
    assert before["steps"] and all(r["sha256"] for r in before["recordings"])
    assert before["journal"][-1]["target"] == "done"  # the journal line came as it happened


def test_a_stream_that_goes_silent_mid_stage_aborts_with_the_belt_stopped(tmp_path: Path) -> None:
    from datetime import UTC, datetime

    from mocapbench.protocol.states import SessionState, Transition

    url = f"sqlite:///{tmp_path / 'silent.db'}"
    settings = _settings(tmp_path, url)
    # the "abort" policy (the default "repeat" waits for the stream: test_stream_gaps.py)
    session = settings.session.model_copy(update={"stream_gap": "abort"})
    settings = settings.model_copy(update={"session": session})
    db = Database.from_url(url)
    db.upgrade()
    station: dict[str, object] = {}
    silenced: list[datetime] = []

    def keep(belt: object, mocap: object) -> None:
        station.update(belt=belt, mocap=mocap)

    def on_engine(engine: object) -> None:
        def on_transition(t: Transition) -> None:
            if t.target is SessionState.RECORDING and not silenced:
                station["mocap"].emulator.playing = False  # type: ignore[attr-defined]
                silenced.append(datetime.now(UTC))

        engine.machine.add_listener(on_transition)  # type: ignore[attr-defined]

    report = asyncio.run(
        run_system("optitrack", settings, db, on_engine=on_engine, on_station=keep)
    )
    assert report.state == "aborted"
    detail = db.session_detail(report.session_id)
    abort = detail["journal"][-1]
    assert abort["target"] == "aborted" and "stream" in abort["reason"]
    waited = (abort["at"] - silenced[0]).total_seconds()
    assert waited < settings.session.stream_lost_s + 1.5  # wall seconds, generous
    belt = station["belt"].belt  # type: ignore[attr-defined]
    assert not belt.running  # stopped on the abort, not left to the watchdog
    mcf = next(r for r in detail["recordings"] if r["format"] == "mcf")
    assert file_sha256(Path(mcf["path"])) == mcf["sha256"]
    assert not read_frame_file(Path(mcf["path"])).truncated


# -- vendor take control during a real session ----------------------------------------------


def _takes_of(vendor: str, emulator) -> list[tuple[str, bool]]:
    """(name, finished) of every recording the emulated vendor software made."""
    if vendor == "natnet":
        return [(t.name, t.last_frame is not None) for t in emulator.takes]
    if vendor == "qualisys":
        return [(str(c.saved_as), c.last_frame is not None) for c in emulator.captures]
    return [(r.shot, r.last_frame is not None) for r in emulator.recordings]


@pytest.mark.parametrize(
    ("system", "vendor", "suffix"),
    [("optitrack", "natnet", ""), ("qualisys", "qualisys", ".qtm"), ("captury", "captury", "")],
)
def test_the_session_names_starts_and_stops_the_vendor_take_of_each_stage(
    system: str, vendor: str, suffix: str, tmp_path: Path
) -> None:
    settings = _settings(tmp_path, f"sqlite:///{tmp_path / 'takes.db'}")
    db = Database.from_url(settings.storage.url)
    db.upgrade()
    station: dict = {}
    report = asyncio.run(
        run_system(
            system,
            settings,
            db,
            on_station=lambda belt, mocap: station.update(emulator=mocap.emulator),
        )
    )
    detail = db.session_detail(report.session_id)
    db.close()
    assert report.state == "done", report.reason
    assert report.take_errors == []
    expected = [f"{report.session_id:06d}_4kmh", f"{report.session_id:06d}_6kmh"]
    assert report.vendor_takes == expected
    assert _takes_of(vendor, station["emulator"]) == [(n + suffix, True) for n in expected]
    stages = sorted(detail["stages"], key=lambda s: s["index"])
    assert [s["vendor_take"] for s in stages] == expected
    assert not any("vendor take" in j["reason"] for j in detail["journal"])


def test_a_vendor_refusing_take_commands_does_not_stop_the_session(tmp_path: Path) -> None:
    settings = _settings(tmp_path, f"sqlite:///{tmp_path / 'refused.db'}")
    db = Database.from_url(settings.storage.url)
    db.upgrade()

    def refuse(belt, mocap) -> None:
        mocap.emulator.password = "not-given"  # QTM refuses control without the password

    report = asyncio.run(run_system("qualisys", settings, db, on_station=refuse))
    detail = db.session_detail(report.session_id)
    db.close()
    assert report.state == "done", report.reason
    assert report.vendor_takes == [] and report.take_errors
    # one refusal per stage start; nothing is stopped that never started
    assert len(report.take_errors) == 2
    assert all("Wrong or missing password" in e for e in report.take_errors)
    journaled = [j["reason"] for j in detail["journal"] if j["reason"].startswith("vendor take")]
    assert journaled and all(s["vendor_take"] is None for s in detail["stages"])


def test_a_session_through_the_daemons_hub_names_the_vendor_takes_too(tmp_path: Path) -> None:
    """Under `serve` a session reads the source through the hub's view; the vendor's take
    control is the hub's source's (before, a view offered none, so no take was named)."""
    settings = _settings(tmp_path, f"sqlite:///{tmp_path / 'hub-takes.db'}")
    db = Database.from_url(settings.storage.url)
    db.upgrade()
    paper = PAPER_SYSTEMS["optitrack"]
    rate = float(paper.system.frame_rate_hz or 120.0)

    async def session() -> tuple[Any, Any]:
        async with emulated_belt("modbus-tcp", time_scale=TIME_SCALE) as belt:
            skeleton, frames = walker_frames("optitrack", belt.actual_kmh, rate, 1)
            async with emulated_mocap(
                "natnet", skeleton, frames, rate_hz=rate, time_scale=TIME_SCALE
            ) as mocap:
                station = settings.model_copy(
                    update={"source": mocap.settings, "treadmill": belt.settings}
                )
                station = station.model_copy(update={"system": paper.system})
                hub = SourceHub("natnet", lambda: open_mocap_source(mocap.settings))
                hub.start()
                try:
                    while hub.source is None or hub.source.skeleton is None:
                        await asyncio.sleep(0.05)
                    request = SessionRequest(
                        subject="S01", operator="test", system=paper.system, protocol="short"
                    )
                    runner = SessionRunner(station, request, db, source=hub.view())
                    report = await runner.run(on_engine=confirm_when_ready)
                finally:
                    await hub.stop()
                return report, mocap.emulator

    report, emulator = asyncio.run(session())
    db.close()
    assert report.state == "done", report.reason
    expected = [f"{report.session_id:06d}_4kmh", f"{report.session_id:06d}_6kmh"]
    assert report.vendor_takes == expected
    assert _takes_of("natnet", emulator) == [(name, True) for name in expected]
