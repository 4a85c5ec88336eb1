"""LSL in tests, confined to this machine: liblsl reads the configuration file named by
``LSLAPICFG`` once, when the library first needs it, so :func:`confine_lsl` must run before any
stream is made or resolved in the process (test modules call it at import). Resolution stays
on this host (``ResolveScope = machine``, the only known peer 127.0.0.1, no IPv6) and in a
session id of its own, so other programs' LSL streams on the machine are not seen, and ours
are not seen outside it. Child processes inherit the variable."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

CONFIG = """\
[ports]
IPv6 = disable

[multicast]
ResolveScope = machine

[lab]
KnownPeers = {{127.0.0.1}}
SessionID = {session}
"""


def confine_lsl() -> str:
    """Write the configuration (once per process) and point ``LSLAPICFG`` at it."""
    if "LSLAPICFG" not in os.environ:
        session = f"mocapbench-test-{os.getpid()}"
        path = Path(tempfile.mkdtemp(prefix="lsl-")) / "lsl_api.cfg"
        path.write_text(CONFIG.format(session=session), encoding="utf-8")
        os.environ["LSLAPICFG"] = str(path)
    return os.environ["LSLAPICFG"]


# -- inlets (import pylsl only after confine_lsl) -------------------------------------------

RESOLVE_S = 15.0


def open_inlet(prop: str, value: str) -> Any:
    import pylsl

    found = pylsl.resolve_byprop(prop, value, 1, RESOLVE_S)
    assert found, f"no LSL stream with {prop}={value!r} within {RESOLVE_S} s"
    inlet = pylsl.StreamInlet(found[0], max_buflen=60)
    inlet.open_stream(RESOLVE_S)
    return inlet


def pull(inlet: Any, count: int, timeout: float = 30.0) -> tuple[list, list]:
    samples: list[Any] = []
    stamps: list[float] = []
    deadline = time.monotonic() + timeout
    while len(samples) < count and time.monotonic() < deadline:
        chunk, times = inlet.pull_chunk(timeout=0.2)
        samples += chunk
        stamps += times
    return samples, stamps


def channel_columns(inlet: Any) -> dict[tuple[str, str], int]:
    """(object, type) -> channel index, read from the stream's metadata with pylsl's XML API."""
    channel = inlet.info(RESOLVE_S).desc().child("channels").child("channel")
    columns: dict[tuple[str, str], int] = {}
    index = 0
    while not channel.empty():
        columns[(channel.child_value("object"), channel.child_value("type"))] = index
        channel, index = channel.next_sibling(), index + 1
    return columns


POSE_TYPES = ("PositionX", "PositionY", "PositionZ", "OrientationB", "OrientationC")
POSE_TYPES += ("OrientationD", "OrientationA")  # as our (x, y, z, w): A is the scalar part


def assert_bus_frames_on_lsl(
    samples: list[Any], columns: dict[tuple[str, str], int], bus: dict[int, Any], names: Any
) -> int:
    """Every frame the bus carried while the inlet listened (frame numbers from the first to
    the last LSL sample) is on LSL once, with the same values; returns how many."""
    import numpy as np

    values = np.asarray(samples)
    numbers = values[:, columns[("", "FrameNumber")]].astype(int).tolist()
    assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)
    window = [n for n in bus if numbers[0] <= n <= numbers[-1]]
    assert set(window) <= set(numbers), sorted(set(window) - set(numbers))[:5]
    for n in window:
        row, frame = values[numbers.index(n)], bus[n]
        for j, name in enumerate(names):
            sent = np.concatenate([frame.position[j], frame.orientation[j]])
            got = row[[columns[(name, kind)] for kind in POSE_TYPES]]
            np.testing.assert_array_equal(got, sent if frame.valid[j] else np.nan)
    return len(window)
