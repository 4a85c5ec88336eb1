"""The HTTP process of ``mocapbench serve`` (``python -m mocapbench.daemon.api.worker``).

Started by the station process (serve_commands.py), which writes one JSON document on this
process's standard input: the settings, the API token, the HTTP host and port, the lease time,
the station link's endpoints and secret, and a ``nice`` increment (the session's timing comes
before HTTP latency when both want the CPU). Exits when uvicorn does (SIGTERM, SIGINT), and on
its own when the station process is gone.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import sys
from typing import Any

logger = logging.getLogger(__name__)

ORPHAN_CHECK_S = 0.5


def _config() -> dict[str, Any]:
    try:
        config = json.loads(sys.stdin.read())
    except ValueError as exc:
        raise SystemExit(f"mocapbench HTTP worker: no configuration on stdin ({exc})") from None
    if not isinstance(config, dict):
        raise SystemExit("mocapbench HTTP worker: the configuration is not a JSON object")
    return config


async def _watch_parent(parent: int, server: Any) -> None:
    """Exit with the station process: a worker left behind would hold the port."""
    while not server.should_exit:
        await asyncio.sleep(ORPHAN_CHECK_S)
        if os.getppid() != parent:
            logger.error("the station process is gone: the HTTP API stops")
            server.should_exit = True


async def _announce_when_started(server: Any, station: Any, url: str) -> None:
    while not server.started:
        if server.should_exit:
            return
        await asyncio.sleep(0.05)
    await station.announce_ready(url)


async def serve(config: dict[str, Any]) -> None:
    import uvicorn

    from ..settings import Settings
    from ..storage import Database
    from .app import create_app
    from .server import uvicorn_config
    from .station_link import RemoteStation

    settings = Settings(**config["settings"])
    database = Database.from_url(settings.storage.url)
    station = RemoteStation(
        settings,
        database,
        token=config["token"],
        commands_endpoint=config["commands"],
        events_endpoint=config["events"],
        secret=config["secret"],
        lease_s=float(config["lease_s"]),
    )
    server = uvicorn.Server(
        # api.keep_alive_s is 30 s by default: the process runs at a lower priority, and a
        # keep-alive timer that fires while it waits for the CPU would close a connection a
        # client is about to reuse
        uvicorn_config(
            create_app(station),
            settings.api,
            host=config["host"],
            port=int(config["port"]),
            log_level=settings.log_level.lower(),
            timeout_graceful_shutdown=3,
        )
    )
    url = f"http://{config['host']}:{config['port']}"
    helpers = [
        asyncio.create_task(_watch_parent(int(config["parent"]), server)),
        asyncio.create_task(_announce_when_started(server, station, url)),
    ]
    try:
        await server.serve()
    finally:
        for task in helpers:
            task.cancel()
        await asyncio.gather(*helpers, return_exceptions=True)
        database.close()
    if not server.started:
        raise SystemExit(1)


def main() -> None:
    config = _config()
    logging.basicConfig(
        level=config.get("log_level", "INFO"),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    with contextlib.suppress(OSError, AttributeError):  # not on every platform
        os.nice(int(config.get("nice", 0)))
    asyncio.run(serve(config))


if __name__ == "__main__":
    main()
