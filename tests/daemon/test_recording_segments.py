"""The session recorder marks a restarted numbering in the frames file, so a reader never joins
two numberings into one take (issue 14 item 4)."""

from __future__ import annotations

import itertools
from pathlib import Path

from dtrack_motion import swinging_frames

from mocapbench.adapters.capture.framefile import read_frame_file
from mocapbench.adapters.mocap.dtrack import DTrackSource, load_body
from mocapbench.daemon.recording import SEGMENT_MARK, SessionRecorder
from mocapbench.motion import Frame

BODY = load_body()


def numbered(numbers: list[int]) -> list[Frame]:
    poses = itertools.islice(swinging_frames(BODY.skeleton), len(numbers))
    return [
        Frame(n, n / 100, 0, p.position, p.orientation, p.valid)
        for n, p in zip(numbers, poses, strict=True)
    ]


def test_a_restarted_numbering_is_marked_in_the_frames_file(tmp_path: Path) -> None:
    source = DTrackSource("udp://127.0.0.1:0", body=BODY)  # never opened: its skeleton only
    recorder = SessionRecorder(tmp_path, source, {"system": "test"})
    for frame in numbered([7000, 7001, 7002, 1, 2, 3]):
        recorder.on_frame(frame, "4kmh")
    recorder.close()
    content = read_frame_file(recorder.frames_path)
    assert [f.frame_number for f in content.frames] == [7000, 7001, 7002, 1, 2, 3]
    (mark,) = [m for m in content.marks if m.label == SEGMENT_MARK]
    assert mark.frame_index == 3  # written right before the first frame of the new numbering
    assert mark.info == {"segment": 1, "first_frame": 1, "previous_frame": 7002}
