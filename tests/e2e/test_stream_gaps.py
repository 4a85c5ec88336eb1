"""Reconnects that lose nothing (issue 19): whole sessions whose mocap stream is lost mid-stage,
for real, on loopback — the emulated vendor server stopped and a new one started on the same
port (numbering its frames anew, as a restarted Vicon or Motive does), or the traffic between
it and the station dropped for 3 s by a relay (tests/tcp_relay.py for TCP, tests/udp_relay.py
for NatNet's unicast UDP). The station is the real one (daemon/live_demo.run_system): the
vendor client, SafeTreadmill over the emulated Modbus drive, the engine, the recorder, SQLite.

Each session must end ``done`` with the interrupted stage repeated from zero as attempt 2,
scored from complete attempts only, the gap marked in frames.mcf, every frame that reached
the host in the recording, and exactly one start command on the drive: the belt ran on at the
stage's speed while the stream was away and was never started again.
"""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from tcp_relay import TcpRelay
from udp_relay import UdpRelay

from mocapbench.adapters.capture.framefile import FrameFileContent, read_frame_file
from mocapbench.daemon.emulated import EmulatedBelt, EmulatedMocap
from mocapbench.daemon.live_demo import demo_settings, run_system
from mocapbench.daemon.recording import file_sha256
from mocapbench.daemon.runner import SessionReport
from mocapbench.daemon.salvage import rescore_session
from mocapbench.daemon.session_scores import recorded_stages, usable_stages
from mocapbench.daemon.settings import Settings, SourceSettings, StorageSettings
from mocapbench.daemon.storage import Database
from mocapbench.motion import Frame
from mocapbench.protocol.engine import SessionEngine, SessionEvent
from mocapbench.protocol.states import SessionState, Transition
from mocapbench.scoring.params import ScoringParameters

TIME_SCALE = 4.0
#: the fault comes when this many steps of the first stage were counted
FAULT_AT_STEP = 5
DOWN_S = 1.5  # a killed server is started again after this (wall seconds)
DROP_S = 3.0  # the "traffic dropped for 3 s"


def _settings(tmp_path: Path, **session: Any) -> Settings:
    base = demo_settings(Settings(), tmp_path, TIME_SCALE, "short")
    url = f"sqlite:///{tmp_path / 'lab.db'}"
    # the 5 % rate check is tested on its own (tests/protocol): a loaded shared machine must
    # not fail a whole-system test because an emulator caught up in a burst
    changes = {"rate_tolerance": 0.25, **session}
    return base.model_copy(
        update={
            "storage": StorageSettings(url=url),
            "session": base.session.model_copy(update=changes),
        }
    )


def renumbered(frames: Iterator[Frame]) -> Iterator[Frame]:
    """The walker's frames as a restarted server numbers them: from 0 again (the subject
    walks on where they were)."""
    base: tuple[int, float] | None = None
    for frame in frames:
        if base is None:
            base = (frame.frame_number, frame.source_time)
        yield dataclasses.replace(
            frame,
            frame_number=frame.frame_number - base[0],
            source_time=frame.source_time - base[1],
        )


class Station:
    """The emulated station as a test sees it: the drive's start commands counted, the belt
    read at every transition into waiting, the engine's events kept."""

    def __init__(self) -> None:
        self.belt: EmulatedBelt | None = None
        self.mocap: EmulatedMocap | None = None
        self.engine: SessionEngine | None = None
        self.starts = 0
        self.belt_while_waiting: list[tuple[bool, float]] = []
        self.events: list[SessionEvent] = []
        self.faulted = False
        self.tasks: list[asyncio.Task[Any]] = []
        self.cleanup: list[Callable[[], Any]] = []

    def on_station(self, belt: EmulatedBelt, mocap: EmulatedMocap) -> None:
        self.belt, self.mocap = belt, mocap
        model = belt.belt
        start = model.start

        def counted_start(now: float) -> bool:
            self.starts += 1  # a start command reached the drive
            return start(now)

        model.start = counted_start  # type: ignore[method-assign]

    def attach(self, fault: Callable[[Station], None]) -> Callable[[SessionEngine], None]:
        def on_engine(engine: SessionEngine) -> None:
            self.engine = engine

            def on_event(event: SessionEvent) -> None:
                self.events.append(event)
                data = event.data
                at_fault = data.get("stage") == 0 and data.get("counted") == FAULT_AT_STEP
                if event.kind == "step" and at_fault and not self.faulted:
                    self.faulted = True
                    fault(self)

            def on_transition(t: Transition) -> None:
                if t.target is SessionState.WAITING and self.belt is not None:
                    model = self.belt.belt
                    self.belt_while_waiting.append((model.running, self.belt.actual_kmh()))

            engine.add_listener(on_event)
            engine.machine.add_listener(on_transition)

        return on_engine


