"""``mocapbench record --source`` and ``decode FILE.mcf`` as a user runs them: the real CLI in a
process, the real Vicon and Qualisys emulators on loopback, the recording compared with what
the emulators sent; and ``decode --vendor vicon|qualisys|captury`` on raw payload files."""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from qualisys_testing import hand_packet, known_frames, toy_skeleton

from mocapbench.adapters.capture.framefile import read_frame_file
from mocapbench.adapters.mocap.captury import codec as captury_codec
from mocapbench.adapters.mocap.qualisys import QtmEmulator
from mocapbench.adapters.mocap.qualisys.codec import PacketType, encode_text
from mocapbench.adapters.mocap.vicon import ViconEmulator
from mocapbench.adapters.mocap.vicon.codec import FrameInfo, encode
from mocapbench.adapters.mocap.vicon.frames import frame_to_segments, subject_objects
from mocapbench.motion import Frame

CLI = [sys.executable, "-c", "from mocapbench.daemon.cli import main; main()"]
SENT = known_frames(6000)  # 12 s at 500 Hz: longer than any recording here


def run_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout)


@contextlib.contextmanager
def serving_in_thread(
    make: Callable[[], Any], start: Callable[[Any], Any]
) -> Iterator[tuple[str, int]]:
    """An emulator on its own event loop in a thread (the CLI under test is another process)."""
    loop = asyncio.new_event_loop()
    ready = threading.Event()
    box: dict[str, Any] = {}

    def main() -> None:
        asyncio.set_event_loop(loop)
        emulator = make()
        box["emulator"] = emulator
        loop.run_until_complete(start(emulator))
        ready.set()
        loop.run_forever()
        loop.run_until_complete(emulator.close())
        loop.close()

    thread = threading.Thread(target=main, daemon=True)
    thread.start()
    assert ready.wait(20), "emulator did not start"
    try:
        yield box["emulator"].address
    finally:
        loop.call_soon_threadsafe(loop.stop)
        thread.join(20)


async def _start_vicon(emulator: ViconEmulator) -> None:
    """Streams from the first client on: a CLI that takes long to start (imports on a loaded
    machine) must not find the 12 s of frames already over and the server closed."""

    async def serve_from_the_first_client() -> None:
        while emulator.client_count == 0:
            await asyncio.sleep(0.01)
        await emulator.run()

    await emulator.start()
    asyncio.get_running_loop().create_task(serve_from_the_first_client())


@contextlib.contextmanager
def vicon_emulator() -> Iterator[tuple[str, int]]:
    with serving_in_thread(
        lambda: ViconEmulator(toy_skeleton(), iter(SENT), port=0, rate_hz=500.0), _start_vicon
    ) as address:
        yield address


@contextlib.contextmanager
def qualisys_emulator() -> Iterator[tuple[str, int]]:
    with serving_in_thread(
        lambda: QtmEmulator(toy_skeleton(), iter(SENT), rate_hz=500.0, port=0),
        lambda emulator: emulator.start(),
    ) as address:
        yield address


def assert_as_sent(frames: list[Frame], atol: float) -> None:
    """Every recorded frame is the emulator's frame of that number (numbers start at 1)."""
    assert frames
    for frame in frames:
        original = SENT[frame.frame_number - 1]
        np.testing.assert_array_equal(frame.valid, original.valid)
        valid = original.valid
        np.testing.assert_allclose(frame.position[valid], original.position[valid], atol=atol)
        dots = np.abs(np.sum(frame.orientation[valid] * original.orientation[valid], axis=1))
        np.testing.assert_allclose(dots, 1.0, atol=1e-6)
    numbers = [f.frame_number for f in frames]
    assert numbers == list(range(numbers[0], numbers[0] + len(numbers)))  # TCP: no gaps


