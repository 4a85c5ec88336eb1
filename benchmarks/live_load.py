"""Proof under load: four sources at 1 kHz each through the whole live path for 60 s, with two
busy-loop processes beside it on the 2-core machine; the figure is the frames lost.

The busy loops are ``sh -c 'while :; do :; done'`` (as a lab PC running the vendor's software
next to the station), started before and killed after the run. The clients and the whole live
path are those of ``benchmarks/live_path.py``. The server side is four NatNet emulators in a
child process that answer the clients' handshake and keep-alives, while the frames themselves
are one walker cycle encoded once and sent on the emulators' schedule with only the frame
number and timestamp written in per frame: a Python emulator encoding 4000 frames/s would
itself be what falls behind on a loaded 2-core host. Lost = frame numbers that never reached
the consumer (gaps the client saw plus frames its queue discarded), counted by the sources'
own health over the measured window. The load average (``os.getloadavg``) before and
after is printed with the result: other jobs share the machine.

``python -m benchmarks live_load [--vendor=natnet] [--rate=1000] [--seconds=60] [--busy=2]``
"""

from __future__ import annotations

import asyncio
import itertools
import json
import os
import struct
import subprocess
import sys
import time
from typing import Any

import benchmarks.live_path as live_path
from benchmarks.live_path import _option, run_vendor

_FRAME_NUMBER = struct.Struct("<i")  # the first field of a NAT_FRAMEOFDATA payload
_TIMESTAMP = struct.Struct("<d")


def _encoded_cycle(emulator: Any, rate_hz: float) -> tuple[list[bytes], int]:
    """One walker cycle as NatNet datagrams, and the offset of the timestamp in them."""
    from mocapbench.adapters.mocap.natnet import codec

    frames = list(itertools.islice(live_path._walker_cycle("natnet", rate_hz, 0), 2000))
    datagrams = [codec.encode(emulator.frame_of_data(f, 10**9), emulator.bitstream) for f in frames]
    # the timestamp's place: the one 8-byte field that differs between two encodings
    a, b = (
        codec.encode(emulator.frame_of_data(type(frames[0])(0, t, 0, frames[0].position,
                     frames[0].orientation, frames[0].valid), 10**9), emulator.bitstream)
        for t in (1.0, 2.0)
    )  # fmt: skip
    offset = next(i for i in range(len(a)) if a[i] != b[i]) // 8 * 8
    offset = next(o for o in range(offset - 8, offset + 8) if a[o : o + 8] == _TIMESTAMP.pack(1.0))
    return datagrams, offset


def _serve_replayed(rate_hz: float, ports: Any, stop: Any) -> None:
    from mocapbench.adapters.mocap.natnet.emulator import NatNetEmulator
    from mocapbench.motion.walker import skeleton_template

    async def main() -> None:
        skeleton = skeleton_template("optitrack")
        emulators = [
            NatNetEmulator(
                skeleton, iter(()), rate_hz=rate_hz, command_port=0, multicast_group=None
            )
            for _ in range(4)
        ]
        for emulator in emulators:
            await emulator.start()
        cycle, stamp_at = _encoded_cycle(emulators[0], rate_hz)
        ports.put([e.command_port for e in emulators])
        start, k = time.monotonic(), 0
        while not stop.is_set():
            due = start + k / rate_hz
            delay = due - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            datagram = bytearray(cycle[k % len(cycle)])
            _FRAME_NUMBER.pack_into(datagram, 4, k)
            _TIMESTAMP.pack_into(datagram, stamp_at, k / rate_hz)
            for emulator in emulators:
                transport = emulator._command_transport
                for address in list(emulator.unicast_clients):
                    if transport is not None:
                        transport.sendto(bytes(datagram), address)
            k += 1
            if delay <= 0 and k % 16 == 0:
                await asyncio.sleep(0)  # behind: still answer the clients' commands

    asyncio.run(main())


def _busy_loops(count: int) -> list[subprocess.Popen[bytes]]:
    return [subprocess.Popen(["sh", "-c", "while :; do :; done"]) for _ in range(count)]


def main(argv: list[str]) -> None:
    vendor = _option(argv, "vendor", "natnet")
    rate_hz = float(_option(argv, "rate", "1000"))
    seconds = float(_option(argv, "seconds", "60"))
    busy = int(_option(argv, "busy", "2"))
    load_before = os.getloadavg()
    loops = _busy_loops(busy)
    try:
        serve = _serve_replayed if vendor == "natnet" else None
        results: dict[str, Any] = run_vendor(
            vendor, rate_hz, seconds, 4, passes=("whole",), serve=serve
        )
    finally:
        for loop in loops:
            loop.kill()
            loop.wait()
    load_after = os.getloadavg()
    whole = results["whole live path"]
    expected = 4 * rate_hz * seconds
    print(f"{vendor}: 4 sources at {rate_hz:g} Hz, {seconds:g} s, {busy} busy loops beside it\n")
    print("| frames received | of the emulators' schedule | frames/s | lost | CPU per frame (µs) "
          "| CPU share of a core | load average before → after (1 min) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    print(
        f"| {whole['frames']} | {100 * whole['frames'] / expected:.0f} % | {whole['fps']:.0f} | "
        f"{whole['lost']} | {whole['cpu_us_per_frame']:.1f} | {100 * whole['cpu_share']:.0f} % | "
        f"{load_before[0]:.1f} → {load_after[0]:.1f} |"
    )
    json.dump({"results": results, "load": [load_before, load_after]}, sys.stderr)
    sys.stderr.write("\n")


if __name__ == "__main__":
    main(sys.argv[1:])
