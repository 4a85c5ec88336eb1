"""A dozen recorded sessions for the sweep tests, cheap to make: frames files of the synthetic
walker (the real frames-file writer; one completed 4 km/h stage of 14 s, four systems' profiles,
a seed per session), written once, and their session rows put into any fresh database."""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

from mocapbench.adapters.capture.framefile import FrameFileWriter
from mocapbench.daemon.session_scores import STAGE_END, STAGE_START
from mocapbench.daemon.storage import Database, MocapSystemInfo
from mocapbench.motion.skeletons import skeleton_template
from mocapbench.motion.walker import stream_frames

RATE = 60.0
SECONDS = 14.0
#: system name -> the walker's degradation profile
SYSTEMS = {"ART": "art", "Vicon": "vicon", "OptiTrack": "optitrack", "Captury": "captury"}
#: a sweep of two cheap sets (few resamples); the second moves the low-pass
SWEEP_TOML = """
baseline = "base"
[sets.base]
bootstrap_resamples = 20
[sets.lp8]
bootstrap_resamples = 20
lowpass_hz = 8
"""


@dataclass(frozen=True)
class Recorded:
    system: str
    subject: str
    frames: Path


def write_recordings(folder: Path, count: int = 12) -> list[Recorded]:
    """``count`` sessions' frames files under ``folder``, systems in turn."""
    out = []
    names = list(SYSTEMS)
    for number in range(count):
        system = names[number % len(names)]
        path = folder / f"{number + 1:06d}" / "frames.mcf"
        path.parent.mkdir(parents=True)
        meta = {"system": system, "subject": f"S{number // 4 + 1:02d}", "operator": "test"}
        frames = stream_frames(
            4.0, skeleton="optitrack", rate_hz=RATE, seed=100 + number, profile=SYSTEMS[system]
        )
        with FrameFileWriter(path, skeleton_template("optitrack"), meta=meta) as writer:
            writer.mark(STAGE_START, index=0, name="4kmh", speed_kmh=4.0, attempt=1)
            for frame in itertools.islice(frames, round(SECONDS * RATE)):
                writer.write(frame)
            writer.mark(STAGE_END, index=0, attempt=1, completed=True)
        out.append(Recorded(system, str(meta["subject"]), path))
    return out


def store_sessions(db: Database, recordings: list[Recorded]) -> list[int]:
    """The recordings as done sessions (ids in the order given) with their frames recording."""
    station = db.ensure_station("sweep-station")
    ids = []
    for recorded in recordings:
        session = db.create_session(
            station_id=station,
            system_id=db.ensure_mocap_system(MocapSystemInfo(recorded.system, recorded.system)),
            subject_id=db.ensure_subject(recorded.subject),
            operator="test",
            protocol={"name": "short"},
            config={},
            software_version="test",
        )
        db.add_stage(session, 0, "4kmh", 4.0, 10)
        db.add_recording(session, path=str(recorded.frames), format="mcf")
        db.set_session_state(session, "done", ended=True)
        ids.append(session)
    return ids