def run_session(
    system: str, settings: Settings, station: Station, fault: Callable[[Station], None]
) -> tuple[SessionReport, Database]:
    db = Database.from_url(settings.storage.url)
    db.upgrade()

    async def main() -> SessionReport:
        try:
            return await run_system(
                system,
                settings,
                db,
                on_engine=station.attach(fault),
                on_station=station.on_station,
            )
        finally:
            for task in station.tasks:
                task.cancel()
            await asyncio.gather(*station.tasks, return_exceptions=True)
            for close in station.cleanup:
                result = close()
                if asyncio.iscoroutine(result):
                    await result

    return asyncio.run(main()), db


def frames_file(detail: dict[str, Any]) -> FrameFileContent:
    mcf = next(r for r in detail["recordings"] if r["format"] == "mcf")
    path = Path(mcf["path"])
    assert file_sha256(path) == mcf["sha256"]
    content = read_frame_file(path)
    assert not content.truncated and len(content.frames) == mcf["frames"]
    return content


def assert_repeated_and_done(
    report: SessionReport, db: Database, station: Station
) -> tuple[dict[str, Any], FrameFileContent]:
    """What every gap that came back must leave: done, the first stage repeated as attempt
    2 and scored from complete attempts only, the gap marked, nothing received lost, one start."""
    assert report.state == "done", report.reason
    assert report.score is not None
    detail = db.session_detail(report.session_id)
    journal = [(j["source"], j["target"]) for j in detail["journal"]]
    assert ("recording", "waiting") in journal and ("waiting", "ramping") in journal
    waiting = next(j for j in detail["journal"] if j["target"] == "waiting")
    assert waiting["reason"].startswith("stream lost at ")
    assert "the stage will be repeated from zero steps" in waiting["reason"]
    # the belt ran on at the first stage's speed (4 km/h) while the stream was away ...
    (belt_then,) = station.belt_while_waiting
    assert belt_then[0] and abs(belt_then[1] - 4.0) < 0.3
    # ... and the drive got exactly one start command: the engine never started it again
    assert station.starts == 1
    stages = [(s["index"], s["attempt"], s["state"]) for s in detail["stages"]]
    assert stages == [(0, 1, "interrupted"), (0, 2, "completed"), (1, 1, "completed")]
    content = frames_file(detail)
    labels = [m.label for m in content.marks]
    assert labels.count("stage_start") == 3 and labels.count("stage_end") == 3
    ends = [m.info["completed"] for m in content.marks if m.label == "stage_end"]
    assert ends == [False, True, True]
    # the gap, where the stream came back: last frame before it, first after it, host times
    (gap,) = [m for m in content.marks if m.label == "stream_gap"]
    info = gap.info
    assert info["stage"] == 0 and info["attempt"] == 1 and info["state"] == "recording"
    assert info["first_frame"] is not None and info["last_frame"] is not None
    assert info["first_host_ns"] > info["last_host_ns"]
    assert info["seconds_lost"] > settings_lost_s(detail)
    after_gap = content.frames[gap.frame_index]
    assert after_gap.frame_number == info["first_frame"]
    assert content.frames[gap.frame_index - 1].frame_number == info["last_frame"]
    # scores come from the complete attempts: the file's usable stages are attempt 2 of
    # stage 0 and stage 1, and the score's steps are exactly their counted steps
    usable = usable_stages(recorded_stages(content), include_cut=False)
    assert [(s.index, s.attempt) for s in usable] == [(0, 2), (1, 1)]
    scored = {"left": 0, "right": 0}
    for mark in content.marks:
        if mark.label == "stage_steps":
            for step in mark.info["steps"]:
                scored[step["side"]] += 1
    steps_marks = [m.info for m in content.marks if m.label == "stage_steps"]
    assert [(m["index"], m["attempt"]) for m in steps_marks] == [(0, 2), (1, 1)]
    assert {side: report.score.sides[side].n_steps for side in scored} == scored
    attempt_2 = next(
        m for m in content.marks if m.label == "stage_start" and m.info["attempt"] == 2
    )
    assert attempt_2.frame_index > gap.frame_index  # attempt 2 began after the gap ...
    first_step = steps_marks[0]["steps"][0]["start_frame"]
    numbers = [f.frame_number for f in content.frames[attempt_2.frame_index :]]
    assert first_step in numbers  # ... and its steps are in its own frames
    # rescoring from the recording reproduces the live score (and skips attempt 1 too)
    _, rescored = rescore_session(db, report.session_id, ScoringParameters())
    assert rescored.side_measures() == report.score.side_measures()
    # nothing that reached the host was lost: every frame the engine got is in the file
    assert station.engine is not None
    assert len(content.frames) == station.engine.frames_received
    return detail, content


