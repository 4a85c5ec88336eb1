"""The two processes of ``mocapbench serve``: the station and its HTTP API, linked over ZeroMQ.

The *station process* holds the :class:`~mocapbench.daemon.api.state.Daemon`: the source, the
treadmill, the session engine, its recorder. The *HTTP process* (worker.py) runs uvicorn with
the FastAPI app over a :class:`RemoteStation`. However many clients the API serves, their
requests cost the HTTP process's CPU and GIL, never the session's (docs/benchmarks.md).

Two loopback sockets, both bound by the station:

* commands: ROUTER (station) ← DEALER (HTTP), ``[request id, JSON {"secret", "method",
  "args"}]`` answered by ``[request id, JSON {"ok", "result" | "error" + "status",
  "snapshot"}]``; every command runs as a task of its own, so an abort never waits behind a
  slow start;
* live: PUB (station) → SUB (HTTP), ``[b"event", message]`` for every event the station's bus
  publishes (the message as events.py makes it, so its ``at`` is the station's) and
  ``[b"snapshot", document]`` every :data:`SNAPSHOT_S` (:meth:`Daemon.snapshot`: the active
  session and its progress, the source's health, the belt).

Commands never travel over PUB. The secret, made per run and handed to the HTTP process on its
standard input, keeps other local processes from commanding the station through this socket.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import itertools
import json
import logging
import time
from collections.abc import Awaitable, Callable
from typing import Any

import zmq
import zmq.asyncio

from mocapbench.motion import SOFTWARE_VERSION

from ..settings import Settings
from ..storage import Database
from .errors import ApiError, Unavailable, api_error
from .events import EventBus
from .security import ControlLease
from .state import Daemon, SessionHandle, StationView

logger = logging.getLogger(__name__)

SNAPSHOT_S = 0.1
#: a snapshot older than this: the station process is gone or hung (HTTP answers 503)
STALE_S = 3.0
CALL_TIMEOUT_S = 15.0
HIGH_WATER_MARK = 10_000
EVENT, SNAPSHOT = b"event", b"snapshot"


class StationServer:
    """The station side: answers commands for ``daemon`` and publishes its live view."""

    def __init__(self, daemon: Daemon, secret: str, host: str = "127.0.0.1") -> None:
        self.daemon = daemon
        self.secret = secret  # handed to the HTTP process only
        self._host = host
        self._context = zmq.asyncio.Context()
        self._commands: zmq.asyncio.Socket | None = None
        self._live: zmq.Socket[bytes] | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self.dropped = 0
        self.on_ready: Callable[[dict[str, Any]], None] | None = None
        self.commands_endpoint = ""
        self.events_endpoint = ""

    async def start(self) -> None:
        commands = self._context.socket(zmq.ROUTER)
        commands.setsockopt(zmq.LINGER, 0)
        commands.bind(f"tcp://{self._host}:0")
        # a plain socket: PUB never blocks (it drops at the high-water mark), so the bus's
        # relay can send from any callback on the loop
        live: zmq.Socket[bytes] = zmq.Context.instance().socket(zmq.PUB)
        live.setsockopt(zmq.LINGER, 0)
        live.setsockopt(zmq.SNDHWM, HIGH_WATER_MARK)
        live.bind(f"tcp://{self._host}:0")
        self._commands, self._live = commands, live
        self.commands_endpoint = commands.getsockopt_string(zmq.LAST_ENDPOINT)
        self.events_endpoint = live.getsockopt_string(zmq.LAST_ENDPOINT)
        self.daemon.bus.add_relay(lambda message: self._send(EVENT, message))
        for job in (self._serve_commands(), self._publish_snapshots()):
            self._spawn(job)
        logger.info("station link: commands %s, live %s", self.commands_endpoint,
                    self.events_endpoint)  # fmt: skip

    async def stop(self) -> None:
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._send(SNAPSHOT, self.daemon.snapshot())  # the last word: shutting down
        for socket in (self._commands, self._live):
            if socket is not None:
                socket.close(linger=0)
        self._context.term()

    def _spawn(self, job: Awaitable[None]) -> None:
        task = asyncio.ensure_future(job)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _send(self, topic: bytes, document: Any) -> None:
        if self._live is None or self._live.closed:
            return
        try:
            self._live.send_multipart([topic, json.dumps(document).encode()], flags=zmq.NOBLOCK)
        except zmq.Again:
            self.dropped += 1

    async def _publish_snapshots(self) -> None:
        while True:
            try:
                self._send(SNAPSHOT, self.daemon.snapshot())
            except Exception:  # a broken snapshot must not end the live view
                logger.exception("station link: snapshot failed")
            await asyncio.sleep(SNAPSHOT_S)

    async def _serve_commands(self) -> None:
        assert self._commands is not None
        while True:
            frames = await self._commands.recv_multipart()
            if len(frames) != 3:
                logger.warning("station link: a command of %d frames ignored", len(frames))
                continue
            self._spawn(self._answer(*frames))

    async def _answer(self, peer: bytes, request_id: bytes, body: bytes) -> None:
        reply = await self._dispatch(body)
        reply["snapshot"] = self.daemon.snapshot()
        assert self._commands is not None
        with contextlib.suppress(zmq.ZMQError):
            await self._commands.send_multipart([peer, request_id, json.dumps(reply).encode()])

    async def _dispatch(self, body: bytes) -> dict[str, Any]:
        try:
            request = json.loads(body)
            secret, method, args = request["secret"], request["method"], request["args"]
        except (ValueError, KeyError, TypeError):
            return {"ok": False, "error": "malformed command", "status": 400}
        if not (isinstance(secret, str) and hmac.compare_digest(secret, self.secret)):
            logger.warning("station link: a command with the wrong secret refused")
            return {"ok": False, "error": "wrong secret", "status": 403}
        try:
            result = await self._call(str(method), dict(args))
        except ApiError as exc:
            return {"ok": False, "error": str(exc), "status": exc.status}
        except Exception as exc:
            logger.exception("station link: %s failed", method)
            return {"ok": False, "error": f"internal error: {exc}", "status": 500}
        return {"ok": True, "result": result}

    async def _call(self, method: str, args: dict[str, Any]) -> Any:
        daemon = self.daemon
        if method == "snapshot":
            return None
        if method == "api_ready":
            if self.on_ready is not None:
                self.on_ready(args)
            return None
        if method == "create_session":
            ref = await daemon.create_session(
                args["subject"], args["operator"], args.get("system"), args.get("protocol")
            )
        elif method == "abort_session":
            ref = await daemon.abort_session(int(args["session_id"]), str(args["reason"]))
        elif method in ("start_session", "confirm_session", "pause_session", "resume_session"):
            ref = await getattr(daemon, method)(int(args["session_id"]))
        elif method == "reset_treadmill":
            return await daemon.reset_treadmill()
        else:
            raise ApiError(f"unknown command {method!r}", 400)
        return {"id": ref.id, "state": ref.state}


class RemoteStation(StationView):
    """The HTTP side: the station's live view from its snapshots and events, its actions as
    commands; the stored part read from the database directly."""

    def __init__(
        self,
        settings: Settings,
        database: Database,
        *,
        token: str | None,
        commands_endpoint: str,
        events_endpoint: str,
        secret: str,
        lease_s: float = 10.0,
        call_timeout_s: float = CALL_TIMEOUT_S,
        stale_s: float = STALE_S,
    ) -> None:
        self.settings = settings
        self.db = database
        self.token = token
        self.version = SOFTWARE_VERSION
        self.control = ControlLease(lease_s)
        self.bus = EventBus()
        self._commands_endpoint = commands_endpoint
        self._events_endpoint = events_endpoint
        self._secret = secret
        self._call_timeout_s = call_timeout_s
        self._stale_s = stale_s
        self._context = zmq.asyncio.Context()
        self._dealer: zmq.asyncio.Socket | None = None
        self._sub: zmq.asyncio.Socket | None = None
        self._pending: dict[bytes, asyncio.Future[dict[str, Any]]] = {}
        self._ids = itertools.count(1)
        self._tasks: list[asyncio.Task[None]] = []
        self._snapshot: dict[str, Any] = {}
        self._snapshot_at = 0.0
        self._live_joined = asyncio.Event()

    # -- lifecycle ------------------------------------------------------------------------

    async def start(self) -> None:
        dealer = self._context.socket(zmq.DEALER)
        dealer.setsockopt(zmq.LINGER, 0)
        dealer.connect(self._commands_endpoint)
        sub = self._context.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.RCVHWM, HIGH_WATER_MARK)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.connect(self._events_endpoint)
        self._dealer, self._sub = dealer, sub
        self._tasks = [
            asyncio.create_task(self._receive_replies(), name="station-replies"),
            asyncio.create_task(self._receive_live(), name="station-live"),
        ]
        await self._call("snapshot")  # the secret is right and the station answers
        try:  # and the live stream flows: no event of the station is lost from now on
            await asyncio.wait_for(self._live_joined.wait(), self._call_timeout_s)
        except TimeoutError:
            raise Unavailable("no live messages from the station process") from None

    async def stop(self, reason: str = "daemon shutting down") -> None:
        self.bus.close()
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        for socket in (self._dealer, self._sub):
            if socket is not None:
                socket.close(linger=0)
        self._context.term()

    async def announce_ready(self, url: str) -> None:
        """Tell the station process that the HTTP API answers at ``url``."""
        await self._call("api_ready", url=url)

    # -- commands -------------------------------------------------------------------------

    async def _call(self, method: str, **args: Any) -> Any:
        assert self._dealer is not None, "RemoteStation.start() first"
        request_id = str(next(self._ids)).encode()
        future: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._pending[request_id] = future
        body = json.dumps({"secret": self._secret, "method": method, "args": args})
        try:
            await self._dealer.send_multipart([request_id, body.encode()])
            reply = await asyncio.wait_for(future, self._call_timeout_s)
        except TimeoutError:
            raise Unavailable(
                f"the station process did not answer {method} within {self._call_timeout_s:g} s"
            ) from None
        finally:
            self._pending.pop(request_id, None)
        self._take_snapshot(reply.get("snapshot"))
        if not reply.get("ok"):
            raise api_error(str(reply.get("error", "station error")), int(reply.get("status", 500)))
        return reply.get("result")

    async def _action(self, method: str, **args: Any) -> SessionHandle:
        result = await self._call(method, **args)
        return SessionHandle(int(result["id"]), str(result["state"]))

    async def create_session(
        self, subject: str, operator: str, system: str | None, protocol: str | None
    ) -> SessionHandle:
        return await self._action(
            "create_session", subject=subject, operator=operator, system=system, protocol=protocol
        )

    async def start_session(self, session_id: int) -> SessionHandle:
        return await self._action("start_session", session_id=session_id)

    async def confirm_session(self, session_id: int) -> SessionHandle:
        return await self._action("confirm_session", session_id=session_id)

    async def reset_treadmill(self) -> dict[str, Any]:
        return dict(await self._call("reset_treadmill"))

    async def pause_session(self, session_id: int) -> SessionHandle:
        return await self._action("pause_session", session_id=session_id)

    async def resume_session(self, session_id: int) -> SessionHandle:
        return await self._action("resume_session", session_id=session_id)

    async def abort_session(self, session_id: int, reason: str) -> SessionHandle:
        return await self._action("abort_session", session_id=session_id, reason=reason)

    # -- the live view --------------------------------------------------------------------

    def ensure_alive(self) -> None:
        age = time.monotonic() - self._snapshot_at
        if age > self._stale_s:
            raise Unavailable(f"the station process has not answered for {age:.1f} s")

    def active_id(self) -> int | None:
        active = self._snapshot.get("active")
        return int(active["id"]) if active else None

    def live_progress(self, session_id: int) -> dict[str, Any] | None:
        if self.active_id() != session_id:
            return None
        live = self._snapshot.get("live")
        return dict(live) if live else None

    def sources(self) -> list[dict[str, Any]]:
        return list(self._snapshot.get("sources") or [])

    def treadmill_status(self) -> dict[str, Any]:
        # the control lease lives here, where the clients are
        return {**(self._snapshot.get("treadmill") or {}), "controller": self.control.holder}

    def _take_snapshot(self, snapshot: Any) -> None:
        if not isinstance(snapshot, dict):
            return
        self._snapshot, self._snapshot_at = snapshot, time.monotonic()
        if snapshot.get("shutting_down"):
            self.bus.close()  # the event streams end as the station's do

    async def _receive_live(self) -> None:
        assert self._sub is not None
        while True:
            frames = await self._sub.recv_multipart()
            try:
                topic, document = frames[0], json.loads(frames[1])
            except (IndexError, ValueError):
                logger.warning("station link: a malformed live message skipped")
                continue
            self._live_joined.set()
            if topic == EVENT:
                self.bus.deliver(document)
            elif topic == SNAPSHOT:
                self._take_snapshot(document)

    async def _receive_replies(self) -> None:
        assert self._dealer is not None
        while True:
            frames = await self._dealer.recv_multipart()
            if len(frames) != 2:
                continue
            future = self._pending.get(frames[0])
            if future is not None and not future.done():
                try:
                    future.set_result(json.loads(frames[1]))
                except ValueError:
                    future.set_exception(Unavailable("the station process sent a malformed reply"))
