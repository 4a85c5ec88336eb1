"""``kill -9`` of each process of ``mocapbench serve`` at seeded random points of a session, its
belt an emulated Modbus drive in a process of its own (``mocapbench emulate station``; serve
starts no emulator of its own).

* The station process: the belt stops by the drive's own comm-loss watchdog (read back over
  Modbus by a client of our own), the frames file is readable up to the kill, a restarted
  ``serve`` journals why the session ended in words, and ``salvage`` restores and scores it.
* The HTTP process: serve starts another; the session goes on to ``done``.

``KILL_ITERATIONS`` (default 1 per process) and ``KILL_SEED`` run more points (the soak does).
"""

from __future__ import annotations

import contextlib
import os
import random
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from api_testing import (
    CLI,
    DaemonProcess,
    Operator,
    belt_status,
    daemon_process,
    emulated_station,
    lab_profile,
    wait_for,
    wait_for_stream,
)

from mocapbench.adapters.capture.framefile import read_frame_file
from mocapbench.daemon.storage import Database

ITERATIONS = int(os.environ.get("KILL_ITERATIONS", "1"))
SEED = int(os.environ.get("KILL_SEED", "14"))
SESSION_TIMEOUT_S = 180.0


def kill_points(victim: str) -> list[float]:
    """Seconds into the first stage's recording at which to kill (seeded per process)."""
    rng = random.Random(f"{SEED}-{victim}")
    return [round(rng.uniform(0.2, 6.0), 2) for _ in range(ITERATIONS)]


def _belt_stopped_at(treadmill: dict[str, object], since: float) -> float:
    """Seconds from ``since`` until the belt reads stopped at 0 km/h over its own protocol."""

    def stopped() -> bool:
        status = belt_status(treadmill)
        return bool(status.state.value == "stopped" and status.actual_kmh == 0.0)

    wait_for(stopped, 10, "the belt to stop", period_s=0.05)
    return time.monotonic() - since


@contextlib.contextmanager
def recording_under_serve(
    tmp_path: Path, delay_s: float
) -> Iterator[tuple[Any, Path, DaemonProcess, Operator, int]]:
    """A session under serve, ``delay_s`` into its first stage's recording."""
    with emulated_station() as station:
        lab = lab_profile(tmp_path, station)
        with daemon_process(lab, tmp_path) as daemon:
            wait_for_stream(daemon)
            operator = Operator(daemon)
            session = operator.create_and_start()
            operator.run_to_recording(session)
            time.sleep(delay_s)
            yield station, lab, daemon, operator, session


@pytest.mark.parametrize("delay_s", kill_points("station"))
def test_kill_9_of_the_station_process_loses_nothing_and_says_so_after_restart(
    delay_s: float, tmp_path: Path
) -> None:
    with contextlib.ExitStack() as stack:
        station, lab, daemon, operator, session = stack.enter_context(
            recording_under_serve(tmp_path, delay_s)
        )
        state_at_kill = operator.detail(session)["state"]
        daemon.proc.send_signal(signal.SIGKILL)
        killed_at = time.monotonic()
        daemon.proc.wait(10)
        safe_after = _belt_stopped_at(station.treadmill, killed_at)
        db = Database.from_url(f"sqlite:///{tmp_path / 'lab.db'}")
        mcf = next(r for r in db.session_detail(session)["recordings"] if r["format"] == "mcf")
        content = read_frame_file(Path(mcf["path"]))  # readable up to the kill
        assert content.frames, "nothing was recorded before the kill"
        with daemon_process(lab, tmp_path) as restarted:
            detail = Operator(restarted, "after the restart").detail(session)
        salvaged = subprocess.run(
            [*CLI, "--config", str(lab), "salvage", mcf["path"]],
            capture_output=True,
            text=True,
            timeout=300,
        )
        after = db.session_detail(session)
        db.close()
    print(
        f"killed {delay_s} s into recording ({state_at_kill}): belt stopped {safe_after:.2f} s "
        f"later; {len(content.frames)} frames readable; {detail['journal'][-1]['reason']!r}; "
        f"salvage: {salvaged.stdout.strip()} {salvaged.stderr.strip()}"
    )
    assert safe_after < 1.0 + 1.5  # the drive's 1 s watchdog, a loaded machine's poll
    assert detail["state"] == "aborted"
    reason = detail["journal"][-1]["reason"]
    assert reason.startswith(f"the station process ended while this session was {state_at_kill}")
    assert f"mocapbench salvage {mcf['path']}" in reason
    assert salvaged.returncode == 0, salvaged.stderr
    assert "Traceback" not in salvaged.stderr
    assert after["state"] == "salvaged"
    steps = [s for s in after["steps"] if s["rejected"] is None]
    if len(steps) >= 10:  # enough steps to score (5 a side): salvage scored them
        assert any(s["origin"] == "salvage" for s in after["score_sets"]), after["journal"][-1]
    else:
        assert "not scored" in after["journal"][-1]["reason"]


@pytest.mark.parametrize("delay_s", kill_points("http"))
def test_kill_9_of_the_http_process_changes_nothing_for_the_session(
    delay_s: float, tmp_path: Path
) -> None:
    with recording_under_serve(tmp_path, delay_s) as (station, _, daemon, _, session):
        (http_process,) = daemon.children()
        os.kill(http_process, signal.SIGKILL)
        assert belt_status(station.treadmill).state.value == "running"

        def answers() -> bool:
            try:
                return httpx.get(daemon.url + "/api/v1/health", timeout=2.0).is_success
            except httpx.HTTPError:
                return False

        wait_for(answers, 60, "the restarted HTTP process to answer")
        operator = Operator(daemon, "after the restart")  # leases lived in the old one
        detail = operator.wait_state(session, {"done", "aborted"}, SESSION_TIMEOUT_S)
        log = daemon.stderr()
    assert detail["state"] == "done", (detail["journal"][-1], log[-3000:])
    assert detail["score_sets"], "the session was not scored"
    assert "Traceback" not in log, log[-3000:]