def settings_lost_s(detail: dict[str, Any]) -> float:
    return float(detail["config"]["session"]["stream_lost_s"])


# -- the server killed and started again ------------------------------------------------------


def restart_vicon(station: Station) -> None:
    from mocapbench.adapters.mocap.vicon.emulator import ViconEmulator

    assert station.mocap is not None
    old = station.mocap.emulator
    port = old.address[1]
    frames = old.frames
    old.frames = iter(())  # its streaming task ends and closes the server: killed
    loop = asyncio.get_running_loop()

    async def start_again() -> None:
        await asyncio.sleep(DOWN_S)
        new = ViconEmulator(
            old.skeleton,
            renumbered(frames),
            port=port,
            rate_hz=old.rate_hz,
            time_scale=old.time_scale,
        )
        await new.start()
        station.cleanup.append(new.close)
        await new.run()

    station.tasks.append(loop.create_task(start_again()))


def test_a_vicon_server_killed_and_restarted_mid_stage_repeats_the_stage(tmp_path: Path) -> None:
    """Before: "the mocap stream restarted during stage 4kmh …" or "stream lost: no frame
    for 1.0 s" — aborted, the belt stopped under the subject."""
    station = Station()
    report, db = run_session("vicon", _settings(tmp_path), station, restart_vicon)
    _, content = assert_repeated_and_done(report, db, station)
    (gap,) = [m.info for m in content.marks if m.label == "stream_gap"]
    # the new server's numbering (from 1; frames it sent before the client was back are not
    # received: the server was down and its new connection not yet made)
    assert gap["first_frame"] < 100 < gap["last_frame"]
    assert "stream segment" in [m.label for m in content.marks]
    journal = db.session_detail(report.session_id)["journal"]
    notes = [j["reason"] for j in journal if j["source"] == j["target"]]
    assert any(note.startswith("Vicon: reconnected to 127.0.0.1:") for note in notes), notes
    print(f"vicon restart: lost {gap['seconds_lost']:.2f} s, {len(content.frames)} frames")


#: the TCP vendors' emulators (module, class) and whether start() paces the frames itself
TCP_EMULATORS = {
    "captury": ("mocapbench.adapters.mocap.captury.emulator", "CapturyEmulator", False),
    "qualisys": ("mocapbench.adapters.mocap.qualisys.emulator", "QtmEmulator", True),
}


