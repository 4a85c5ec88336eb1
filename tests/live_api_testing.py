"""The daemon's app served by a real uvicorn on a free loopback port, as ``mocapbench serve``
configures it (daemon/api/server.py), in a thread of the test process."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import uvicorn

from mocapbench.daemon.api import Daemon, create_app
from mocapbench.daemon.api.server import uvicorn_config
from mocapbench.daemon.emulated import free_port
from mocapbench.daemon.settings import (
    ApiSettings,
    Settings,
    SourceSettings,
    StorageSettings,
    TreadmillSettings,
)
from mocapbench.daemon.storage import Database

TOKEN = "a-test-token-of-enough-length"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def station_settings(tmp_path: Path, api: ApiSettings | None = None) -> Settings:
    """A station whose source nobody serves (the hub keeps retrying) and a ``sim`` belt."""
    return Settings(
        data_dir=tmp_path / "data",
        storage=StorageSettings(url=f"sqlite:///{tmp_path / 'api.db'}"),
        source=SourceSettings(
            name="natnet", options={"server": "127.0.0.1", "command_port": free_port()}
        ),
        treadmill=TreadmillSettings(driver="sim"),
        api=api or ApiSettings(),
    )


@dataclass
class LiveApi:
    url: str
    host: str
    port: int
    server: uvicorn.Server
    daemon: Daemon

    def connect(self, timeout_s: float = 10.0) -> socket.socket:
        return socket.create_connection((self.host, self.port), timeout=timeout_s)


@contextlib.contextmanager
def live_api(tmp_path: Path, api: ApiSettings | None = None) -> Iterator[LiveApi]:
    """uvicorn serving the app over a Daemon (its lifespan starts and stops the Daemon)."""
    settings = station_settings(tmp_path, api)
    db = Database.from_url(settings.storage.url)
    db.upgrade()
    daemon = Daemon(settings, db, token=TOKEN, lease_s=30.0, source_retry_s=0.5)
    port = free_port()
    config = uvicorn_config(
        create_app(daemon), settings.api, host="127.0.0.1", port=port, log_level="warning"
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 30
        while not server.started:
            assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
            time.sleep(0.05)
        yield LiveApi(f"http://127.0.0.1:{port}", "127.0.0.1", port, server, daemon)
    finally:
        server.should_exit = True
        thread.join(30)
        db.close()
