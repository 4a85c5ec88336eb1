"""``mocapbench serve``: the long-running daemon (the station, its sessions and the HTTP API).

Two processes. This one, the station, keeps the configured source open and the treadmill
connected (never started on connect), and runs the sessions; its child serves the FastAPI app
of daemon/api/ with uvicorn (daemon/api/worker.py), linked to it over loopback ZeroMQ
(daemon/api/station_link.py): no HTTP request runs on the session's loop or takes its GIL,
and the HTTP process can fail without the session noticing. SIGTERM or Ctrl-C
aborts an active session at once (belt ``stop(success=False)``), stops the HTTP process, waits
until the session's recordings are closed and its state is in the database, then exits 0.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import secrets
import signal
import sys
from collections.abc import AsyncIterator
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Annotated, Any

import typer

from mocapbench.daemon.cli import app, err_console
from mocapbench.daemon.cli.session_commands import ConfigOpt, _settings, open_database
from mocapbench.motion import MocapbenchError

if TYPE_CHECKING:
    from mocapbench.daemon.api import Daemon
    from mocapbench.daemon.api.station_link import StationServer

logger = logging.getLogger(__name__)

DEFAULT_PORT = 8765
#: the HTTP process yields the CPU to the station process (the session's timing comes first)
API_NICE = 5


@app.command()
def serve(
    config: ConfigOpt = None,
    host: Annotated[
        str, typer.Option("--host", help="Address to bind (loopback unless --allow-remote).")
    ] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", help="TCP port of the HTTP API.")] = DEFAULT_PORT,
    allow_remote: Annotated[
        bool,
        typer.Option(
            "--allow-remote",
            help="Allow a non-loopback --host (needs an existing token file; put TLS in front).",
        ),
    ] = False,
    lease_s: Annotated[
        float, typer.Option("--lease-s", help="Seconds a control lease lasts without renewal.")
    ] = 10.0,
    create_token: Annotated[
        bool,
        typer.Option("--create-token", help="Only create the API token file (if missing), exit."),
    ] = False,
    publish: Annotated[
        str | None,
        typer.Option(
            "--publish",
            help="ZeroMQ endpoint for the station's frames and events (default: "
            "bus.serve_publish, loopback; 'off' publishes nothing).",
        ),
    ] = None,
    lsl: Annotated[
        bool,
        typer.Option(
            "--lsl", help="Also publish the source and the session events as LSL streams."
        ),
    ] = False,
    single_process: Annotated[
        bool,
        typer.Option(
            "--single-process",
            help="Serve the API from the station's own process (debugging; HTTP load then "
            "slows sessions down, see docs/benchmarks.md).",
        ),
    ] = False,
) -> None:
    """Run the station daemon: sessions, live events and results over HTTP (/api/v1)."""
    from mocapbench.daemon.api.security import ensure_token, is_loopback, read_token, token_path

    settings = _settings(config)
    if publish is not None:
        endpoint = "" if publish.lower() in ("", "off") else publish
        settings = settings.model_copy(
            update={"bus": settings.bus.model_copy(update={"serve_publish": endpoint})}
        )
    if lsl:
        settings = settings.model_copy(
            update={"bus": settings.bus.model_copy(update={"lsl": True})}
        )
    path = token_path(settings.data_dir)
    if create_token:
        _, created = ensure_token(path)
        if created:
            _announce(path, read_token(path))
        else:
            err_console.print(f"API token file {path} exists; left as it is")
        return
    if not lease_s > 0:
        raise MocapbenchError("--lease-s must be positive")
    if not 0 < port < 65536:
        raise MocapbenchError(f"--port {port} is not a TCP port")
    if is_loopback(host):
        token, created = ensure_token(path)
        if created:
            _announce(path, token)
    else:
        if not allow_remote:
            raise MocapbenchError(
                f"--host {host} is reachable from other machines: pass --allow-remote to serve "
                "them (every client then needs the API token)"
            )
        token = read_token(path)  # never generated for a remote bind: refuse without one
        settings = _accept_bind_address(settings, host)
    db = open_database(settings)
    try:
        serve_with = _serve_single_process if single_process else _serve
        asyncio.run(serve_with(settings, db, token, host, port, lease_s))
    finally:
        db.close()


def _accept_bind_address(settings: Any, host: str) -> Any:
    """Clients of a remote bind call the daemon by the address it binds (a DNS-rebinding page
    cannot make a browser send an IP address as its Host); a wildcard names no host."""
    if host in ("0.0.0.0", "::", "") or host in settings.api.allowed_hosts:
        return settings
    api = settings.api.model_copy(update={"allowed_hosts": [*settings.api.allowed_hosts, host]})
    return settings.model_copy(update={"api": api})


def _announce(path: Path, token: str) -> None:
    err_console.print(
        f"API token (shown this once; kept in {path}, mode 0600): [bold]{token}[/]",
        highlight=False,
    )


async def _serve(settings: Any, db: Any, token: str, host: str, port: int, lease_s: float) -> None:
    from mocapbench.daemon.api import Daemon
    from mocapbench.daemon.api.station_link import StationServer

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    daemon = Daemon(settings, db, token=token, lease_s=lease_s)

    def on_signal(sig: signal.Signals) -> None:
        if stop.is_set() and sig == signal.SIGINT:
            logger.warning("second Ctrl-C: exiting now (the belt was stopped already)")
            raise SystemExit(1)
        stop.set()
        daemon.begin_shutdown(f"daemon stopped ({sig.name})")  # the belt stops at once

    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError):  # Windows: Ctrl-C as KeyboardInterrupt
            loop.add_signal_handler(sig, on_signal, sig)
    await daemon.start()
    link = StationServer(daemon, secrets.token_urlsafe(32))
    await link.start()
    api = ApiProcess(settings, token, host, port, lease_s, link)
    try:
        async with republishing(daemon):
            await api.run_until(stop)
    finally:
        daemon.begin_shutdown()
        await api.stop()
        await daemon.stop()  # waits for the session's recordings and database rows
        await link.stop()


@contextlib.asynccontextmanager
async def republishing(daemon: Daemon) -> AsyncIterator[None]:
    """The station's frames and events on the ZeroMQ bus while serving (bus.serve_publish),
    and on LSL with bus.lsl."""
    from mocapbench.daemon.api.republish import StationRepublisher
    from mocapbench.daemon.lsl_publisher import bus_publisher

    bus = daemon.settings.bus
    if not bus.serve_publish and not bus.lsl:
        yield
        return
    publisher = bus_publisher(bus.serve_publish, bus.hwm, bus.lsl)
    republisher = StationRepublisher(daemon, publisher, status_every_s=bus.status_every_s)
    republisher.start()
    try:
        yield
    finally:
        await republisher.stop()


class ApiProcess:
    """The HTTP process (daemon/api/worker.py), restarted when it dies while the station runs.

    A session does not depend on it: the station process aborts nothing when the API goes away
    (the operator's Stop is back within a second, the device watchdog and e-stop stay armed).
    """

    RESTART_S = 1.0

    def __init__(
        self,
        settings: Any,
        token: str,
        host: str,
        port: int,
        lease_s: float,
        link: StationServer,
    ) -> None:
        self.config = {
            "settings": settings.model_dump(mode="json"),
            "token": token,
            "host": host,
            "port": port,
            "lease_s": lease_s,
            "commands": link.commands_endpoint,
            "events": link.events_endpoint,
            "secret": link.secret,
            "parent": os.getpid(),
            "log_level": settings.log_level,
            "nice": API_NICE,
        }
        self.url = f"http://{host}:{port}"
        self.ready = asyncio.Event()
        link.on_ready = lambda _args: self.ready.set()
        self.process: asyncio.subprocess.Process | None = None

    async def _spawn(self) -> asyncio.subprocess.Process:
        self.ready.clear()
        process = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "mocapbench.daemon.api.worker", stdin=asyncio.subprocess.PIPE
        )
        assert process.stdin is not None
        process.stdin.write(json.dumps(self.config).encode())
        await process.stdin.drain()
        process.stdin.close()
        self.process = process
        return process

    async def run_until(self, stop: asyncio.Event) -> None:
        """Serve until ``stop``; an API that never started ends ``serve`` with an error."""
        started_once = False
        while not stop.is_set():
            process = await self._spawn()
            exited = asyncio.ensure_future(process.wait())
            ready = asyncio.ensure_future(self.ready.wait())
            stopping = asyncio.ensure_future(stop.wait())
            await asyncio.wait({exited, ready, stopping}, return_when=asyncio.FIRST_COMPLETED)
            if ready.done():
                if not started_once:
                    logger.info("mocapbench serve: the API answers at %s", self.url)
                started_once = True
                await asyncio.wait({exited, stopping}, return_when=asyncio.FIRST_COMPLETED)
            for waiter in (ready, stopping):
                waiter.cancel()
            if stop.is_set():
                exited.cancel()
                return
            if not started_once:
                raise MocapbenchError(
                    f"the HTTP API did not start on {self.url} (see the log above)"
                )
            logger.error(
                "the HTTP API process ended (exit %s) while the station runs: restarting it",
                process.returncode,
            )
            await asyncio.sleep(self.RESTART_S)

    async def stop(self) -> None:
        process = self.process
        if process is None or process.returncode is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            process.terminate()
        try:
            await asyncio.wait_for(process.wait(), 8.0)
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                process.kill()
            await process.wait()


async def _serve_single_process(
    settings: Any, db: Any, token: str, host: str, port: int, lease_s: float
) -> None:
    """The API and the station in one process and one loop (``--single-process``)."""
    from mocapbench.daemon.api import Daemon, create_app
    from mocapbench.daemon.api.server import uvicorn_config

    daemon = Daemon(settings, db, token=token, lease_s=lease_s)
    config = uvicorn_config(
        create_app(daemon),
        settings.api,
        host=host,
        port=port,
        log_level=settings.log_level.lower(),
        timeout_graceful_shutdown=3,
    )
    server = DaemonServer(config, daemon, asyncio.get_running_loop())
    async with republishing(daemon):
        await server.serve()
    if server.lifespan_failed:
        raise MocapbenchError("the daemon did not start (see the log above)")


class DaemonServer:
    """uvicorn's server, whose exit signal first aborts the active session.

    The first SIGTERM/SIGINT aborts the session at once (the belt stops), closes the event
    streams, then lets uvicorn shut down (the app's lifespan waits for the session's
    recordings and database rows). The process exits 0 after a clean shutdown.
    """

    def __init__(self, config: Any, daemon: Daemon, loop: asyncio.AbstractEventLoop) -> None:
        import uvicorn

        outer = self

        class _Server(uvicorn.Server):
            def handle_exit(self, sig: int, frame: FrameType | None) -> None:
                outer.on_signal(sig)
                if self.should_exit and sig == signal.SIGINT:
                    self.force_exit = True
                else:
                    self.should_exit = True

        self.daemon = daemon
        self.loop = loop
        self.server = _Server(config)

    @property
    def lifespan_failed(self) -> bool:
        return bool(self.server.started is False and not self.server.should_exit)

    def on_signal(self, sig: int) -> None:
        name = signal.Signals(sig).name
        self.loop.call_soon_threadsafe(self.daemon.begin_shutdown, f"daemon stopped ({name})")

    async def serve(self) -> None:
        await self.server.serve()