def restart_tcp_server(vendor: str) -> Callable[[Station], None]:
    """Kill the emulated server (its frames end, its connections close) and start another on
    its port ``DOWN_S`` later, numbering anew."""
    module, name, paces_itself = TCP_EMULATORS[vendor]

    def fault(station: Station) -> None:
        import importlib

        assert station.mocap is not None
        old = station.mocap.emulator
        port = old.address[1]
        frames = old.frames
        old.frames = iter(())
        emulator_class = getattr(importlib.import_module(module), name)

        async def kill_and_start_again() -> None:
            await old.close()
            await asyncio.sleep(DOWN_S)
            new = emulator_class(
                old.skeleton,
                renumbered(frames),
                port=port,
                rate_hz=old.rate_hz,
                time_scale=old.time_scale,
            )
            await new.start()
            station.cleanup.append(new.close)
            if not paces_itself:
                await new.run()

        station.tasks.append(asyncio.get_running_loop().create_task(kill_and_start_again()))

    return fault


@pytest.mark.parametrize(("system", "note"), [("captury", "Captury"), ("qualisys", "QTM RT")])
def test_a_captury_or_qtm_server_killed_and_restarted_mid_stage_repeats_the_stage(
    system: str, note: str, tmp_path: Path
) -> None:
    station = Station()
    report, db = run_session(system, _settings(tmp_path), station, restart_tcp_server(system))
    _, content = assert_repeated_and_done(report, db, station)
    journal = db.session_detail(report.session_id)["journal"]
    notes = [j["reason"] for j in journal if j["source"] == j["target"]]
    assert any(n.startswith(f"{note}: reconnected to ") for n in notes), notes
    (gap,) = [m.info for m in content.marks if m.label == "stream_gap"]
    print(f"{system} restart: lost {gap['seconds_lost']:.2f} s, {len(content.frames)} frames")


def restart_natnet(station: Station) -> None:
    from mocapbench.adapters.mocap.natnet.emulator import NatNetEmulator

    assert station.mocap is not None
    old = station.mocap.emulator
    loop = asyncio.get_running_loop()

    async def kill_and_start_again() -> None:
        await old.stop()  # Motive killed: its unicast clients are forgotten
        await asyncio.sleep(DOWN_S)
        new = NatNetEmulator(
            old.skeleton,
            renumbered(old._frames),
            rate_hz=old.rate_hz,
            command_port=old.command_port,
            multicast_group=None,
            time_scale=old.time_scale,
        )
        await new.start()
        station.cleanup.append(new.stop)

    station.tasks.append(loop.create_task(kill_and_start_again()))


def test_a_natnet_server_killed_and_restarted_mid_stage_repeats_the_stage(tmp_path: Path) -> None:
    """Unicast NatNet: the restarted server streams only to clients that connect again.
    Before: the stream never came back, aborted "stream lost"."""
    station = Station()
    report, db = run_session("optitrack", _settings(tmp_path), station, restart_natnet)
    _, content = assert_repeated_and_done(report, db, station)
    (gap,) = [m.info for m in content.marks if m.label == "stream_gap"]
    assert gap["first_frame"] < gap["last_frame"]  # the new server's numbering
    journal = db.session_detail(report.session_id)["journal"]
    notes = [j["reason"] for j in journal if j["source"] == j["target"]]
    assert any("answers again" in note and "subscribed again" in note for note in notes), notes
    print(f"natnet restart: lost {gap['seconds_lost']:.2f} s, {len(content.frames)} frames")


# -- traffic dropped for 3 s ------------------------------------------------------------------


def through_tcp_relay(station: Station, relays: list[TcpRelay]) -> Callable[..., None]:
    def on_station(belt: EmulatedBelt, mocap: EmulatedMocap) -> None:
        Station.on_station(station, belt, mocap)
        options = dict(mocap.settings.options)
        relay = TcpRelay((options["host"], options["port"])).__enter__()
        relays.append(relay)
        station.cleanup.append(lambda: relay.__exit__(None, None, None))
        mocap.settings = SourceSettings(
            name=mocap.settings.name, options={**options, "port": relay.port}
        )

    return on_station


