"""``mocapbench serve``: the long-running daemon (the station, its sessions and the HTTP API).

One asyncio process: uvicorn serving the FastAPI app of daemon/api/, the configured source
kept open, the treadmill connected (never started on connect). SIGTERM or Ctrl-C aborts an
active session (belt ``stop(success=False)``), waits until its recordings are closed and its
state is in the database, then exits.
"""

from __future__ import annotations

import asyncio
import logging
import signal
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Annotated, Any

import typer

from mocapbench.daemon.cli import app, err_console
from mocapbench.daemon.cli.session_commands import ConfigOpt, _settings, open_database
from mocapbench.motion import MocapbenchError

if TYPE_CHECKING:
    from mocapbench.daemon.api import Daemon

logger = logging.getLogger(__name__)

DEFAULT_PORT = 8765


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
) -> None:
    """Run the station daemon: sessions, live events and results over HTTP (/api/v1)."""
    from mocapbench.daemon.api.security import ensure_token, is_loopback, read_token, token_path

    settings = _settings(config)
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
    db = open_database(settings)
    try:
        asyncio.run(_serve(settings, db, token, host, port, lease_s))
    finally:
        db.close()


def _announce(path: Path, token: str) -> None:
    err_console.print(
        f"API token (shown this once; kept in {path}, mode 0600): [bold]{token}[/]",
        highlight=False,
    )


async def _serve(settings: Any, db: Any, token: str, host: str, port: int, lease_s: float) -> None:
    import uvicorn

    from mocapbench.daemon.api import Daemon, create_app

    daemon = Daemon(settings, db, token=token, lease_s=lease_s)
    config = uvicorn.Config(
        create_app(daemon),
        host=host,
        port=port,
        log_level=settings.log_level.lower(),
        timeout_graceful_shutdown=3,
        ws="websockets",
        lifespan="on",
    )
    server = DaemonServer(config, daemon, asyncio.get_running_loop())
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
