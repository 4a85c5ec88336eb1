"""A ``kill -9`` of the process that records a session loses at most the frames of the last flush
interval (README, "Running a session": the recorder flushes in blocks, at most
``FLUSH_INTERVAL_S`` after a frame was written).

The writer is a real child process with a real event loop writing the session recorder's
frames file; the parent kills it with SIGKILL and reads what the operating system kept."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from mocapbench.adapters.capture.framefile import read_frame_file
from mocapbench.daemon.recording import FLUSH_INTERVAL_S

# Frames at 200 Hz for ``burst`` frames, then idle; each written frame number is reported on
# stdout after the recorder took it.
WRITER = r"""
import asyncio, sys
from pathlib import Path
from dtrack_motion import swinging_frames
from mocapbench.adapters.mocap.dtrack import DTrackSource, load_body
from mocapbench.daemon.recording import SessionRecorder
from mocapbench.motion import Frame

folder, burst = Path(sys.argv[1]), int(sys.argv[2])
body = load_body()
source = DTrackSource("udp://127.0.0.1:0", body=body)  # never opened: its skeleton only

async def main() -> None:
    recorder = SessionRecorder(folder, source, {"system": "crash test"})
    poses = swinging_frames(body.skeleton)
    for n in range(1, burst + 1):
        pose = next(poses)
        recorder.on_frame(Frame(n, n / 200, 0, pose.position, pose.orientation, pose.valid), None)
        print(n, flush=True)
        await asyncio.sleep(1 / 200)
    print("idle", flush=True)
    await asyncio.sleep(60)  # killed before this ends

asyncio.run(main())
"""


def start_writer(folder: Path, burst: int) -> subprocess.Popen[str]:
    tests = Path(__file__).resolve().parents[1]
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(tests), os.environ.get("PYTHONPATH", "")]),
    }
    return subprocess.Popen(
        [sys.executable, "-c", WRITER, str(folder), str(burst)],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )


def kill(writer: subprocess.Popen[str]) -> None:
    os.kill(writer.pid, signal.SIGKILL)
    assert writer.wait(10) == -signal.SIGKILL


def test_frames_written_before_a_quiet_flush_interval_survive_kill_9(tmp_path: Path) -> None:
    # a few frames (less than the file's write buffer): only the timed flush puts them on disk
    writer = start_writer(tmp_path, burst=5)
    assert writer.stdout is not None
    lines = [writer.stdout.readline().strip() for _ in range(6)]
    assert lines[-1] == "idle", lines
    time.sleep(FLUSH_INTERVAL_S + 0.5)  # the flush interval, and slack for a loaded host
    kill(writer)
    content = read_frame_file(tmp_path / "frames.mcf")
    assert [f.frame_number for f in content.frames] == [1, 2, 3, 4, 5]
    assert not content.truncated


def test_kill_9_mid_stream_loses_only_the_last_flush_interval(tmp_path: Path) -> None:
    writer = start_writer(tmp_path, burst=100_000)
    assert writer.stdout is not None
    reported: list[tuple[int, float]] = []
    while len(reported) < 400:  # two seconds of frames
        reported.append((int(writer.stdout.readline()), time.monotonic()))
    kill(writer)
    killed_at = time.monotonic()
    content = read_frame_file(tmp_path / "frames.mcf")  # a torn last record is dropped
    on_disk = [f.frame_number for f in content.frames]
    assert on_disk == list(range(1, len(on_disk) + 1))  # nothing missing before the tail
    # every frame reported longer ago than the interval (plus slack for a loaded host's
    # late timer) is on disk
    old_enough = [n for n, at in reported if killed_at - at > FLUSH_INTERVAL_S + 0.25]
    assert old_enough and on_disk[-1] >= old_enough[-1]
