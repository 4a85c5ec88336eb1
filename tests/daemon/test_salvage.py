"""``salvage`` of a frames file written here (the real writer, the synthetic walker): a session
too short to score is restored all the same and says why (issue 14)."""

from __future__ import annotations

import itertools
import subprocess
from pathlib import Path

from mocapbench.adapters.capture.framefile import FrameFileWriter
from mocapbench.daemon.live_demo import CLI
from mocapbench.daemon.salvage import salvage_recording
from mocapbench.daemon.session_scores import STAGE_END, STAGE_START
from mocapbench.daemon.storage import Database
from mocapbench.motion.skeletons import skeleton_template
from mocapbench.motion.walker import stream_frames

RATE = 120.0


def _short_recording(folder: Path, seconds: float) -> Path:
    """A crashed session's folder: one stage of ``seconds`` of walking at 4 km/h."""
    folder.mkdir(parents=True)
    path = folder / "frames.mcf"
    meta = {"system": "optitrack", "subject": "S01", "operator": "test", "protocol": {}}
    frames = stream_frames(4.0, skeleton="optitrack", rate_hz=RATE, seed=3)
    with FrameFileWriter(path, skeleton_template("optitrack"), meta=meta) as out:
        out.mark(STAGE_START, index=0, name="4kmh", speed_kmh=4.0, attempt=1)
        for frame in itertools.islice(frames, round(seconds * RATE)):
            out.write(frame)
        out.mark(STAGE_END, index=0, attempt=1, completed=False)
    return path


def test_a_session_too_short_to_score_is_restored_and_says_why(tmp_path: Path) -> None:
    db = Database.from_url(f"sqlite:///{tmp_path / 'db.sqlite'}")
    db.upgrade()
    _short_recording(tmp_path / "sessions" / "000001", seconds=2.0)  # 2-3 steps per side
    result = salvage_recording(db, tmp_path / "sessions" / "000001")
    assert result.score_set is None and result.score is None
    assert result.not_scored and "step" in result.not_scored
    detail = db.session_detail(result.session_id)
    assert detail["state"] == "salvaged"
    assert "not scored" in detail["journal"][-1]["reason"]
    assert detail["steps"], "the steps found are stored all the same"
    assert detail["score_sets"] == []


def test_the_salvage_command_prints_not_scored_and_exits_0(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    Database.from_url(url).upgrade()
    _short_recording(tmp_path / "sessions" / "000007", seconds=2.0)
    folder = str(tmp_path / "sessions" / "000007")
    run = subprocess.run(
        [*CLI, "salvage", folder, "--url", url], capture_output=True, text=True, timeout=60
    )
    output = run.stdout + run.stderr
    assert run.returncode == 0, output
    assert "salvaged 1 stage(s)" in output and "not scored:" in output
    assert "Traceback" not in output
