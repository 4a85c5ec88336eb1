"""Vendor take control: our clients name, start and stop the vendor's own recording on each
emulated server (which remembers what it was sent); the vendors' own clients (natnetsdk,
qtm-rt, remotecaptury) send the same commands to our emulators and get the answers they
expect. Sources whose protocol has no such control say so."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest
from captury_testing import take, walker
from natnet_testing import EmulatorThread, stop_optitrack_sample, toy_frames, toy_skeleton, wait_for
from qualisys_testing import running_emulator

from mocapbench.adapters.mocap.captury import CapturyEmulator, CapturySource
from mocapbench.adapters.mocap.dtrack.client import DTrackSource
from mocapbench.adapters.mocap.natnet.client import NatNetSource
from mocapbench.adapters.mocap.natnet.emulator import NatNetEmulator
from mocapbench.adapters.mocap.qualisys.client import QualisysSource
from mocapbench.adapters.mocap.qualisys.control import QtmTakeControl
from mocapbench.adapters.mocap.source import TakeControl, TakeControlError
from mocapbench.adapters.mocap.vicon.client import ViconSource
from mocapbench.adapters.mocap.vicon.tracker_client import ViconTrackerSource

TIMEOUT_S = 20.0


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, TIMEOUT_S))


async def wait_frames(emulator_count, n: int) -> None:
    while emulator_count() < n:
        await asyncio.sleep(0.01)


# -- NatNet (Motive) -----------------------------------------------------------------------


def test_natnet_names_starts_and_stops_motives_recording():
    async def scenario():
        emulator = NatNetEmulator(
            toy_skeleton(), toy_frames(), rate_hz=200, command_port=0, multicast_group=None
        )
        async with (
            emulator,
            NatNetSource("127.0.0.1", command_port=emulator.command_port) as source,
        ):
            control = source.take_control
            assert isinstance(control, TakeControl)
            await control.start_take("000012_4kmh")
            assert emulator.recording
            await wait_frames(lambda: emulator.frames_sent, emulator.frames_sent + 10)
            await control.stop_take()
            assert not emulator.recording
            with pytest.raises(TakeControlError, match="without commas"):
                await control.start_take("a,b")
        return emulator

    emulator = run(scenario())
    sent = [c for c in emulator.commands if c != "FrameRate"]
    assert sent == ["SetRecordTakeName,000012_4kmh", "StartRecording", "StopRecording"]
    (recorded,) = emulator.takes
    assert recorded.name == "000012_4kmh"
    assert recorded.last_frame is not None and recorded.last_frame - recorded.first_frame >= 10


def test_natnet_refusal_is_a_take_control_error():
    async def scenario():
        emulator = NatNetEmulator(toy_skeleton(), toy_frames(), command_port=0)
        async with emulator, NatNetSource("127.0.0.1", command_port=emulator.command_port) as s:
            # an empty take name is refused by the emulated Motive (return code -1)
            with pytest.raises(TakeControlError, match="refused"):
                await s.take_control._run("SetRecordTakeName,")

    run(scenario())


def test_optitrack_sample_client_sends_the_take_commands_our_emulator_answers(capsys):
    natnetsdk_client = pytest.importorskip("natnetsdk.NatNetClient")

    runner = EmulatorThread(rate_hz=200, command_port=0, multicast_group=None)
    with runner as emulator:
        client = natnetsdk_client.NatNetClient()
        client.set_server_address("127.0.0.1")
        client.set_client_address("127.0.0.1")
        client.set_use_multicast(False)
        client.set_print_level(0)
        client.command_port = emulator.command_port
        assert client.run()
        try:
            for command in ("SetRecordTakeName,000007_6kmh", "StartRecording"):
                assert client.send_command(command) > 0
            wait_for(lambda: emulator.recording)
            assert client.send_command("StopRecording") > 0
            wait_for(lambda: not emulator.recording)
        finally:
            stop_optitrack_sample(client)
    capsys.readouterr()
    assert [t.name for t in emulator.takes] == ["000007_6kmh"]
    assert emulator.takes[0].last_frame is not None


# -- QTM RT (Qualisys) ---------------------------------------------------------------------


def test_qtm_take_control_captures_and_saves_under_the_take_name():
    async def scenario():
        async with running_emulator() as qtm:
            qtm.password = "gait"
            host, port = qtm.address
            async with QualisysSource(host, port, password="gait") as source:
                control = source.take_control
                assert isinstance(control, TakeControl)
                for name in ("000012_4kmh", "000012_6kmh"):
                    await control.start_take(name)
                    assert qtm.measurement == "capturing"
                    first = qtm.frame_number
                    await wait_frames(lambda: qtm.frame_number, first + 5)
                    await control.stop_take()
                    assert qtm.measurement == "preview"
                assert control.saved == ["000012_4kmh.qtm", "000012_6kmh.qtm"]
            return qtm

    qtm = run(scenario())
    assert [c.saved_as for c in qtm.captures] == ["000012_4kmh.qtm", "000012_6kmh.qtm"]
    assert all(c.last_frame is not None and c.last_frame > c.first_frame for c in qtm.captures)
    capture_commands = [c for c in qtm.commands if c.split()[0] in ("New", "Start", "Stop", "Save")]
    assert capture_commands == [
        "New", "Start", "Stop", "Save 000012_4kmh.qtm", "New",
        "New", "Start", "Stop", "Save 000012_6kmh.qtm", "New",
    ]  # fmt: skip
    assert "TakeControl gait" in qtm.commands


def test_qtm_wrong_password_and_commands_without_control_are_refused():
    async def scenario():
        async with running_emulator() as qtm:
            qtm.password = "secret"
            host, port = qtm.address
            control = QtmTakeControl(host, port, "wrong")
            with pytest.raises(TakeControlError, match="Wrong or missing password"):
                await control.start_take("000001_4kmh")
            with pytest.raises(TakeControlError, match="no capture of ours"):
                await control.stop_take()
            with pytest.raises(TakeControlError, match="without spaces"):
                await control.start_take("two words")
            await control.close()
            return qtm

    qtm = run(scenario())
    assert qtm.captures == []


def test_qtm_rt_client_drives_our_emulated_capture():
    qtm_rt = pytest.importorskip("qtm_rt")

    async def scenario():
        async with running_emulator() as qtm:
            qtm.password = "pw"
            host, port = qtm.address
            events = []
            connection = await qtm_rt.connect(
                host, port=port, version="1.25", on_event=events.append, timeout=5
            )
            assert connection is not None
            try:
                with pytest.raises(qtm_rt.QRTCommandException):
                    await connection.start()  # not master yet
                async with qtm_rt.TakeControl(connection, "pw"):
                    assert await connection.new() == b"Already connected"
                    assert await connection.start() == b"Starting measurement"
                    await asyncio.sleep(0.05)
                    assert await connection.stop() == b"Stopping measurement"
                    assert await connection.save("000003_4kmh.qtm") == b"Measurement saved"
                    assert await connection.new() == b"Creating new connection"
                await asyncio.sleep(0.05)
            finally:
                connection.disconnect()
            return qtm, events

    qtm, events = run(scenario())
    assert [c.saved_as for c in qtm.captures] == ["000003_4kmh.qtm"]
    names = [getattr(e, "name", str(e)) for e in events]
    for expected in ("EventCaptureStarted", "EventCaptureStopped", "EventCaptureSaved"):
        assert expected in names


# -- RemoteCaptury (The Captury) -----------------------------------------------------------


def test_captury_sets_the_shot_name_and_records():
    async def scenario():
        skeleton, frames = walker()
        emulator = CapturyEmulator(skeleton, iter(frames), port=0, rate_hz=100.0)
        async with emulator:
            streaming = asyncio.create_task(emulator.run())
            try:
                async with CapturySource("127.0.0.1", emulator.address[1]) as source:
                    await take(source, 5)
                    control = source.take_control
                    assert isinstance(control, TakeControl)
                    await control.start_take("000012_4kmh")
                    await take(source, 10)
                    await control.stop_take()
                    with pytest.raises(TakeControlError, match="1 to 99 bytes"):
                        await control.start_take("x" * 100)
            finally:
                streaming.cancel()
        return emulator

    emulator = run(scenario())
    assert emulator.requests == ["setShot 000012_4kmh", "start_recording2", "stop_recording"]
    (recording,) = emulator.recordings
    assert recording.shot == "000012_4kmh"
    assert recording.last_frame is not None and recording.last_frame - recording.first_frame >= 5


def test_captury_without_a_shot_name_does_not_record():
    async def scenario():
        skeleton, frames = walker()
        emulator = CapturyEmulator(skeleton, iter(frames), port=0, rate_hz=100.0)
        async with emulator, CapturySource("127.0.0.1", emulator.address[1]) as source:
            from mocapbench.adapters.mocap.captury.codec import PacketType, Request

            started = await source.request_ack(
                Request(PacketType.START_RECORDING2), PacketType.START_RECORDING_ACK2
            )
            return started, emulator

    started, emulator = run(scenario())
    assert started == 0 and emulator.recordings == []


def test_remotecaptury_sets_the_shot_and_records_on_our_emulator():
    remotecaptury = pytest.importorskip("remotecaptury")
    skeleton, frames = walker()
    ready = threading.Event()
    state: dict = {}

    async def serve(stop: asyncio.Event):
        emulator = CapturyEmulator(skeleton, iter(frames * 20), port=0, rate_hz=100.0)
        async with emulator:
            state["emulator"] = emulator
            state["loop"] = asyncio.get_running_loop()
            streaming = asyncio.create_task(emulator.run())
            ready.set()
            await stop.wait()
            streaming.cancel()

    stop_holder: dict = {}

    def thread_main():
        async def main():
            stop_holder["stop"] = asyncio.Event()
            await serve(stop_holder["stop"])

        asyncio.run(main())

    thread = threading.Thread(target=thread_main, daemon=True)
    thread.start()
    assert ready.wait(20)
    emulator = state["emulator"]
    client = remotecaptury.RemoteCaptury()
    try:
        assert client.connect("127.0.0.1", emulator.address[1])
        assert client.start_streaming(client.CAPTURY_STREAM_POSES)  # reads the control acks
        assert client.set_shot_name("000009_4kmh") == 1
        started = client.start_recording()
        time.sleep(0.1)
        assert client.stop_recording() == 1
        time.sleep(0.1)
        client.stop_streaming()
    finally:
        # remotecaptury's disconnect joins its receiving thread holding the GIL, so our server
        # (a Python thread) could not answer that thread meanwhile: a deadlock seen under
        # load. The server goes first; the client's thread then sees its connection closed.
        state["loop"].call_soon_threadsafe(stop_holder["stop"].set)
        thread.join(10)
        time.sleep(0.2)
        client.disconnect()
    # start_recording() waits 100 ms for capturyStartRecordingAck2 holding the GIL, so an
    # emulator in this process cannot answer in time: its return value is not checked here
    # (our client checks the ack's timestamp above); what reached the server is
    del started
    assert emulator.requests == ["setShot 000009_4kmh", "start_recording2", "stop_recording"]
    assert [r.shot for r in emulator.recordings] == ["000009_4kmh"]
    assert emulator.recordings[0].last_frame is not None


# -- sources without take control ----------------------------------------------------------


@pytest.mark.parametrize("cls", [ViconSource, ViconTrackerSource, DTrackSource])
def test_output_only_streams_have_no_take_control_and_say_so(cls):
    source = cls()
    assert source.take_control is None
    assert "<session>_<stage>" in source.no_take_control
