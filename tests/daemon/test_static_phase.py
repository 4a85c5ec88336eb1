"""Table 1's static phase from a frames file: the last 10 s before the ``belt_start`` mark,
with known noise and creep written into the poses, measured back by ``recording_timing``."""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mocapbench.adapters.capture.framefile import FrameFileWriter, read_frame_file
from mocapbench.daemon.session_scores import STAGE_START
from mocapbench.daemon.timing import BELT_START, frames_file_timing, recording_timing
from mocapbench.motion.skeletons import skeleton_template
from mocapbench.motion.walker import stream_frames

RATE = 100.0
NOISE_MM, CREEP_MM_PER_MIN = 0.4, 3.0


def _recording(path: Path, *, mark: bool = True) -> None:
    skeleton = skeleton_template("optitrack")
    pose = next(stream_frames(4.0, skeleton="optitrack", rate_hz=RATE, seed=3))
    rng = np.random.default_rng(5)
    with FrameFileWriter(path, skeleton, meta={"system": "optitrack", "rate_hz": RATE}) as out:
        for i in range(1500):  # 15 s standing: 5 s stepping on, then 10 s still
            t = i / RATE
            position = pose.position.copy()
            if t < 5.0:  # walking onto the belt
                position[:, 0] += 0.5 * t
            else:
                position[:, 0] += 2.5
            position[:, 1] += CREEP_MM_PER_MIN / 60e3 * t
            position += rng.normal(0, NOISE_MM * 1e-3, position.shape)
            host = round((50.0 + t + 0.001) * 1e9)
            out.write(
                replace(pose, frame_number=i, source_time=t, host_time_ns=host, position=position)
            )
        if mark:
            out.mark(BELT_START, stage=0)
        out.mark(STAGE_START, index=0, name="4kmh", speed_kmh=4.0, attempt=1)
        for i, frame in enumerate(
            itertools.islice(stream_frames(4.0, skeleton="optitrack", rate_hz=RATE), 200), 1500
        ):
            out.write(
                replace(
                    frame,
                    frame_number=i,
                    source_time=i / RATE,
                    host_time_ns=round((50.0 + i / RATE + 0.001) * 1e9),
                )
            )


def test_the_static_phase_is_the_last_10_s_before_the_belt_starts(tmp_path: Path) -> None:
    path = tmp_path / "frames.mcf"
    _recording(path)
    static = recording_timing(read_frame_file(path))["static"]
    assert "error" not in static, static
    assert static["frames"] == 1000 and static["still"]  # the stepping-on is left out
    noise = [j["noise_mm"] for j in static["joints"]]
    assert np.median(noise) == pytest.approx(NOISE_MM * np.sqrt(3), rel=0.06)
    assert static["median_creep_mm_per_min"] == pytest.approx(CREEP_MM_PER_MIN, abs=0.6)
    # the orientations carry no noise: the walker's one pose
    assert static["median_noise_deg"] == pytest.approx(0.0, abs=1e-6)


def test_without_the_mark_there_is_no_static_phase(tmp_path: Path) -> None:
    path = tmp_path / "frames.mcf"
    _recording(path, mark=False)
    static = recording_timing(read_frame_file(path))["static"]
    assert "no belt_start mark" in static["error"]


def test_the_light_reader_gives_the_same_table_as_the_whole_file(tmp_path: Path) -> None:
    """At a session's end the table is computed without decoding every pose
    (``read_frame_times``); it must equal the one of the fully read file."""
    path = tmp_path / "frames.mcf"
    _recording(path)
    assert frames_file_timing(path) == recording_timing(read_frame_file(path))
