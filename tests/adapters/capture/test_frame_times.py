"""``read_frame_times``: the clocks of a frames file without its poses, equal to what
``read_frame_file`` gives, with any part decodable on demand."""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np

from mocapbench.adapters.capture.framefile import (
    FrameFileWriter,
    read_frame_file,
    read_frame_times,
)
from mocapbench.motion.skeletons import skeleton_template
from mocapbench.motion.walker import stream_frames


def test_times_marks_and_decoded_parts_equal_the_whole_read(tmp_path: Path) -> None:
    path = tmp_path / "f.mcf"
    frames = stream_frames(4.0, skeleton="optitrack", rate_hz=100.0, seed=1)
    with FrameFileWriter(path, skeleton_template("optitrack"), meta={"rate_hz": 100.0}) as out:
        for i, frame in enumerate(itertools.islice(frames, 300)):
            if i == 120:
                out.mark("belt_start", stage=0)
            out.write(replace(frame, host_time_ns=1_000_000_000 + i * 10_000_123))
    whole, times = read_frame_file(path), read_frame_times(path)
    assert times.frame_number.tolist() == [f.frame_number for f in whole.frames]
    assert times.source_time.tolist() == [f.source_time for f in whole.frames]
    assert times.host_time_ns.tolist() == [f.host_time_ns for f in whole.frames]
    assert times.marks == whole.marks and times.meta == whole.meta
    assert times.truncated is whole.truncated is False
    for got, want in zip(times.frames(100, 130), whole.frames[100:130], strict=True):
        np.testing.assert_array_equal(got.position, want.position)
        np.testing.assert_array_equal(got.orientation, want.orientation)
        np.testing.assert_array_equal(got.valid, want.valid)
