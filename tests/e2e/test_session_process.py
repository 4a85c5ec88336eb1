"""``mocapbench session run`` as its own process against an emulated station: Ctrl-C aborts
with a safe stop; ``kill -9`` leaves a recording that ``salvage`` turns into a scored session,
while the belt drive's own watchdog stops the belt."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

from mocapbench.daemon.emulated import emulated_belt, emulated_mocap, walker_frames
from mocapbench.daemon.salvage import salvage_recording
from mocapbench.daemon.storage import Database

TIME_SCALE = 4.0
CLI = [sys.executable, "-c", "from mocapbench.daemon.cli import main; main()"]


def _toml_value(value: Any) -> str:
    return json.dumps(value)  # JSON scalars and strings are valid TOML


def _lab_profile(path: Path, tmp_path: Path, source: Any, treadmill: Any) -> Path:
    def table(options: dict[str, Any]) -> str:
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in options.items()) + " }"

    path.write_text(
        f"""data_dir = {_toml_value(str(tmp_path / "data"))}
[storage]
url = {_toml_value(f"sqlite:///{tmp_path / 'lab.db'}")}
[system]
name = "OptiTrack"
vendor = "NaturalPoint"
frame_rate_hz = 120
[source]
name = {_toml_value(source.name)}
options = {table(source.options)}
[treadmill]
driver = {_toml_value(treadmill.driver)}
profile = {_toml_value(treadmill.profile)}
connection = {table(treadmill.connection)}
[session]
protocol = "short"
time_scale = {TIME_SCALE}
rate_tolerance = 0.25  # a loaded shared machine; the 5 % check is tested in tests/protocol
""",
        encoding="utf-8",
    )
    return path


async def _session_process(tmp_path: Path, act: Any) -> tuple[int | None, str, Any]:
    """Runs ``session run`` against an emulated OptiTrack + Modbus station; ``act(proc, db,
    belt)`` decides what happens to it. Returns (exit code, stderr, belt)."""
    async with emulated_belt("modbus-tcp", time_scale=TIME_SCALE) as belt:
        skeleton, frames = walker_frames("optitrack", belt.actual_kmh, 120.0)
        async with emulated_mocap(
            "natnet", skeleton, frames, rate_hz=120.0, time_scale=TIME_SCALE
        ) as mocap:
            lab = _lab_profile(tmp_path / "lab.toml", tmp_path, mocap.settings, belt.settings)
            proc = await asyncio.create_subprocess_exec(
                *CLI,
                "--config",
                str(lab),
                "session",
                "run",
                "--subject",
                "S01",
                "--yes",
                stdout=asyncio.subprocess.PIPE,
                stderr=asyncio.subprocess.PIPE,
                env={**os.environ, "COLUMNS": "120"},
            )
            try:
                await act(proc, Database.from_url(f"sqlite:///{tmp_path / 'lab.db'}"), belt)
                _, err = await asyncio.wait_for(proc.communicate(), 60)
            finally:
                if proc.returncode is None:
                    proc.kill()
                    await proc.wait()
            return proc.returncode, err.decode(errors="replace"), belt


async def _wait_until_recording(
    proc: Any, db: Database, stage: int, timeout_s: float = 60.0
) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.returncode is not None:
            err = (await proc.stderr.read()).decode(errors="replace")
            raise AssertionError(f"session process ended ({proc.returncode}) early: {err}")
        try:
            sessions = db.list_sessions()
        except Exception:  # the process has not created the schema yet
            sessions = []
        if sessions:
            detail = db.session_detail(sessions[-1]["id"])
            if any(s["index"] == stage and s["state"] == "recording" for s in detail["stages"]):
                return int(sessions[-1]["id"])
        await asyncio.sleep(0.1)
    raise AssertionError(f"stage {stage} never started recording")


def test_ctrl_c_aborts_the_session_and_stops_the_belt(tmp_path: Path) -> None:
    outcome: dict[str, Any] = {}

    async def press_ctrl_c(proc: Any, db: Database, belt: Any) -> None:
        outcome["session"] = await _wait_until_recording(proc, db, 0)
        assert belt.belt.running
        proc.send_signal(signal.SIGINT)

    code, err, belt = asyncio.run(_session_process(tmp_path, press_ctrl_c))
    assert code == 1, err
    assert "Traceback" not in err
    assert not belt.belt.running
    db = Database.from_url(f"sqlite:///{tmp_path / 'lab.db'}")
    detail = db.session_detail(outcome["session"])
    assert detail["state"] == "aborted"
    assert "Ctrl-C" in detail["journal"][-1]["reason"]


def test_kill_9_leaves_a_recording_that_salvage_scores(tmp_path: Path) -> None:
    outcome: dict[str, Any] = {}

    async def kill_it(proc: Any, db: Database, belt: Any) -> None:
        outcome["session"] = await _wait_until_recording(proc, db, 1)
        await asyncio.sleep(1.0)  # a few steps into the second stage
        proc.kill()
        await proc.wait()
        killed = time.monotonic()
        while belt.belt.running or belt.actual_kmh() > 0.0:  # the drive's watchdog, alone
            assert time.monotonic() - killed < 5.0, "the belt kept running"
            await asyncio.sleep(0.05)
        outcome["belt_stopped_after_s"] = time.monotonic() - killed

    code, _, _ = asyncio.run(_session_process(tmp_path, kill_it))
    assert code == -signal.SIGKILL
    db = Database.from_url(f"sqlite:///{tmp_path / 'lab.db'}")
    session_id = outcome["session"]
    assert db.session_detail(session_id)["state"] == "recording"  # as the crash left it
    result = salvage_recording(db, tmp_path / "data" / "sessions" / f"{session_id:06d}")
    assert result.session_id == session_id
    assert result.stages == 2  # stage 0 complete, stage 1 cut by the crash
    detail = db.session_detail(session_id)
    assert detail["state"] == "salvaged"
    origins = [s["origin"] for s in detail["score_sets"]]
    assert origins == ["salvage"]
    pca = [
        s["value"]
        for s in detail["score_sets"][0]["scores"]
        if s["measure"] == "pca_efficiency" and s["side"] == "mean" and s["stage_id"] is None
    ]
    assert pca and 0.3 < pca[0] <= 1.0
