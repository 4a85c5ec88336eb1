"""GET /sources' "connected" follows the frames, not the socket (issue 14 item 4): a source
that is open but has delivered nothing for a while is not connected."""

from __future__ import annotations

import asyncio
import itertools
import socket
from dataclasses import replace
from datetime import datetime

from dtrack_motion import swinging_frames

from mocapbench.adapters.mocap.dtrack import DTrackEmulator, DTrackSource, load_body
from mocapbench.daemon.api.hub import SourceHub
from mocapbench.daemon.emulated import free_port

BODY = load_body()


def test_connected_goes_false_when_the_last_frame_is_old_and_true_again_with_frames() -> None:
    port = free_port(socket.SOCK_DGRAM)
    poses = list(itertools.islice(swinging_frames(BODY.skeleton), 25))

    async def stream(frames: int) -> None:
        emulator = DTrackEmulator(("127.0.0.1", port), BODY, itertools.cycle(poses), rate_hz=200)
        await emulator.run(max_frames=frames)

    async def main() -> list[dict[str, object]]:
        hub = SourceHub("dtrack", lambda: DTrackSource(f"udp://127.0.0.1:{port}", rate_hz=200))
        hub.stale_after_s = 0.5
        hub.start()
        seen = []
        try:
            await asyncio.sleep(0.3)  # the socket is open, nothing came yet
            seen.append(hub.status())
            await stream(100)
            seen.append(hub.status())
            await asyncio.sleep(1.0)  # the sender stopped: the last frame grows old
            seen.append(hub.status())
            await stream(100)
            seen.append(hub.status())
        finally:
            await hub.stop()
        return seen

    before, streaming, quiet, again = asyncio.run(main())
    assert before["connected"] is False and before["open"] is True
    assert streaming["connected"] is True
    assert quiet["connected"] is False and quiet["open"] is True
    assert datetime.fromisoformat(str(streaming["last_frame_at"])).tzinfo is not None
    health = quiet["health"]
    assert isinstance(health, dict) and health["silent_s"] >= 0.5
    assert again["connected"] is True  # a restarted sender (numbers from 1 again)
    assert again["health"]["segments"] == 2  # type: ignore[index]


def test_the_hub_judges_the_coordinates_of_its_newest_frames() -> None:
    """The walker as A.R.T. streams it is green; the same walker in centimetres is red on
    units (what the pre-flight list then shows with its fix)."""
    from mocapbench.adapters.mocap.dtrack.body import body_for_skeleton
    from mocapbench.daemon.emulated import walker_frames

    async def coordinates(scale: float) -> list[dict[str, object]] | None:
        port = free_port(socket.SOCK_DGRAM)
        skeleton, frames = walker_frames("art", lambda: 0.0, 100.0)
        body = body_for_skeleton(skeleton)
        scaled = (replace(f, position=f.position * scale) for f in frames)
        emulator = DTrackEmulator(("127.0.0.1", port), body, scaled, rate_hz=100.0)
        hub = SourceHub(
            "dtrack", lambda: DTrackSource(f"udp://127.0.0.1:{port}", body=body, rate_hz=100)
        )
        hub.start()
        try:
            await asyncio.sleep(0.3)
            await emulator.run(max_frames=100)
            for _ in range(100):  # judged in a worker thread
                verdict = hub.coordinates()
                if verdict is not None:
                    return verdict
                await asyncio.sleep(0.1)
            return None
        finally:
            await hub.stop()

    clean = asyncio.run(coordinates(1.0))
    assert clean is not None and all(item["ok"] is True for item in clean), clean
    centimetres = asyncio.run(coordinates(100.0))
    assert centimetres is not None
    red = [item["key"] for item in centimetres if item["ok"] is False]
    assert red == ["units"]


def test_what_the_source_notes_reaches_the_session_reading_the_hub() -> None:
    """A source's own notes (reconnected, another server version) reach the consumer of each
    view, as the engine's journal is told on the terminal."""
    port = free_port(socket.SOCK_DGRAM)

    async def main() -> tuple[list[str], list[str]]:
        hub = SourceHub("dtrack", lambda: DTrackSource(f"udp://127.0.0.1:{port}", rate_hz=200))
        hub.start()
        attached: list[str] = []
        left: list[str] = []
        try:
            while hub.source is None:
                await asyncio.sleep(0.01)
            async with hub.view() as view:
                view.on_note = attached.append
                hub.source.note("the server restarted its frame numbering")
            other = hub.view()
            other.on_note = left.append  # never attached: told nothing
            hub.source.note("after the session")
        finally:
            await hub.stop()
        return attached, left

    attached, left = asyncio.run(main())
    assert attached == ["the server restarted its frame numbering"]
    assert left == []