@pytest.mark.parametrize(
    ("source", "emulator", "atol"),
    [("vicon", vicon_emulator, 1e-12), ("qualisys", qualisys_emulator, 1e-6)],
)
def test_record_a_tcp_source_then_decode_it(
    tmp_path: Path, source: str, emulator: Callable[[], Any], atol: float
) -> None:
    out = tmp_path / f"{source}.mcf"
    with emulator() as (host, port):
        result = run_cli(
            "record",
            "--source",
            source,
            "-O",
            f"host={host}",
            "--option",
            f"port={port}",
            "-o",
            str(out),
            "--count",
            "300",
        )
    assert result.returncode == 0, result.stderr
    assert f"300 frames ({out.stat().st_size} bytes) in {out}" in result.stderr
    content = read_frame_file(out)
    assert not content.truncated and len(content.frames) == 300
    assert content.skeleton.same_structure(toy_skeleton())
    assert content.meta["source"] == source
    assert content.meta["options"] == {"host": host, "port": port}
    assert_as_sent(content.frames, atol)

    decoded = run_cli("decode", str(out), "--jsonl")
    assert decoded.returncode == 0, decoded.stderr
    objects = [json.loads(line) for line in decoded.stdout.splitlines()]
    assert objects[0]["type"] == "header"
    assert objects[0]["skeleton"]["names"] == list(toy_skeleton().names)
    frames = [o for o in objects if o["type"] == "frame"]
    assert [f["frame_number"] for f in frames] == [f.frame_number for f in content.frames]
    for obj, frame in zip(frames, content.frames, strict=True):
        position = np.array([[np.nan if v is None else v for v in row] for row in obj["position"]])
        np.testing.assert_array_equal(position, frame.position)
        assert obj["valid"] == frame.valid.tolist()
    summary = json.loads(decoded.stderr.strip().splitlines()[-1])
    assert summary["frames"] == 300 and summary["dropped"] == 0 and not summary["truncated"]
    assert summary["first_frame"] == content.frames[0].frame_number


def test_ctrl_c_closes_the_frames_file_cleanly(tmp_path: Path) -> None:
    out = tmp_path / "interrupted.mcf"
    with vicon_emulator() as (host, port):
        child = subprocess.Popen(
            [*CLI, "record", "--source", "vicon", "-O", f"host={host}:{port}", "-o", str(out)],
            stderr=subprocess.PIPE,
            text=True,
        )
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if out.exists() and out.stat().st_size > 20_000:
                break
            time.sleep(0.05)
        child.send_signal(signal.SIGINT)
        _, stderr = child.communicate(timeout=30)
    assert child.returncode == 0, stderr
    content = read_frame_file(out)
    assert not content.truncated and len(content.frames) > 20
    assert f"{len(content.frames)} frames ({out.stat().st_size} bytes)" in stderr
    assert "Traceback" not in stderr
    assert_as_sent(content.frames, 1e-12)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--source", "qualisys", "-O", "port={port}"], "refused"),
        (["--source", "vicon", "-O", "port={port}"], "refused the connection"),
        (["--source", "vicon", "-O", "prot=1"], "has no option prot; its options: host, port"),
        (["--source", "nosuch"], "unknown mocap source 'nosuch'"),
        (["--source", "vicon", "--listen", "udp://127.0.0.1:9"], "not both"),
        ([], "one of them"),
        (["--listen", "udp://127.0.0.1:9", "-O", "a=1"], "--option configures a --source"),
        (["--source", "vicon", "-O", "novalue"], "expected key=value"),
    ],
)
def test_record_errors_are_one_line(tmp_path: Path, args: list[str], message: str) -> None:
    port = free_port()
    result = run_cli("record", *[a.format(port=port) for a in args], "-o", str(tmp_path / "x"))
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and message in lines[0], result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "x").exists()


def test_option_values_are_read_as_json_or_text() -> None:
    from mocapbench.daemon.cli.capture_commands import parse_source_options

    assert parse_source_options(
        ["host=10.0.0.5", "port=801", "reconnect=false", 'subject="123"', "backoff-s=[0.2, 5]"]
    ) == {
        "host": "10.0.0.5",
        "port": 801,
        "reconnect": False,
        "subject": "123",
        "backoff_s": [0.2, 5],
    }


# -- decode --vendor on raw payload files ------------------------------------------------


def decode_lines(path: Path, vendor: str) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    result = run_cli("decode", "--vendor", vendor, str(path), "--jsonl")
    assert result.returncode == 0, result.stderr
    return (
        [json.loads(line) for line in result.stdout.splitlines()],
        json.loads(result.stderr.strip().splitlines()[-1]),
    )


