"""Frames file (.mcf): exact round trips, a real writer killed with SIGKILL, torn tails,
damage in the middle, and the Take it gives back."""

from __future__ import annotations

import json
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from qualisys_testing import known_frames, toy_skeleton

from mocapbench.adapters.capture.framefile import (
    FILE_HEADER,
    MAGIC,
    RECORD_HEADER,
    FrameFileError,
    FrameFileWriter,
    read_frame_file,
)
from mocapbench.motion import Frame, Skeleton, Take


def chain_skeleton(n: int) -> Skeleton:
    return Skeleton(
        names=tuple(f"j{i}" for i in range(n)),
        parents=tuple(range(-1, n - 1)),
        offsets=np.arange(3 * n, dtype=float).reshape(n, 3) * 0.1,
        end_site_parents=(n - 1,),
        end_site_offsets=np.array([[0.0, 0.05, 0.0]]),
    )


def same_frame(a: Frame, b: Frame) -> bool:
    """Bit for bit (NaN payloads and signed zeros included)."""
    return (
        a.frame_number == b.frame_number
        and struct.pack("<d", a.source_time) == struct.pack("<d", b.source_time)
        and a.host_time_ns == b.host_time_ns
        and np.asarray(a.position, "<f8").tobytes() == np.asarray(b.position, "<f8").tobytes()
        and np.asarray(a.orientation, "<f8").tobytes() == np.asarray(b.orientation, "<f8").tobytes()
        and np.array_equal(np.asarray(a.valid, bool), np.asarray(b.valid, bool))
    )


floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
int64 = st.integers(-(2**63), 2**63 - 1)


@st.composite
def recordings(draw: st.DrawFn) -> tuple[Skeleton, list[Frame], list[tuple[int, str]]]:
    n = draw(st.integers(1, 5))
    count = draw(st.integers(0, 8))
    frames = []
    for _ in range(count):
        frames.append(
            Frame(
                frame_number=draw(int64),
                source_time=draw(floats),
                host_time_ns=draw(int64),
                position=np.array(draw(st.lists(floats, min_size=3 * n, max_size=3 * n))).reshape(
                    n, 3
                ),
                orientation=np.array(
                    draw(st.lists(floats, min_size=4 * n, max_size=4 * n))
                ).reshape(n, 4),
                valid=np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n))),
            )
        )
    marks = draw(st.lists(st.tuples(st.integers(0, count), st.text(max_size=12)), max_size=3))
    return chain_skeleton(n), frames, sorted(marks)


@settings(max_examples=150, deadline=None)
@given(recordings())
def test_every_value_comes_back_bit_for_bit(
    tmp_path_factory: pytest.TempPathFactory,
    recording: tuple[Skeleton, list[Frame], list[tuple[int, str]]],
) -> None:
    skeleton, frames, marks = recording
    path = tmp_path_factory.mktemp("rt") / "take.mcf"
    meta = {"source": "vicon", "system": "Vicon Vero", "rate_hz": 250.0, "nested": {"k": [1, 2]}}
    with FrameFileWriter(path, skeleton, meta=meta) as out:
        pending = list(marks)
        for i, frame in enumerate(frames):
            while pending and pending[0][0] == i:
                out.mark(pending.pop(0)[1], at=i)
            out.write(frame)
        for _, label in pending:
            out.mark(label, at=len(frames))
    assert out.bytes == path.stat().st_size
    content = read_frame_file(path)
    assert not content.truncated
    assert content.skeleton == skeleton
    assert {k: content.meta[k] for k in meta} == meta
    assert content.meta["software_version"] and "time_ns" in content.meta["host_clock"]
    assert len(content.frames) == len(frames)
    assert all(same_frame(a, b) for a, b in zip(content.frames, frames, strict=True))
    assert [(m.frame_index, m.label, m.info) for m in content.marks] == [
        (i, label, {"at": i}) for i, label in marks
    ]


WRITER_CHILD = r"""
import sys, time
from pathlib import Path
sys.path.insert(0, sys.argv[2])
from qualisys_testing import toy_frames, toy_skeleton
from mocapbench.adapters.capture.framefile import FrameFileWriter
out = FrameFileWriter(Path(sys.argv[1]), toy_skeleton(), meta={"source": "child"})
for i, frame in enumerate(toy_frames()):
    out.write(frame)
    if i % 50 == 0:
        out.mark("every-50", i=i)
    print(out.frames, flush=True)   # reported only after write() returned
"""