def test_vicon_traffic_hung_for_3_s_mid_stage_repeats_the_stage(tmp_path: Path) -> None:
    """The TCP connection stays, nothing passes for 3 s, then everything held flows."""
    station = Station()
    relays: list[TcpRelay] = []
    station.on_station = through_tcp_relay(station, relays)  # type: ignore[method-assign]

    def fault(_: Station) -> None:
        relays[0].hang()  # the connection stays; nothing passes either way
        asyncio.get_running_loop().call_later(DROP_S, relays[0].restore)

    report, db = run_session("vicon", _settings(tmp_path), station, fault)
    _, content = assert_repeated_and_done(report, db, station)
    (gap,) = [m.info for m in content.marks if m.label == "stream_gap"]
    # one numbering, no frame repeated or out of order in the file
    numbers = [f.frame_number for f in content.frames]
    assert numbers == sorted(set(numbers))
    assert gap["first_frame"] > gap["last_frame"]
    print(f"vicon hang: lost {gap['seconds_lost']:.2f} s, {len(content.frames)} frames")


def test_natnet_traffic_dropped_for_3_s_mid_stage_repeats_the_stage(tmp_path: Path) -> None:
    station = Station()
    relays: list[UdpRelay] = []

    def on_station(belt: EmulatedBelt, mocap: EmulatedMocap) -> None:
        Station.on_station(station, belt, mocap)
        options = dict(mocap.settings.options)
        relay = UdpRelay((options["server"], options["command_port"])).__enter__()
        relays.append(relay)
        station.cleanup.append(lambda: relay.__exit__(None, None, None))
        mocap.settings = SourceSettings(
            name="natnet", options={**options, "command_port": relay.port}
        )

    station.on_station = on_station  # type: ignore[method-assign]

    def fault(s: Station) -> None:
        relays[0].drop()
        asyncio.get_running_loop().call_later(DROP_S, relays[0].restore)

    report, db = run_session("optitrack", _settings(tmp_path), station, fault)
    _, content = assert_repeated_and_done(report, db, station)
    (gap,) = [m.info for m in content.marks if m.label == "stream_gap"]
    assert relays[0].dropped["to_client"] > 0  # frames really were lost on the wire
    assert gap["seconds_lost"] > DROP_S - 0.5
    print(
        f"natnet drop: lost {gap['seconds_lost']:.2f} s on the wire "
        f"({relays[0].dropped['to_client']} datagrams), {len(content.frames)} frames recorded"
    )


# -- a gap longer than the limit --------------------------------------------------------------


def kill_vicon(station: Station) -> None:
    assert station.mocap is not None
    station.mocap.emulator.frames = iter(())  # killed, and nobody starts it again


def test_a_stream_gone_longer_than_the_limit_aborts_with_the_belt_stopped(tmp_path: Path) -> None:
    station = Station()
    settings = _settings(tmp_path, stream_gap_limit_s=3.0)
    report, db = run_session("vicon", settings, station, kill_vicon)
    assert report.state == "aborted"
    assert "not back within 3 s (session.stream_gap_limit_s)" in report.reason, report.reason
    assert "check that the mocap software is running and streaming" in report.reason
    assert station.belt is not None and not station.belt.belt.running  # stopped on the abort
    assert station.starts == 1
    detail = db.session_detail(report.session_id)
    journal = [(j["source"], j["target"]) for j in detail["journal"]]
    assert journal[-2:] == [("recording", "waiting"), ("waiting", "aborted")]
    content = frames_file(detail)
    (gap,) = [m.info for m in content.marks if m.label == "stream_gap"]
    assert gap["first_frame"] is None and gap["last_frame"] is not None
    assert station.engine is not None
    assert len(content.frames) == station.engine.frames_received
