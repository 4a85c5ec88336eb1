"""GET /sources' "connected" follows the frames, not the socket (issue 14 item 4): a source
that is open but has delivered nothing for a while is not connected."""

from __future__ import annotations

import asyncio
import itertools
import socket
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
