"""The Captury's own client (``remotecaptury``, wrapping their C++ RemoteCaptury library)
against our emulated CapturyLive, side by side with our client on the same emulator."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import threading
from typing import Any

import numpy as np
import pytest
from captury_testing import take, walker

from mocapbench.adapters.mocap.captury import CapturyEmulator, CapturySource
from mocapbench.adapters.mocap.captury.codec import Pose, compress_values, decompress_values
from mocapbench.adapters.mocap.captury.frames import pose_to_frame, pose_values

pytest.importorskip("remotecaptury", reason="the oracle needs remotecaptury")

RATE_HZ = 100.0
ORACLE_TIMEOUT_S = 60.0

# The vendor's client runs in a process of its own: remotecaptury's disconnect joins its
# receiving thread while holding the GIL, and a pose callback pending in that thread waits for
# the GIL, so a disconnect can deadlock the interpreter (seen under load, and once it hung a
# whole CI run). In a child process that deadlock costs a kill, not the test suite. The child
# prints what it received as one JSON line (after the library's own chatter) before it
# disconnects.
_ORACLE_CLIENT = r"""
import json, sys, time
import remotecaptury

host, port = sys.argv[1], int(sys.argv[2])
poses = []
client = remotecaptury.RemoteCaptury()
assert client.connect(host, port), "connect failed"
client.register_pose_callback(lambda actor_id, pose: poses.append((actor_id, pose)))
deadline = time.monotonic() + 20
while not client.get_actors() and time.monotonic() < deadline:
    time.sleep(0.02)
actors = client.get_actors()

def collect(flags):
    poses.clear()
    assert client.start_streaming(flags), "start_streaming failed"
    end = time.monotonic() + 20
    while len(poses) < 50 and time.monotonic() < end:
        time.sleep(0.02)
    # stopStreaming(wait=1) blocks, holding the GIL, for the server's answer, which the
    # receiving thread handles only after the pose callback it holds got the GIL: a deadlock.
    # Not waiting for that answer is the library's other way.
    client.stop_streaming(wait=0)
    time.sleep(0.2)  # GIL released: poses in flight are delivered
    return [(actor_id, pose) for actor_id, pose in list(poses)]

plain = collect(client.CAPTURY_STREAM_POSES)
# the Python wrapper's default: compressed poses, unpacked by The Captury's C++ code
packed = collect(client.CAPTURY_STREAM_POSES | client.CAPTURY_STREAM_COMPRESSED)
print("REPORT", json.dumps({"actors": actors, "plain": plain, "packed": packed}), flush=True)
client.disconnect()
"""


class _EmulatorThread:
    """The emulator on its own event loop, beside the oracle's process."""

    def __init__(self) -> None:
        self.skeleton, self.sent = walker()
        self.ready = threading.Event()
        self.port = 0
        self.ours: list[Any] = []
        self.ours_actor: tuple[str, ...] = ()
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        emulator = CapturyEmulator(self.skeleton, iter(self.sent), port=0, rate_hz=RATE_HZ)
        async with emulator:
            self.port = emulator.address[1]
            streaming = asyncio.create_task(emulator.run())
            async with CapturySource("127.0.0.1", self.port) as source:
                assert source.skeleton is not None
                self.ours_actor = source.skeleton.names
                self.ready.set()
                self.ours = await take(source, 150)
            await self._stop.wait()
            streaming.cancel()

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self.thread.join(10)


def _run_oracle(port: int) -> dict[str, Any]:
    """What remotecaptury received from 127.0.0.1:port; a hang in its disconnect after the
    report is the library's own (see _ORACLE_CLIENT) and is killed."""
    child = subprocess.Popen(
        [sys.executable, "-c", _ORACLE_CLIENT, "127.0.0.1", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    report: list[str] = []

    def read_report() -> None:
        assert child.stdout is not None
        for line in child.stdout:
            if line.startswith("REPORT "):
                report.append(line.removeprefix("REPORT "))
                return

    reader = threading.Thread(target=read_report, daemon=True)
    reader.start()
    reader.join(ORACLE_TIMEOUT_S)
    try:
        child.wait(10)
    except subprocess.TimeoutExpired:
        child.kill()
    _, stderr = child.communicate()
    assert report, f"remotecaptury reported nothing (exit {child.returncode}): {stderr[-2000:]}"
    result: dict[str, Any] = json.loads(report[0])
    return result


def test_remotecaptury_receives_our_actor_and_poses() -> None:
    server = _EmulatorThread()
    server.thread.start()
    assert server.ready.wait(20)
    try:
        received = _run_oracle(server.port)
    finally:
        server.stop()
    actors, plain, packed = received["actors"], received["plain"], received["packed"]

    assert [(a["id"], a["name"], a["numJoints"]) for a in actors] == [(1000, "walker", 29)]
    assert len(plain) >= 50
    n_joints = server.skeleton.n_joints
    ours = {f.frame_number: f for f in server.ours}
    compared = 0
    for actor_id, pose in plain:
        assert actor_id == 1000 and pose["actor"] == 1000
        index = round(pose["timestamp"] * RATE_HZ * 1e-6)
        assert pose["timestamp"] == round(index * 1e6 / RATE_HZ)  # microseconds, as sent
        table = np.array([[*t["translation"], *t["rotation"]] for t in pose["transforms"]])
        assert table.shape == (n_joints, 6)
        sent = np.array(pose_values(server.sent[index]), dtype=np.float32).reshape(n_joints, 6)
        np.testing.assert_array_equal(table, sent)  # bit for bit what went on the wire
        if index in ours:  # our client's frame of the same pose is the same pose
            theirs = pose_to_frame(Pose(1000, pose["timestamp"], tuple(table.ravel())), 29, 0, 0)
            np.testing.assert_allclose(ours[index].position, theirs.position, atol=1e-12)
            np.testing.assert_allclose(ours[index].orientation, theirs.orientation, atol=1e-12)
            compared += 1
    assert compared > 10
    assert server.ours_actor == server.skeleton.names

    assert len(packed) >= 50
    parents = server.skeleton.parents
    for _, pose in packed:
        index = round(pose["timestamp"] * RATE_HZ * 1e-6)
        table = np.array([[*t["translation"], *t["rotation"]] for t in pose["transforms"]])
        values = pose_values(server.sent[index])
        expected = np.array(decompress_values(compress_values(values, parents), parents))
        # their float32 unpacking of our packing = our unpacking (float64) of it
        np.testing.assert_allclose(table.ravel(), expected, atol=2e-3)
