"""The two halves of ``mocapbench serve`` in one test process: the Daemon and its StationServer
on an asyncio loop in a thread of their own (standing in for the station process), and the
RemoteStation an HTTP process would use, linked through the real loopback ZeroMQ sockets."""

from __future__ import annotations

import asyncio
import secrets
import threading
from collections.abc import Coroutine
from typing import Any

from mocapbench.daemon.api import Daemon
from mocapbench.daemon.api.station_link import RemoteStation, StationServer
from mocapbench.daemon.storage import Database


class LinkedStation:
    """The Daemon and its StationServer on a loop in a thread of their own, as in serve's
    station process; :meth:`start` gives the RemoteStation an HTTP process would use."""

    def __init__(self, daemon: Daemon) -> None:
        self.daemon = daemon
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.server = StationServer(daemon, secrets.token_urlsafe(16))

    def run(self, work: Coroutine[object, object, object]) -> object:
        return asyncio.run_coroutine_threadsafe(work, self.loop).result(30)

    def start(self, **options: Any) -> RemoteStation:
        """Start the station; the RemoteStation (not started) with ``options`` over the
        defaults (another ``secret``, ``call_timeout_s``, ...)."""
        self.thread.start()
        self.run(self.daemon.start())
        self.run(self.server.start())
        settings = self.daemon.settings
        arguments: dict[str, Any] = {
            "token": self.daemon.token,
            "commands_endpoint": self.server.commands_endpoint,
            "events_endpoint": self.server.events_endpoint,
            "secret": self.server.secret,
            "lease_s": self.daemon.control.duration_s,
            **options,
        }
        return RemoteStation(settings, Database.from_url(settings.storage.url), **arguments)

    def stop(self) -> None:
        if not self.thread.is_alive():
            return
        self.run(self.daemon.stop())
        self.run(self.server.stop())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