def test_decode_a_vicon_tcp_stream_file(tmp_path: Path) -> None:
    skeleton = toy_skeleton()
    info, topology = subject_objects(skeleton, 1, "Toy")
    stream = encode([info, topology])
    for number in (10, 11, 13):
        glob, _ = frame_to_segments(SENT[number], skeleton, 1)
        stream += encode([FrameInfo(number), glob])
    path = tmp_path / "vicon.bin"
    path.write_bytes(stream + stream[:5])  # and a packet cut short at the end
    objects, summary = decode_lines(path, "vicon")
    # m_FrameID 10, 11, 13 on the wire: the SDK's (and the vicon source's) frames 11, 12, 14
    assert [o["frame_number"] for o in objects] == [None, 11, 12, 14]
    assert [o["object"] for o in objects[0]["objects"]] == ["subject_info", "subject_topology"]
    assert objects[0]["objects"][0]["name"] == "Toy"
    segments = objects[2]["objects"][1]
    assert segments["object"] == "global_segments"
    valid = SENT[11].valid
    translation = np.array(segments["translation"])
    np.testing.assert_allclose(translation, SENT[11].position[valid] * 1000.0)  # mm on the wire
    assert (summary["packets"], summary["frames"], summary["dropped"]) == (4, 3, 1)
    assert summary["pending_bytes"] == 5


def test_decode_a_qualisys_stream_file(tmp_path: Path) -> None:
    path = tmp_path / "qtm.bin"
    path.write_bytes(
        encode_text(PacketType.COMMAND, "QTM RT Interface connected")
        + hand_packet(17)
        + hand_packet(19)
    )
    objects, summary = decode_lines(path, "qualisys")
    assert objects[0] == {"type": "command", "text": "QTM RT Interface connected"}
    assert [o.get("frame_number") for o in objects[1:]] == [17, 19]
    components = {c["component"]: c for c in objects[1]["components"]}
    assert components["six_d"]["positions"] == [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
    assert components["six_d_residual"]["residuals"] == [0.25]
    assert components["skeleton"]["skeletons"][0]["positions"][0] == [10.0, 20.0, 30.0]
    assert components["markers_3d"] == {"component": "markers_3d", "bytes": 20}
    assert (summary["frames"], summary["dropped"]) == (2, 1)


def test_decode_a_captury_stream_file_unpacks_compressed_poses(tmp_path: Path) -> None:
    joints = (
        captury_codec.Joint("Hips", -1, (0.0, 0.0, 950.0)),
        captury_codec.Joint("Spine", 0, (0.0, 0.0, 100.0)),
    )
    actor = captury_codec.Actor(7, "walker", joints, num_joints=2)
    values = (1.0, 2.0, 950.0, 10.0, 20.0, 30.0, 1.5, 2.5, 1050.0, -5.0, 0.0, 45.0)
    packed = captury_codec.compress_values(values, (-1, 0))
    pose = captury_codec.CompressedPose(7, 123_456, 12, packed)
    path = tmp_path / "captury.bin"
    path.write_bytes(
        captury_codec.encode(pose)  # before the actor: cannot be unpacked yet
        + captury_codec.encode(actor)
        + captury_codec.encode(pose)
    )
    objects, summary = decode_lines(path, "captury")
    assert [o["type"] for o in objects] == ["compressed_pose", "actor", "compressed_pose"]
    assert "values" not in objects[0] and objects[1]["name"] == "walker"
    np.testing.assert_allclose(objects[2]["values"], values, atol=0.2)
    assert summary["compressed_unpacked"] == 1 and summary["compressed_left_packed"] == 1


def test_decode_refuses_a_damaged_stream_naming_the_offset(tmp_path: Path) -> None:
    path = tmp_path / "bad.bin"
    good = encode([FrameInfo(1)])
    path.write_bytes(good + b"\xde\xad\xbe\xef" + good)
    result = run_cli("decode", "--vendor", "vicon", str(path))
    assert result.returncode == 2
    assert f"packet at byte {len(good)}" in result.stderr
    not_mcf = run_cli("decode", str(path))
    assert not_mcf.returncode == 2 and "--vendor" in not_mcf.stderr