def test_kill_minus_9_loses_nothing_the_writer_had_written(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcf"
    tests_dir = str(Path(__file__).resolve().parents[2])
    child = subprocess.Popen(
        [sys.executable, "-c", WRITER_CHILD, str(path), tests_dir],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert child.stdout is not None
    reported = 0
    deadline = time.monotonic() + 60
    while reported < 3000 and time.monotonic() < deadline:
        line = child.stdout.readline()
        if not line:
            break
        reported = int(line)
    child.send_signal(signal.SIGKILL)  # mid-stream: the child is still writing
    child.wait(10)
    child.stdout.close()
    assert reported >= 3000, "the writer child did not get going"
    content = read_frame_file(path)
    assert len(content.frames) >= reported  # it may have written more than it could report
    expected = known_frames(len(content.frames))
    assert all(same_frame(a, b) for a, b in zip(content.frames, expected, strict=True))
    assert content.skeleton == toy_skeleton()
    assert [m.frame_index for m in content.marks][: reported // 50] == [
        i * 50 + 1 for i in range(reported // 50)
    ]


def write_sample(path: Path, count: int = 10) -> list[int]:
    """A file of ``count`` frames; returns the byte offset at which every record starts."""
    offsets = []
    with FrameFileWriter(path, toy_skeleton(), meta={"rate_hz": 100.0}) as out:
        for frame in known_frames(count):
            offsets.append(out.bytes)
            out.write(frame)
        offsets.append(out.bytes)
    return offsets


@pytest.mark.parametrize("cut", [1, 5, 11, 12, 13, 100, -4, -1])
def test_a_torn_final_record_is_reported_and_everything_before_kept(
    tmp_path: Path, cut: int
) -> None:
    path = tmp_path / "torn.mcf"
    offsets = write_sample(path)
    last_start, end = offsets[-2], offsets[-1]
    torn_at = last_start + cut if cut > 0 else end + cut
    path.write_bytes(path.read_bytes()[:torn_at])
    content = read_frame_file(path)
    assert content.truncated
    assert len(content.frames) == 9
    assert all(same_frame(a, b) for a, b in zip(content.frames, known_frames(9), strict=True))


def test_a_zero_filled_tail_counts_as_torn(tmp_path: Path) -> None:
    path = tmp_path / "zeros.mcf"
    write_sample(path)
    path.write_bytes(path.read_bytes() + bytes(4096))  # a power cut after the size grew
    content = read_frame_file(path)
    assert content.truncated and len(content.frames) == 10


def test_a_bad_checksum_on_the_last_record_is_a_torn_tail(tmp_path: Path) -> None:
    path = tmp_path / "lastcrc.mcf"
    write_sample(path)
    data = bytearray(path.read_bytes())
    data[-10] ^= 0xFF  # inside the final frame's payload
    path.write_bytes(bytes(data))
    content = read_frame_file(path)
    assert content.truncated and len(content.frames) == 9


@pytest.mark.parametrize("where", ["payload", "length", "sync"])
def test_damage_in_the_middle_names_the_file_and_byte_offset(tmp_path: Path, where: str) -> None:
    path = tmp_path / "damaged.mcf"
    offsets = write_sample(path)
    record = offsets[4]
    data = bytearray(path.read_bytes())
    flip = {"payload": record + RECORD_HEADER.size + 20, "length": record + 4, "sync": record}
    data[flip[where]] ^= 0x40
    path.write_bytes(bytes(data))
    with pytest.raises(FrameFileError) as err:
        read_frame_file(path)
    assert str(path) in str(err.value)
    assert f"at byte {record}" in str(err.value)


def test_not_a_frames_file_and_empty_files_are_refused(tmp_path: Path) -> None:
    other = tmp_path / "other.mcf"
    other.write_bytes(b"PK\x03\x04 not ours at all")
    with pytest.raises(FrameFileError, match="not a mocapbench frames file"):
        read_frame_file(other)
    empty = tmp_path / "empty.mcf"
    empty.write_bytes(b"")
    with pytest.raises(FrameFileError, match="nothing recorded"):
        read_frame_file(empty)
    only_magic = tmp_path / "magic.mcf"
    only_magic.write_bytes(FILE_HEADER.pack(MAGIC, 1) + b"R\xec\x01")
    with pytest.raises(FrameFileError, match="no complete header"):
        read_frame_file(only_magic)
    newer = tmp_path / "newer.mcf"
    newer.write_bytes(FILE_HEADER.pack(MAGIC, 99))
    with pytest.raises(FrameFileError, match="version 99"):
        read_frame_file(newer)


def test_unknown_record_types_are_skipped_by_length(tmp_path: Path) -> None:
    path = tmp_path / "future.mcf"
    write_sample(path, 3)
    head = struct.pack("<2sBBI", b"R\xec", 77, 0, 5)
    record = head + struct.pack("<I", zlib.crc32(head)) + b"hello"
    record += struct.pack("<I", zlib.crc32(b"hello", zlib.crc32(head[2:])))
    path.write_bytes(path.read_bytes() + record)
    with FrameFileWriter(tmp_path / "x.mcf", toy_skeleton()):
        pass
    content = read_frame_file(path)
    assert len(content.frames) == 3 and not content.truncated


def test_writer_refuses_a_frame_of_another_skeleton_and_writes_after_close(
    tmp_path: Path,
) -> None:
    path = tmp_path / "w.mcf"
    out = FrameFileWriter(path, toy_skeleton())
    wrong = Frame(1, 0.0, 0, np.zeros((2, 3)), np.zeros((2, 4)), np.ones(2, bool))
    with pytest.raises(FrameFileError, match="2 joints, the skeleton 6"):
        out.write(wrong)
    out.close()
    with pytest.raises(FrameFileError, match="closed"):
        out.write(known_frames(1)[0])
    out.close()  # twice is fine
    assert read_frame_file(path).frames == []
    with pytest.raises(FrameFileError, match="JSON"):
        FrameFileWriter(tmp_path / "m.mcf", toy_skeleton(), meta={"bad": object()})


def test_header_is_on_disk_before_the_first_frame(tmp_path: Path) -> None:
    path = tmp_path / "h.mcf"
    out = FrameFileWriter(path, toy_skeleton(), meta={"system": "Qualisys"}, flush_every_s=60)
    content = read_frame_file(path)  # read while the writer is open
    assert content.skeleton == toy_skeleton() and content.meta["system"] == "Qualisys"
    out.close()


def test_to_take_equals_take_from_frames(tmp_path: Path) -> None:
    path = tmp_path / "take.mcf"
    frames = known_frames(40)
    meta = {"system": "qualisys", "source": "qualisys://127.0.0.1:22223", "rate_hz": 100.0}
    with FrameFileWriter(path, toy_skeleton(), meta=meta) as out:
        for frame in frames:
            out.write(frame)
    content = read_frame_file(path)
    for start, stop in [(0, None), (5, 25)]:
        take = content.to_take(start=start, stop=stop)
        reference = Take.from_frames(toy_skeleton(), frames[start:stop])
        for name in ("time", "frame", "root_position", "rotation", "valid", "position"):
            assert np.array_equal(
                getattr(take, name), getattr(reference, name), equal_nan=name != "valid"
            ), name
        assert np.array_equal(take.orientation, reference.orientation, equal_nan=True)
        assert np.array_equal(take.host_time_ns, reference.host_time_ns)  # type: ignore[arg-type]
        assert take.skeleton == reference.skeleton
    assert (take.meta.system, take.meta.source, take.meta.rate_hz) == (
        "qualisys",
        "qualisys://127.0.0.1:22223",
        100.0,
    )
    assert "host_clock" in take.meta.extra
    with pytest.raises(FrameFileError, match="no frames"):
        content.to_take(start=40)


def test_the_format_is_as_documented(tmp_path: Path) -> None:
    """docs/frame-file.md, checked by hand on the bytes."""
    path = tmp_path / "doc.mcf"
    frame = known_frames(1)[0]
    with FrameFileWriter(path, toy_skeleton(), meta={"rate_hz": 1.0}) as out:
        out.write(frame)
    data = path.read_bytes()
    assert data[:8] == b"\x89MCF\r\n\x1a\n" and struct.unpack_from("<I", data, 8) == (1,)
    sync, kind, flags, length, hcrc = struct.unpack_from("<2sBBII", data, 12)
    assert (sync, kind, flags) == (b"R\xec", 1, 0) and hcrc == zlib.crc32(data[12:20])
    header = json.loads(data[24 : 24 + length])
    assert header["format"] == "mocapbench-frames" and header["dtype"] == "<f8"
    at = 24 + length + 4
    sync, kind, flags, length, _ = struct.unpack_from("<2sBBII", data, at)
    assert (kind, length) == (2, 24 + 6 * 7 * 8 + 6)
    body = data[at + 12 : at + 12 + length]
    assert struct.unpack_from("<qdq", body) == (0, 0.0, 0)
    assert np.array_equal(np.frombuffer(body, "<f8", 18, 24).reshape(6, 3), frame.position)
    assert list(body[-6:]) == [int(v) for v in frame.valid]
    (crc,) = struct.unpack_from("<I", data, at + 12 + length)
    assert crc == zlib.crc32(body, zlib.crc32(data[at + 2 : at + 8]))
