"""A whole session whose belt drive disappears, times out or answers garbage as the first stage's
recording begins, for each driver: the emulated station's drive (pymodbus server, Trackmaster on
a pty pair, CiA 402 node on a virtual CAN bus) is reached through a fault layer (tests/tcp_relay.py,
tests/drive_links.py) that the test makes fail. The session aborts with the treadmill named as
the cause, the belt is stopped (read from the emulated drive's own model), the recording up to
the fault is complete and readable, and no traceback is logged."""

from __future__ import annotations

import asyncio
import contextlib
import copy
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from drive_links import CanRelay, SerialRelay
from tcp_relay import TcpRelay

from mocapbench.adapters.capture.framefile import read_frame_file
from mocapbench.daemon.emulated import EmulatedBelt, EmulatedMocap
from mocapbench.daemon.live_demo import demo_settings, run_system
from mocapbench.daemon.recording import file_sha256
from mocapbench.daemon.settings import Settings, StorageSettings
from mocapbench.daemon.storage import Database
from mocapbench.protocol.states import SessionState, Transition

TIME_SCALE = 4.0

FAULTS = [
    ("modbus-tcp", "hang"),
    ("modbus-tcp", "cut"),
    ("modbus-tcp", "garbage"),
    ("trackmaster", "silent"),
    ("trackmaster", "garbage"),
    ("canopen", "silent"),
    ("canopen", "malformed-sdo"),
]


class FaultLayer:
    """Puts a relay between the session's driver and the emulated drive; ``fail`` injects."""

    def __init__(self, fault: str, stack: contextlib.ExitStack) -> None:
        self.fault, self.stack = fault, stack
        self.fail: Callable[[], None] = lambda: None
        self.belt: EmulatedBelt | None = None

    def insert(self, belt: EmulatedBelt, mocap: EmulatedMocap) -> None:
        self.belt = belt
        connection = dict(belt.settings.connection)
        if belt.settings.driver == "modbus-tcp":
            relay = self.stack.enter_context(TcpRelay(("127.0.0.1", int(connection["port"]))))
            connection["port"] = relay.port
            self.fail = {"hang": relay.hang, "cut": relay.cut, "garbage": relay.garble}[self.fault]
        elif belt.settings.driver == "trackmaster":
            serial = self.stack.enter_context(SerialRelay(str(connection["serial"])))
            connection["serial"] = serial.host_port
            self.fail = {"silent": serial.silence, "garbage": serial.garble}[self.fault]
        else:
            can = self.stack.enter_context(
                CanRelay(str(connection["can_channel"]), node_id=belt.emulator.node_id)
            )
            connection["can_channel"] = can.host_channel
            self.fail = {"silent": can.silence, "malformed-sdo": can.garble}[self.fault]
        belt.settings = belt.settings.model_copy(update={"connection": connection})


class StopWatch(threading.Thread):
    """From the fault on, polls the emulated belt until it stands still.

    It looks at a copy of the drive's model advanced to the drive's clock: the emulator is shut
    down with the session (often within the 1 s watchdog), and a real drive goes on counting
    after that."""

    def __init__(self, belt: EmulatedBelt) -> None:
        super().__init__(daemon=True)
        self.belt = belt
        self.started_at = time.monotonic()
        self.safe_after: float | None = None

    def run(self) -> None:
        while time.monotonic() - self.started_at < 30.0:
            drive = copy.copy(self.belt.belt)
            drive.advance(self.belt.emulator.clock())
            if not drive.running:
                self.safe_after = time.monotonic() - self.started_at
                return
            time.sleep(0.005)


@pytest.mark.parametrize(("driver", "fault"), FAULTS, ids=[f"{a}-{b}" for a, b in FAULTS])
def test_a_drive_failing_mid_recording_aborts_the_session_with_the_belt_stopped(
    driver: str, fault: str, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    url = f"sqlite:///{tmp_path / 'lab.db'}"
    base = demo_settings(Settings(), tmp_path, TIME_SCALE, "short")
    session = base.session.model_copy(update={"rate_tolerance": 0.25})
    settings = base.model_copy(update={"storage": StorageSettings(url=url), "session": session})
    db = Database.from_url(url)
    db.upgrade()
    watches: list[StopWatch] = []

    with contextlib.ExitStack() as stack, caplog.at_level(logging.INFO):
        layer = FaultLayer(fault, stack)

        def on_engine(engine: Any) -> None:
            def on_transition(t: Transition) -> None:
                if t.target is SessionState.RECORDING and not watches:
                    assert layer.belt is not None
                    layer.fail()
                    watches.append(StopWatch(layer.belt))
                    watches[0].start()

            engine.machine.add_listener(on_transition)

        report = asyncio.run(
            run_system(
                "optitrack",
                settings,
                db,
                belt_kind=driver,
                on_station=layer.insert,
                on_engine=on_engine,
            )
        )
    assert watches, "the session never reached its recording"
    watches[0].join(timeout=30.0)
    detail = db.session_detail(report.session_id)
    db.close()

    assert report.state == "aborted", report.reason
    reason = detail["journal"][-1]["reason"]
    print(f"{driver} {fault}: belt safe {watches[0].safe_after} s after the fault; {reason!r}")
    # what failed, what stops the belt, what to do
    assert reason.startswith("treadmill: the belt drive ")
    assert "comm-loss watchdog" in reason and "check the " in reason
    assert watches[0].safe_after is not None and watches[0].safe_after < 2.0
    # the recording up to the fault is complete and described by its row
    mcf = next(r for r in detail["recordings"] if r["format"] == "mcf")
    content = read_frame_file(Path(mcf["path"]))
    assert not content.truncated and len(content.frames) == mcf["frames"] > 0
    assert file_sha256(Path(mcf["path"])) == mcf["sha256"]
    tracebacks = [r for r in caplog.records if r.exc_info]
    assert not tracebacks, [r.getMessage() for r in tracebacks]
