"""Issue #8 end to end: a remote mocap PC over ZeroMQ. Three processes, as a lab runs them: an
emulated station (NatNet server + Modbus TCP drive), ``mocapbench adapter natnet`` publishing
the station's stream on the bus (the mocap PC), and ``mocapbench serve`` whose lab profile's
source is the adapter's ``zmq://`` URL and whose treadmill is the station's drive. A session is
driven over HTTP into the first stage's recording; ``kill -9`` of the adapter must abort it
safely: stream lost, belt stopped (read back over Modbus), journal ended in aborted, recording
closed and checksummed, and the source reported lost. And messages the adapter drops for a
daemon that fell behind (its high-water mark) count as dropped frames in the daemon's health."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from api_testing import (
    AdapterProcess,
    DaemonProcess,
    Operator,
    Station,
    adapter_process,
    belt_status,
    belt_stopped,
    daemon_process,
    emulated_station,
    lab_profile,
    source_status,
    wait_for,
    wait_for_stream,
)

from mocapbench.adapters.capture.framefile import read_frame_file
from mocapbench.daemon.recording import file_sha256
from mocapbench.daemon.storage import Database

STREAM_LOST_S = 1.0  # session.stream_lost_s (wall seconds): less than the bus silence, 2 s
ABORT_MARGIN_S = 10.0  # a loaded 2-core machine stalls now and then


@contextlib.contextmanager
def remote_station(
    tmp_path: Path, source_options: dict[str, Any] | None = None
) -> Iterator[tuple[Station, AdapterProcess, DaemonProcess]]:
    with (
        emulated_station() as station,
        adapter_process(station.source, tmp_path) as adapter,
    ):
        url = adapter.endpoint.replace("tcp://", "zmq://", 1) + "/natnet"
        source = {"name": url, "options": source_options or {}}
        lab = lab_profile(
            tmp_path,
            station,
            source=source,
            # this test is about the abort of a lost stream: the "abort" policy (the default
            # "repeat" waits for it: tests/e2e/test_stream_gaps.py)
            extra_session=f'stream_lost_s = {STREAM_LOST_S}\nstream_gap = "abort"',
        )
        with daemon_process(lab, tmp_path) as daemon:
            wait_for_stream(daemon)
            yield station, adapter, daemon


def _reported_lost(daemon: DaemonProcess) -> dict[str, Any] | None:
    status = source_status(daemon)
    return None if status["connected"] else status


def test_a_killed_adapter_aborts_the_session_with_the_belt_stopped(tmp_path: Path) -> None:
    with remote_station(tmp_path) as (station, adapter, daemon):
        streaming = source_status(daemon)
        assert streaming["name"].startswith("zmq://127.0.0.1:")
        assert streaming["health"]["nominal_rate_hz"] == 120.0  # from the adapter's skeleton
        operator = Operator(daemon)
        session = operator.create_and_start()
        recording = operator.run_to_recording(session)
        assert recording["state"] == "recording", recording["journal"][-1]
        assert recording["live"]["stage"] == 0  # the first stage
        assert belt_status(station.treadmill).state.value == "running"

        os.kill(adapter.proc.pid, signal.SIGKILL)
        killed_at = time.monotonic()
        detail = operator.wait_state(session, {"aborted"}, STREAM_LOST_S + ABORT_MARGIN_S)
        aborted_after_s = time.monotonic() - killed_at
        assert adapter.proc.wait(10) == -signal.SIGKILL
        wait_for(lambda: belt_stopped(station.treadmill), 10, "the belt to stop")
        # the daemon's hub loses the stream too (ZmqSource's silence), and says so
        lost = wait_for(lambda: _reported_lost(daemon), 30, "the source to be reported lost")
        wait_for(lambda: not operator.detail(session)["active"], 30, "the session to end")
        log = daemon.stderr()

    print(f"aborted {aborted_after_s:.2f} s after the kill: {detail['journal'][-1]['reason']}")
    assert detail["state"] == "aborted", (detail["journal"][-1], log[-3000:])
    last = detail["journal"][-1]
    assert last["source"] == "recording" and last["target"] == "aborted"
    found = re.fullmatch(r"stream lost: no frame for (\d+\.\d\d) s", last["reason"])
    assert found, last["reason"]
    assert float(found.group(1)) >= STREAM_LOST_S  # printed to 0.01 s
    assert aborted_after_s < STREAM_LOST_S + ABORT_MARGIN_S
    assert lost["error"], lost
    assert re.search(r"went silent|no skeleton", lost["error"]), lost["error"]
    assert lost["health"]["silent_s"] > STREAM_LOST_S
    assert "Traceback" not in log

    db = Database.from_url(f"sqlite:///{tmp_path / 'lab.db'}")
    stored = db.session_detail(session)
    db.close()
    assert stored["state"] == "aborted" and stored["ended_at"] is not None
    assert stored["journal"][-1]["target"] == "aborted"
    assert stored["journal"][-1]["reason"] == last["reason"]
    mcf = next(r for r in stored["recordings"] if r["format"] == "mcf")
    assert file_sha256(Path(mcf["path"])) == mcf["sha256"]  # closed and checksummed
    content = read_frame_file(Path(mcf["path"]))
    assert not content.truncated
    assert len(content.frames) > 100  # the checks and the start of the first stage
    assert mcf["frames"] == len(content.frames)
    numbers = [frame.frame_number for frame in content.frames]
    assert numbers == sorted(numbers)  # the vendor's frame numbers, through the bus
    # the first stage's recording is bracketed and marked interrupted, in the file and the DB
    marks = [(m.label, m.info.get("index"), m.info.get("completed")) for m in content.marks]
    assert marks[-2:] == [("stage_start", 0, None), ("stage_end", 0, False)]
    assert [(s["index"], s["state"]) for s in stored["stages"]] == [(0, "interrupted")]


# The adapter keeps the default send high-water mark (1000 messages, 2 s at 480 frames/s), so
# a scheduling hiccup of its own drops nothing; the daemon's receive queue is short (full, it
# pushes back on TCP and drops nothing). A stall of the daemon must outlast that, and the
# kernel's TCP buffers, which held 0 to ~2800 messages in trials and grow by themselves: each
# stall is longer than the last, until one overflows.
RECEIVE_HWM = 20
STALLS_S = (10.0, 15.0, 20.0, 30.0)


def stall(proc: subprocess.Popen[bytes], seconds: float) -> None:
    """The whole process stopped (SIGSTOP) for ``seconds``: a subscriber that cannot keep up."""
    os.kill(proc.pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(proc.pid, signal.SIGCONT)


def _health_beyond(daemon: DaemonProcess, key: str, value: int) -> dict[str, Any] | None:
    status = source_status(daemon)
    return status if status["health"][key] > value else None


def test_messages_lost_on_the_bus_are_dropped_frames_in_the_daemons_health(
    tmp_path: Path,
) -> None:
    # A sequence gap is a message the publisher dropped at its high-water mark because its
    # subscriber (the daemon) fell behind; a paused publisher makes none (its sequence waits).
    # The daemon's silence timeout is set beyond the stalls: a daemon waking from a stall
    # longer than that reports the publisher silent (its timer fires before ZeroMQ has read
    # the backlog from the kernel).
    options = {"hwm": RECEIVE_HWM, "silence_s": 60.0}
    with remote_station(tmp_path, source_options=options) as (_, _, daemon):
        gap, stalls = None, 0
        while gap is None and stalls < len(STALLS_S):
            before = source_status(daemon)["health"]
            stall(daemon.proc, STALLS_S[stalls])
            stalls += 1
            with contextlib.suppress(AssertionError):
                gap = wait_for(
                    lambda dropped=before["dropped"]: _health_beyond(daemon, "dropped", dropped),
                    15,
                    "a sequence gap",
                )
        assert gap is not None, f"no gap after stalls of {STALLS_S} s: {before}"
        # the stream carries on in the same subscription: no reconnect, the counts not reset
        flowing = wait_for(
            lambda: _health_beyond(daemon, "frames", gap["health"]["frames"]),
            15,
            "frames after the gap",
        )
        log = daemon.stderr()

    lost = gap["health"]["dropped"] - before["dropped"]
    print(f"{lost} messages lost on the bus after stalls of {STALLS_S[:stalls]} s")
    assert flowing["connected"] and flowing["error"] is None
    assert gap["health"]["frames"] > before["frames"]
    assert gap["health"]["drop_fraction"] > 0
    assert "went silent" not in log and "Traceback" not in log
