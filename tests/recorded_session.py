"""Helpers for tests that need the ``mocapbench`` command or a stored, recorded session."""

from __future__ import annotations

import asyncio
import itertools
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from mocapbench.adapters.capture.framefile import FrameFileWriter
from mocapbench.daemon.live_demo import demo_settings, run_system
from mocapbench.daemon.session_scores import STAGE_END, STAGE_START
from mocapbench.daemon.settings import Settings
from mocapbench.daemon.storage import Database
from mocapbench.motion.skeletons import skeleton_template
from mocapbench.motion.walker import stream_frames


def run_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """``mocapbench ARGS`` in a fresh process, its output captured."""
    return subprocess.run(
        [sys.executable, "-m", "mocapbench.daemon.cli", *args],
        capture_output=True,
        text=True,
        env=dict(os.environ),
        timeout=timeout,
    )


def short_optitrack_session(tmp: Path) -> tuple[Settings, Any]:
    """One short emulated OptiTrack session (NatNet, two stages) run to the end and stored in
    a fresh SQLite database under ``tmp``: its settings and the run's report."""
    base = demo_settings(Settings(), tmp, 4.0, "short")
    settings = base.model_copy(
        update={"session": base.session.model_copy(update={"rate_tolerance": 0.25})}
    )
    db = Database.from_url(settings.storage.url)
    db.upgrade()
    try:
        report = asyncio.run(run_system("optitrack", settings, db))
    finally:
        db.close()
    assert report.state == "done", report.reason
    return settings, report


def walked_recording(folder: Path, system: str, profile: str, seconds: float = 24.0) -> Path:
    """A session's folder as a crash leaves it: one stage of walking at 4 km/h, the real
    frames-file writer, the synthetic walker degraded as ``profile``."""
    rate = 60.0
    folder.mkdir(parents=True)
    meta = {"system": system, "subject": "S01", "operator": "test", "protocol": {}}
    frames = stream_frames(4.0, skeleton="optitrack", rate_hz=rate, seed=5, profile=profile)
    with FrameFileWriter(folder / "frames.mcf", skeleton_template("optitrack"), meta=meta) as out:
        out.mark(STAGE_START, index=0, name="4kmh", speed_kmh=4.0, attempt=1)
        for frame in itertools.islice(frames, round(seconds * rate)):
            out.write(frame)
        out.mark(STAGE_END, index=0, attempt=1, completed=False)
    return folder
