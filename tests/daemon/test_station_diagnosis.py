"""GET /api/v1/sources/diagnosis beside a station streaming A.R.T. DTrack without a controller
address: DTrack pushes its datagrams, so the server is known only as their sender; the
diagnosis takes it from the station's source and can be green (issue 19)."""

from __future__ import annotations

import asyncio
from typing import Any

from mocapbench.daemon.api.hub import SourceHub
from mocapbench.daemon.diagnosis import station_diagnosis
from mocapbench.daemon.emulated import emulated_mocap, walker_frames
from mocapbench.daemon.hardware import open_mocap_source
from mocapbench.daemon.settings import Settings


def test_a_push_stream_without_a_server_address_is_diagnosed_from_its_datagrams() -> None:
    async def scenario() -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
        skeleton, frames = walker_frames("art", lambda: 4.0, 100.0)
        async with emulated_mocap("dtrack", skeleton, frames, rate_hz=100.0) as mocap:
            assert "controller" not in mocap.settings.options
            # DTrack does not announce its rate: a lab profile names it
            options = {**mocap.settings.options, "rate_hz": 100.0}
            source = mocap.settings.model_copy(update={"options": options})
            settings = Settings().model_copy(update={"source": source})
            hub = SourceHub("dtrack", lambda: open_mocap_source(source))
            hub.start()
            try:
                silent = await station_diagnosis(settings, [])  # the station heard nothing yet
                for _ in range(100):
                    await asyncio.sleep(0.1)
                    status = hub.status()
                    if status["connected"] and (status["health"] or {}).get("frames", 0) > 200:
                        break
                status = hub.status()
                return silent, status, await station_diagnosis(settings, [status])
            finally:
                await hub.stop()

    silent, status, answer = asyncio.run(scenario())
    assert status["sender"] == "127.0.0.1"
    before = {step["key"]: step for step in silent["steps"]}
    assert before["route"]["ok"] is None and "controller=HOST" in before["route"]["fix"]
    steps = {step["key"]: step for step in answer["steps"]}
    assert steps["route"]["ok"] is True, steps["route"]
    assert "sender of the station's datagrams" in steps["route"]["detail"]
    assert steps["subnet"]["ok"] is True and steps["stream"]["ok"] is True
    assert answer["ok"] is True, [s for s in answer["steps"] if s["ok"] is not True]
