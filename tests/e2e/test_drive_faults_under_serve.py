"""``mocapbench serve`` whose Modbus belt drive stops answering mid-recording: the daemon reaches
the emulated station's drive through a TCP relay on loopback that the test hangs (connections
open, nothing forwarded: a drive that times out). The session aborts with the treadmill named
in words, ``GET /api/v1/treadmill`` admits it does not know the belt's state, the belt is
stopped (read back over Modbus by a client of our own, past the relay), the recording up to the
fault is complete, and serve logs no traceback."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import httpx
from api_testing import (
    Operator,
    belt_stopped,
    daemon_process,
    emulated_station,
    lab_profile,
    wait_for,
    wait_for_stream,
)
from tcp_relay import TcpRelay

from mocapbench.adapters.capture.framefile import read_frame_file
from mocapbench.daemon.recording import file_sha256


def test_a_drive_that_times_out_under_serve_aborts_and_shows_unknown(tmp_path: Path) -> None:
    with emulated_station() as station:
        drive = station.treadmill
        target = (drive["connection"]["host"], int(drive["connection"]["port"]))
        with TcpRelay(target) as relay:
            relayed = {**drive, "connection": {**drive["connection"], "port": relay.port}}
            lab = lab_profile(tmp_path, dataclasses.replace(station, treadmill=relayed))
            with daemon_process(lab, tmp_path) as daemon:
                wait_for_stream(daemon)
                operator = Operator(daemon)
                session = operator.create_and_start()
                operator.run_to_recording(session)
                relay.hang()

                def unknown() -> dict[str, Any] | None:
                    now = httpx.get(daemon.url + "/api/v1/treadmill", timeout=10.0).json()
                    return now if not now["connected"] and now["state"] == "unknown" else None

                shown = wait_for(unknown, 15, "the treadmill status to admit it does not know")
                detail = operator.wait_state(session, {"aborted"}, 30)
                wait_for(lambda: belt_stopped(drive), 5, "the belt, read past the relay, to stop")
                log = daemon.stderr()
    assert shown["actual_kmh"] is None
    assert detail["state"] == "aborted"
    reason = detail["journal"][-1]["reason"]
    assert reason.startswith("treadmill: the belt drive is not answering"), reason
    assert "check the drive's power" in reason
    mcf = next(r for r in detail["recordings"] if r["format"] == "mcf")
    content = read_frame_file(Path(mcf["path"]))
    assert not content.truncated and len(content.frames) == mcf["frames"] > 0
    assert file_sha256(Path(mcf["path"])) == mcf["sha256"]
    assert "Traceback" not in log, log[-3000:]
