"""The subscriber example of docs/zeromq.md, run as written against a real FramePublisher."""

from __future__ import annotations

import asyncio
import re
import sys
from pathlib import Path

from natnet_testing import toy_frames, toy_skeleton

from mocapbench.adapters.mocap.zmq import FramePublisher

DOC = Path(__file__).parents[2] / "docs" / "zeromq.md"


def example_code() -> str:
    text = DOC.read_text(encoding="utf-8")
    found = re.search(r"<!-- subscriber-example -->\n```python\n(.*?)```", text, re.S)
    assert found, "docs/zeromq.md lost its marked subscriber example"
    return found.group(1)


def test_the_documented_subscriber_is_short_and_uses_only_pyzmq_and_numpy():
    code = example_code()
    imports = set(re.findall(r"^import (\w+)", code, re.M))
    assert imports == {"json", "sys", "numpy", "zmq"}
    assert "mocapbench" not in code
    assert len([line for line in code.splitlines() if line.strip()]) <= 25


def test_the_documented_subscriber_prints_the_published_frames(tmp_path):
    script = tmp_path / "subscriber.py"
    script.write_text(example_code(), encoding="utf-8")
    skeleton = toy_skeleton()
    sent = {}

    async def publish_until_done() -> tuple[int, str, str]:
        publisher = FramePublisher("tcp://127.0.0.1:*", skeleton_every_s=3600.0)
        await publisher.publish_skeleton("walker", skeleton)
        process = await asyncio.create_subprocess_exec(
            sys.executable,
            str(script),
            publisher.endpoint,
            "walker",
            "30",
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        frames = toy_frames()
        try:
            waiting = asyncio.ensure_future(process.communicate())
            seq = 0
            while not waiting.done():
                frame = next(frames)
                await publisher.publish_frame("walker", frame)
                sent[seq] = frame
                seq += 1
                await asyncio.sleep(0.005)
            out, err = waiting.result()
            return process.returncode or 0, out.decode(), err.decode()
        finally:
            if process.returncode is None:
                process.kill()
            publisher.close()

    code, out, err = asyncio.run(asyncio.wait_for(publish_until_done(), 60))
    assert code == 0, err
    lines = out.splitlines()
    assert len(lines) == 30
    seqs = []
    for line in lines:
        seq, number, root, x, y, z, valid = line.split()
        frame = sent[int(seq)]
        seqs.append(int(seq))
        assert int(number) == frame.frame_number and root == skeleton.names[0]
        assert [float(x), float(y), float(z)] == frame.position[0].tolist()  # exact
        assert int(valid) == int(frame.valid[0])
    assert seqs == list(range(seqs[0], seqs[0] + 30))
