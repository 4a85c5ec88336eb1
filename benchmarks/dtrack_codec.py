"""DTrack codec speed on the synthetic ART walker: encode, decode, decode + to-Frame per frame.

Input: 500 frames of ``stream_frames(4.0, skeleton="art", rate_hz=250, profile="art")`` (the
ART-Human skeleton with the A.R.T. degradation profile), built once before timing.

* encode: ``DTrackEmulator.next_datagram()`` (Frame -> DTrackFrame -> datagram), as the
  emulator does it per frame.
* decode: ``codec.decode(datagram)``.
* decode + to-Frame: ``decode`` and ``DTrackSource.frame_from_message`` (the client's path).

Each is the best of ``--repeats`` passes over all frames (default 7), in microseconds per frame,
as wall time and as this process's CPU time (the second is steadier on a loaded machine).
Run: ``python -m benchmarks dtrack_codec [--frames=N] [--repeats=R]``.
"""

from __future__ import annotations

import itertools
import sys
import time
from collections.abc import Callable
from typing import Any

from benchmarks import best_of
from mocapbench.adapters.mocap.dtrack import DTrackEmulator, DTrackSource
from mocapbench.adapters.mocap.dtrack.body import body_for_skeleton
from mocapbench.adapters.mocap.dtrack.codec import decode
from mocapbench.motion import Frame


def walker_frames(n: int) -> list[Frame]:
    from mocapbench.motion import walker

    stream = walker.stream_frames(4.0, skeleton="art", rate_hz=250, profile="art")
    return list(itertools.islice(stream, n))


def best_cpu_of(repeats: int, work: Callable[[], Any]) -> float:
    """The least process CPU time of ``repeats`` runs of ``work``."""
    times = []
    for _ in range(repeats):
        started = time.process_time()
        work()
        times.append(time.process_time() - started)
    return min(times)


def main(argv: list[str]) -> None:
    options = dict(a.lstrip("-").split("=", 1) for a in argv if "=" in a)
    n, repeats = int(options.get("frames", 500)), int(options.get("repeats", 7))
    from mocapbench.motion import walker

    frames = walker_frames(n)
    body = body_for_skeleton(walker.skeleton_template("art"))
    emulator = DTrackEmulator(("127.0.0.1", 9), body, iter(()))

    def encode_all() -> list[bytes]:
        emulator.frames = iter(frames)
        return [d for d in iter(emulator.next_datagram, None)]

    datagrams = encode_all()
    source = DTrackSource("udp://127.0.0.1:0", body=body)

    def decode_all() -> None:
        for datagram in datagrams:
            decode(datagram)

    def to_frames() -> None:
        for datagram in datagrams:
            source.frame_from_message(decode(datagram), 0)

    size = sum(map(len, datagrams)) / len(datagrams)
    print(
        f"DTrack codec: {len(frames)} walker frames (art skeleton, {body.skeleton.n_joints} "
        f"joints, 6dj), {size:.0f} B per datagram, best of {repeats}"
    )
    print("| step | wall us per frame | CPU us per frame | frames/s (CPU) |")
    print("| --- | ---: | ---: | ---: |")
    for label, work in (
        ("encode (next_datagram)", encode_all),
        ("decode", decode_all),
        ("decode + to-Frame", to_frames),
    ):
        wall = best_of(repeats, work) / len(datagrams)
        cpu = best_cpu_of(repeats, work) / len(datagrams)
        print(f"| {label} | {wall * 1e6:.0f} | {cpu * 1e6:.0f} | {1 / cpu:.0f} |")


if __name__ == "__main__":
    main(sys.argv[1:])
