"""The HTTP API of the daemon (FastAPI, versioned under /api/v1; README "The daemon and its
HTTP API"). Read-only endpoints are open; every mutating one needs the bearer token, and the
session actions that move the belt need the control lease as well.
"""

from __future__ import annotations

import asyncio
import importlib
import importlib.resources
import json
import logging
import time
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from datetime import UTC, datetime
from typing import Annotated, Any, Literal, TypeVar

from fastapi import (
    APIRouter,
    Depends,
    FastAPI,
    Header,
    Query,
    Request,
    WebSocket,
    WebSocketDisconnect,
)
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse, Response, StreamingResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool

from mocapbench.motion import MocapbenchError
from mocapbench.motion.jsonable import to_jsonable

from ..storage.database import SUBJECT_CODE
from .errors import ApiError, NotFound
from .events import KINDS
from .guard import HostPolicy, RequestGuard
from .security import FailedTokens, LeaseConflict, client_key, token_matches
from .state import SessionHandle, StationView

logger = logging.getLogger(__name__)

PREFIX = "/api/v1"
LEASE_HEADER = "X-Control-Lease"
#: text without control characters (a NUL cannot be stored by PostgreSQL, a newline not logged)
PLAIN = r"^[^\x00-\x1f\x7f]*$"
#: the storage's rule for a pseudonymous subject code, checked here to answer 422 (not 503)
SUBJECT = f"^{SUBJECT_CODE.pattern}$"
MAX_SESSION_ID = 2**31 - 1  # an INTEGER column
FIGURES = ("pca", "entropy", "durations")
SSE_KEEPALIVE_S = 15.0
#: how old the stored part of GET /sessions/{id} may be (the live part is always current)
DETAIL_TTL_S = 0.5
T = TypeVar("T")

# -- request and response bodies -------------------------------------------------------------


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ControlRequest(Strict):
    client: str = Field(min_length=1, max_length=100, pattern=PLAIN, examples=["web page"])


class LeaseOut(BaseModel):
    lease: str
    client: str
    expires_s: float


class ControlOut(BaseModel):
    controller: str | None
    expires_s: float


class SessionCreate(Strict):
    subject: str = Field(min_length=1, max_length=64, pattern=SUBJECT, examples=["S01"])
    operator: str = Field(min_length=1, max_length=100, pattern=PLAIN, examples=["operator"])
    system: str | None = Field(default=None, min_length=1, max_length=200, pattern=PLAIN)
    protocol: str | None = Field(default=None, min_length=1, max_length=200, pattern=PLAIN)


class AbortRequest(Strict):
    reason: str | None = Field(default=None, max_length=500, pattern=PLAIN)


class SessionStateOut(BaseModel):
    id: int
    state: str


class HealthOut(BaseModel):
    status: Literal["ok"]
    version: str
    session: int | None
    station: str


class StageOut(BaseModel):
    name: str
    speed_kmh: float
    steps: int
    warmup_steps: int
    settle: dict[str, float]


class ProtocolOut(BaseModel):
    name: str
    description: str
    ramp: dict[str, float]
    stages: list[StageOut]


class SourceOut(BaseModel):
    name: str
    connected: bool
    error: str | None
    #: the host the newest datagram came from (UDP sources; None: none yet, or not UDP)
    sender: str | None = None
    skeleton: dict[str, Any] | None
    health: dict[str, Any] | None
    #: the coordinate and anatomy checks of the newest frames (None: not judged yet)
    coordinates: list[dict[str, Any]] | None = None


class TreadmillOut(BaseModel):
    driver: str
    connected: bool
    #: the last reading; "unknown" once it is older than a few seconds or the drive is gone
    state: str
    #: seconds since the belt was last read back (None: never)
    status_age_s: float | None
    actual_kmh: float | None
    target_kmh: float | None
    commanded_kmh: float | None
    watchdog_armed: bool | None
    latched: str | None
    max_kmh: float | None
    error: str | None
    controller: str | None


SessionId = Annotated[int, PathParam(ge=1, le=MAX_SESSION_ID, description="Session id")]
SessionRef = Annotated[int, Field(ge=1, le=MAX_SESSION_ID)]
#: score sets to report instead of each session's newest live one (ids, one per session)
ScoreSetQuery = Annotated[list[SessionRef] | None, Query(max_length=20)]
#: score the recordings again and say whether that reproduces the stored sets
VerifyQuery = Annotated[bool, Query()]
Filter = Annotated[str | None, Query(min_length=1, max_length=200, pattern=PLAIN)]
ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"description": "No bearer token"},
    403: {"description": "Wrong bearer token"},
    409: {"description": "Conflict (control lease, session state)"},
}

# -- dependencies ------------------------------------------------------------------------------

bearer = HTTPBearer(auto_error=False, description="The token in <data_dir>/api-token")


async def daemon_of(request: Request) -> StationView:
    daemon: StationView = request.app.state.daemon
    return daemon


class TooManyFailures(ApiError):
    """429: this client address gave too many wrong tokens lately."""

    status = 429

    def __init__(self, retry_after_s: float) -> None:
        self.retry_after_s = max(1, round(retry_after_s + 0.5))
        super().__init__(
            f"too many wrong tokens from this address: retry in {self.retry_after_s} s"
        )


async def require_token(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
) -> None:
    daemon = await daemon_of(request)
    failures: FailedTokens = request.app.state.failed_tokens
    address = client_key(request.client.host if request.client else "unknown")
    retry_after_s = failures.retry_after_s(address)
    if retry_after_s is not None:
        raise TooManyFailures(retry_after_s)
    if credentials is None:
        raise ApiError("this endpoint needs 'Authorization: Bearer <token>'", 401)
    if daemon.token is None or not token_matches(daemon.token, credentials.credentials):
        failures.record_failure(address)
        logger.warning("wrong API token from %s", address)
        raise ApiError("wrong token", 403)


LeaseHeader = Annotated[
    str | None,
    Header(alias=LEASE_HEADER, max_length=200, description="The lease from POST /control"),
]


async def require_lease(request: Request, lease: LeaseHeader = None) -> str:
    """The holder's name; 409 unless ``X-Control-Lease`` is the lease in force."""
    return (await daemon_of(request)).control.check(lease).client


Authorized = Depends(require_token)
DaemonDep = Annotated[StationView, Depends(daemon_of)]
Controller = Annotated[str, Depends(require_lease)]


def _state(session: SessionHandle) -> SessionStateOut:
    return SessionStateOut(id=session.id, state=session.state)


# -- the app ---------------------------------------------------------------------------------


def create_app(daemon: StationView, *, manage: bool = True) -> FastAPI:
    """The API over ``daemon`` (a Daemon, or the RemoteStation of ``serve``'s HTTP process);
    with ``manage`` the app's lifespan starts and stops it."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if manage:
            await daemon.start()
        try:
            yield
        finally:
            if manage:
                await daemon.stop()
            app.state.executor.shutdown(wait=False, cancel_futures=True)

    limits = daemon.settings.api
    app = FastAPI(
        title="mocapbench daemon",
        version=daemon.version,
        description="Sessions, live events and results of one mocapbench station.",
        openapi_url=f"{PREFIX}/openapi.json",
        docs_url=None,  # served below from our own copy of Swagger UI (no CDN)
        redoc_url=None,
        lifespan=lifespan,
    )
    app.add_middleware(
        RequestGuard,
        hosts=HostPolicy(limits.allowed_hosts),
        max_body_bytes=limits.max_body_bytes,
        body_timeout_s=limits.body_timeout_s,
    )
    app.state.daemon = daemon
    app.state.failed_tokens = FailedTokens(limits.token_failures, limits.token_window_s)
    # scoring and matplotlib: one worker thread (pyplot is not thread-safe)
    app.state.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="api-scoring")
    app.state.scores = {}
    app.state.details = {}
    app.state.detail_locks = {}

    @app.exception_handler(ApiError)
    async def api_error(request: Request, exc: ApiError) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
        if isinstance(exc, TooManyFailures):
            headers = {"Retry-After": str(exc.retry_after_s)}
        return JSONResponse({"detail": str(exc)}, status_code=exc.status, headers=headers)

    @app.exception_handler(LeaseConflict)
    async def lease_conflict(request: Request, exc: LeaseConflict) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=409)

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        problems = []
        for error in exc.errors():
            where = ".".join(str(p) for p in error.get("loc", ()))
            problems.append(f"{where}: {error.get('msg', 'invalid')}")
        content = {"detail": "; ".join(problems) or "invalid request", "errors": exc.errors()}
        # the input is echoed: a lone surrogate in it must not make the answer unencodable
        return JSONResponse(_encodable(to_jsonable(content)), status_code=422)

    app.include_router(api_router(), prefix=PREFIX)
    _self_hosted_docs(app)
    try:  # the web page (helper J's mocapbench.daemon.web), when installed
        web: Any = importlib.import_module("mocapbench.daemon.web")
    except ModuleNotFoundError:
        web = None
    if web is not None:
        app.include_router(web.web_router())
    return app


def _encodable(value: Any) -> Any:
    """``value`` with every string made UTF-8 encodable (lone surrogates escaped)."""
    if isinstance(value, str):
        return value.encode("utf-8", "backslashreplace").decode("utf-8")
    if isinstance(value, dict):
        return {_encodable(k): _encodable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_encodable(v) for v in value]
    return value


def _self_hosted_docs(app: FastAPI) -> None:
    """Swagger UI at PREFIX/docs from the copy fastapi-offline ships (a lab network is often
    offline); FastAPI's documented self-hosting recipe."""
    assets = importlib.resources.files("fastapi_offline") / "static"
    app.mount(f"{PREFIX}/docs/assets", StaticFiles(directory=str(assets)), name="docs-assets")

    @app.get(f"{PREFIX}/docs", include_in_schema=False)
    async def docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=f"{PREFIX}/openapi.json",
            title=f"{app.title} - Swagger UI",
            swagger_js_url=f"{PREFIX}/docs/assets/swagger-ui-bundle.js",
            swagger_css_url=f"{PREFIX}/docs/assets/swagger-ui.css",
            swagger_favicon_url=f"{PREFIX}/docs/assets/favicon.png",
            # no badge that sends the schema to validator.swagger.io
            swagger_ui_parameters={"validatorUrl": None},
        )


async def _in_executor(request: Request, work: Callable[[], T]) -> T:
    loop = asyncio.get_running_loop()
    return await loop.run_in_executor(request.app.state.executor, work)


def api_router() -> APIRouter:
    """Every ``/api/v1`` route, added by resource."""
    router = APIRouter()
    for add in (_status_routes, _control_routes, _session_routes, _result_routes, _event_routes):
        add(router)
    return router


def _status_routes(router: APIRouter) -> None:
    """Health, sources and their diagnosis, the treadmill, the protocols: open to read."""

    @router.get("/health", response_model=HealthOut, tags=["status"])
    async def health(daemon: DaemonDep) -> HealthOut:
        """The daemon is up (503 when its station process does not answer); the active
        session's id, if any."""
        daemon.ensure_alive()
        return HealthOut(
            status="ok",
            version=daemon.version,
            session=daemon.active_id(),
            station=daemon.settings.station.name,
        )

    @router.get("/sources", response_model=list[SourceOut], tags=["status"])
    async def sources(daemon: DaemonDep) -> list[dict[str, Any]]:
        """The configured mocap source: connected, its skeleton, live stream health."""
        return [to_jsonable(s) for s in daemon.sources()]

    @router.get("/sources/diagnosis", tags=["status"])
    async def sources_diagnosis(daemon: DaemonDep) -> dict[str, Any]:
        """Why is nothing arriving? The network steps of ``mocapbench doctor`` for the
        configured source (interfaces, route, subnet, ports, the server's hello and version,
        multicast), then the station's own stream; each step green or red with its fix."""
        from mocapbench.daemon.diagnosis import station_diagnosis

        return dict(_encodable(await station_diagnosis(daemon.settings, daemon.sources())))

    @router.get("/treadmill", response_model=TreadmillOut, tags=["status"])
    async def treadmill(daemon: DaemonDep) -> dict[str, Any]:
        """The belt as last read back (the heartbeat reads it a few times a second)."""
        return dict(to_jsonable(daemon.treadmill_status()))

    @router.post(
        "/treadmill/reset",
        response_model=TreadmillOut,
        dependencies=[Authorized],
        responses=ERRORS,
        tags=["session actions"],
    )
    async def reset_treadmill(daemon: DaemonDep, controller: Controller) -> dict[str, Any]:
        """The operator's reset of a held belt (a fault, an e-stop, a stall of the station, a
        stop nobody asked for), after checking the subject and the cause; 409 while a session
        runs or while the device still reports its fault."""
        logger.warning("treadmill reset requested by %r", controller)
        return dict(to_jsonable(await daemon.reset_treadmill()))

    @router.get("/protocols", response_model=list[ProtocolOut], tags=["protocols"])
    def protocols(daemon: DaemonDep) -> list[dict[str, Any]]:
        """The measuring protocols a session can run."""
        out = []
        for name in daemon.protocol_names():
            try:
                out.append(daemon.protocol(name).as_dict())
            except ApiError as exc:
                logger.warning("protocol %s not listed: %s", name, exc)
        return out

    @router.get("/protocols/{name}", response_model=ProtocolOut, tags=["protocols"])
    def protocol(daemon: DaemonDep, name: Annotated[str, PathParam(max_length=200)]) -> Any:
        return daemon.protocol(name).as_dict()


def _control_routes(router: APIRouter) -> None:
    """Who holds control of the station (the lease every action needs)."""

    @router.get("/control", response_model=ControlOut, tags=["control"])
    async def control_status(daemon: DaemonDep) -> ControlOut:
        """Who controls the station now (None: nobody)."""
        return ControlOut(controller=daemon.control.holder, expires_s=daemon.control.expires_s())

    @router.post(
        "/control",
        response_model=LeaseOut,
        dependencies=[Authorized],
        responses=ERRORS,
        tags=["control"],
    )
    async def take_control(daemon: DaemonDep, body: ControlRequest) -> LeaseOut:
        """Take control (409 while another client holds it and keeps renewing)."""
        lease = daemon.control.acquire(body.client)
        logger.info("control taken by %r", body.client)
        return LeaseOut(lease=lease.id, client=lease.client, expires_s=daemon.control.duration_s)

    @router.post(
        "/control/renew",
        response_model=LeaseOut,
        dependencies=[Authorized],
        responses=ERRORS,
        tags=["control"],
    )
    async def renew_control(daemon: DaemonDep, lease: LeaseHeader = None) -> LeaseOut:
        """Keep control for another ``expires_s`` seconds."""
        held = daemon.control.renew(lease)
        return LeaseOut(lease=held.id, client=held.client, expires_s=daemon.control.duration_s)

    @router.delete(
        "/control",
        status_code=204,
        dependencies=[Authorized],
        responses=ERRORS,
        tags=["control"],
    )
    async def release_control(daemon: DaemonDep, lease: LeaseHeader = None) -> Response:
        daemon.control.release(lease)
        return Response(status_code=204)


def _session_routes(router: APIRouter) -> None:
    """Create, list and read sessions; start, confirm, pause, resume, abort."""

    @router.post(
        "/sessions",
        status_code=201,
        response_model=SessionStateOut,
        dependencies=[Authorized],
        responses=ERRORS,
        tags=["sessions"],
    )
    async def create_session(
        daemon: DaemonDep, body: SessionCreate, controller: Controller
    ) -> SessionStateOut:
        """A new session (state idle) for the configured system (``system`` renames it) and
        protocol; 409 while another session is active."""
        try:
            created = await daemon.create_session(
                body.subject, body.operator, body.system, body.protocol
            )
        except NotFound as exc:
            raise ApiError(str(exc), 422) from None
        return _state(created)

    @router.get("/sessions", tags=["sessions"])
    def list_sessions(
        daemon: DaemonDep,
        system: Filter = None,
        subject: Filter = None,
        state: Filter = None,
        since: datetime | None = None,
        until: datetime | None = None,
    ) -> list[dict[str, Any]]:
        """Session summaries, oldest first; ``since``/``until`` bound the creation time."""
        rows = daemon.db.list_sessions(system=system, subject=subject, state=state)
        low, high = _aware(since), _aware(until)
        return [
            to_jsonable(row)
            for row in rows
            if (low is None or row["created_at"] >= low)
            and (high is None or row["created_at"] <= high)
        ]

    @router.get(
        "/sessions/{session_id}",
        tags=["sessions"],
        response_class=Response,
        responses={200: {"content": {"application/json": {}}}, 404: {}},
    )
    async def session_detail(
        request: Request, daemon: DaemonDep, session_id: SessionId
    ) -> Response:
        """Everything stored about the session, and ``live`` (the engine's progress) while
        it runs. The stored part is read at most every DETAIL_TTL_S per session, however many
        clients poll (a session's own timing comes first); ``live`` is always current."""
        stored = await _stored_json(request, daemon, session_id)
        mine = daemon.active_id() == session_id
        live = daemon.live_progress(session_id) if mine else None
        tail = json.dumps({"active": mine, "live": to_jsonable(live)}, allow_nan=False)
        body = stored[:-1] + b"," + tail[1:].encode() if stored != b"{}" else tail.encode()
        return Response(body, media_type="application/json")

    @router.get("/sessions/{session_id}/journal", tags=["sessions"], responses={404: {}})
    def session_journal(daemon: DaemonDep, session_id: SessionId) -> list[dict[str, Any]]:
        """Every state transition with its reason, in order."""
        return list(to_jsonable(daemon.stored_detail(session_id)["journal"]))

    action: dict[str, Any] = {
        "dependencies": [Authorized],
        "responses": ERRORS,
        "tags": ["session actions"],
    }

    @router.post("/sessions/{session_id}/start", response_model=SessionStateOut, **action)
    async def start_session(
        daemon: DaemonDep, session_id: SessionId, controller: Controller
    ) -> SessionStateOut:
        """Begin the checks (stream, belt); the session then waits in ready for confirm."""
        return _state(await daemon.start_session(session_id))

    @router.post("/sessions/{session_id}/confirm", response_model=SessionStateOut, **action)
    async def confirm_session(
        daemon: DaemonDep, session_id: SessionId, controller: Controller
    ) -> SessionStateOut:
        """The subject is on the belt and secured: the stages begin (the belt starts)."""
        logger.info("session %d: confirmed by %r", session_id, controller)
        return _state(await daemon.confirm_session(session_id))

    @router.post("/sessions/{session_id}/pause", response_model=SessionStateOut, **action)
    async def pause_session(
        daemon: DaemonDep, session_id: SessionId, controller: Controller
    ) -> SessionStateOut:
        """Ramp the belt down and wait; the interrupted stage is repeated on resume."""
        return _state(await daemon.pause_session(session_id))

    @router.post("/sessions/{session_id}/resume", response_model=SessionStateOut, **action)
    async def resume_session(
        daemon: DaemonDep, session_id: SessionId, controller: Controller
    ) -> SessionStateOut:
        return _state(await daemon.resume_session(session_id))

    @router.post("/sessions/{session_id}/abort", response_model=SessionStateOut, **action)
    async def abort_session(
        daemon: DaemonDep,
        session_id: SessionId,
        body: AbortRequest | None = None,
        lease: LeaseHeader = None,
    ) -> SessionStateOut:
        """Stop the belt at once and end the session. Needs the token, not the lease: any
        authorised client can stop the belt."""
        who = daemon.control.holder if lease is not None else None
        reason = (body.reason if body is not None else None) or "no reason given"
        text = f"operator abort ({who or 'API'}): {reason}"
        return _state(await daemon.abort_session(session_id, text))


def _result_routes(router: APIRouter) -> None:
    """Scores, comparisons, the report and its figures (stored, not re-scored)."""

    @router.get("/sessions/{session_id}/results", tags=["results"], responses={404: {}})
    def session_results(daemon: DaemonDep, session_id: SessionId) -> dict[str, Any]:
        """Measures per stage and side: the latest score set of each origin."""
        daemon.stored_detail(session_id)  # 404 when unknown
        rows = daemon.db.results(session_id=session_id)
        return dict(to_jsonable(rows[0]))

    @router.get("/results/compare", tags=["results"], responses={409: {}, 404: {}})
    async def compare(
        request: Request,
        daemon: DaemonDep,
        sessions: Annotated[list[SessionRef], Query(min_length=2, max_length=20)],
        score_set: ScoreSetQuery = None,
        verify: VerifyQuery = False,
    ) -> dict[str, Any]:
        """Ranking, selectivity and superiority of the sessions' systems, from each session's
        newest live score set (or those named by ``score_set``) as stored; ``verify`` scores
        the recordings again."""
        document = await _stored_document(request, daemon, sessions, score_set, verify)
        return dict(to_jsonable(document))

    @router.get(
        "/sessions/{session_id}/report",
        tags=["results"],
        response_class=Response,
        responses={200: {"content": {"text/html": {}}}, 404: {}, 409: {}},
    )
    async def report(
        request: Request,
        daemon: DaemonDep,
        session_id: SessionId,
        compare: Annotated[list[SessionRef] | None, Query(max_length=20)] = None,
        score_set: ScoreSetQuery = None,
        verify: VerifyQuery = False,
    ) -> Response:
        """The HTML report of the session (and of ``compare`` sessions beside it) from the
        stored score sets: the newest live one of each, or those named by ``score_set``."""
        sessions = [session_id, *(compare or [])]
        document = await _stored_document(request, daemon, sessions, score_set, verify)

        def render() -> str:
            from mocapbench.daemon.report import render_report

            return render_report(document)

        html = await _in_executor(request, render)
        name = f"mocapbench-session-{session_id:06d}.html"
        return Response(
            html,
            media_type="text/html; charset=utf-8",
            headers={"Content-Disposition": f'attachment; filename="{name}"'},
        )

    @router.get(
        "/sessions/{session_id}/figures/{name}.svg",
        tags=["results"],
        response_class=Response,
        responses={200: {"content": {"image/svg+xml": {}}}, 404: {}, 409: {}},
    )
    async def figure(
        request: Request,
        daemon: DaemonDep,
        session_id: SessionId,
        name: str,
        score_set: ScoreSetQuery = None,
    ) -> Response:
        """A figure of the session's stored scores (its newest live score set, or
        ``score_set``): ``pca`` (cumulative explained variance, like the paper's Fig. 1),
        ``entropy`` (Fig. 2), ``durations`` (step durations)."""
        if name not in FIGURES:
            raise NotFound(f"no figure {name!r} (figures: {', '.join(FIGURES)})")
        document = await _stored_document(request, daemon, [session_id], score_set, False)

        def draw() -> str:
            from mocapbench.daemon import report as figures

            drawing: dict[str, Callable[[Any, Any], str]] = {
                "pca": figures.explained_variance_figure,
                "entropy": figures.entropy_figure,
                "durations": figures.durations_figure,
            }
            return drawing[name](document["systems"], document["parameters"])

        svg = await _in_executor(request, draw)
        return Response(svg, media_type="image/svg+xml")


def _event_routes(router: APIRouter) -> None:
    """Live events over WebSocket and server-sent events."""

    @router.websocket("/events")
    async def events(websocket: WebSocket, kinds: str | None = None) -> None:
        """Live events as JSON text messages (``kinds``: a comma-separated filter)."""
        daemon: StationView = websocket.app.state.daemon
        await websocket.accept()
        subscription = daemon.bus.subscribe(_kinds(kinds))

        async def drain_client() -> None:  # notices a client that went away
            while True:
                await websocket.receive_text()

        reader = asyncio.create_task(drain_client())
        try:
            while True:
                getter = asyncio.ensure_future(subscription.next())
                done, _ = await asyncio.wait({getter, reader}, return_when=asyncio.FIRST_COMPLETED)
                if reader in done:
                    getter.cancel()
                    return
                message = getter.result()
                if message is None:
                    await websocket.close(code=1001)  # the daemon is stopping
                    return
                await websocket.send_text(json.dumps(message))
        except (WebSocketDisconnect, RuntimeError):
            return
        finally:
            reader.cancel()
            daemon.bus.unsubscribe(subscription)

    @router.get(
        "/events/stream",
        tags=["events"],
        response_class=StreamingResponse,
        responses={200: {"content": {"text/event-stream": {}}}},
    )
    async def event_stream(
        request: Request,
        daemon: DaemonDep,
        kinds: Annotated[str | None, Query(max_length=200, pattern=PLAIN)] = None,
    ) -> StreamingResponse:
        """The live events as server-sent events (``event: <kind>``, ``data: <message>``)."""
        subscription = daemon.bus.subscribe(_kinds(kinds))

        async def stream() -> AsyncIterator[str]:
            try:
                yield ": mocapbench events\n\n"
                while True:
                    try:
                        message = await asyncio.wait_for(subscription.next(), SSE_KEEPALIVE_S)
                    except TimeoutError:
                        yield ": keep-alive\n\n"
                        continue
                    if message is None:
                        return
                    yield f"event: {message['kind']}\ndata: {json.dumps(message)}\n\n"
            finally:
                daemon.bus.unsubscribe(subscription)

        return StreamingResponse(
            stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"}
        )


async def _stored_json(request: Request, daemon: StationView, session_id: int) -> bytes:
    """The stored detail as JSON bytes, cached DETAIL_TTL_S unless the daemon changed it since
    (a transition, a stage, a session event); one read per session at a time."""
    cache: dict[int, tuple[float, int, bytes]] = request.app.state.details
    locks: dict[int, asyncio.Lock] = request.app.state.detail_locks

    def fresh() -> bytes | None:
        hit = cache.get(session_id)
        if hit is None or hit[1] != daemon.bus.revision:
            return None
        return hit[2] if time.monotonic() - hit[0] < DETAIL_TTL_S else None

    body = fresh()
    if body is not None:
        return body
    lock = locks.setdefault(session_id, asyncio.Lock())
    async with lock:
        body = fresh()
        if body is not None:
            return body
        revision = daemon.bus.revision

        def read() -> bytes:
            detail = daemon.stored_detail(session_id)
            return json.dumps(to_jsonable(detail), allow_nan=False).encode()

        body = await run_in_threadpool(read)
        if len(cache) > 64:
            cache.clear()
        cache[session_id] = (time.monotonic(), revision, body)
        return body


async def _detail(daemon: StationView, session_id: int) -> dict[str, Any]:
    """The stored detail read in a worker thread (the loop runs the session), then the live
    part on the loop."""
    detail = await run_in_threadpool(daemon.stored_detail, session_id)
    return daemon.with_live(detail)


def _kinds(text: str | None) -> list[str]:
    if not text:
        return []
    wanted = [k.strip() for k in text.split(",") if k.strip()]
    unknown = [k for k in wanted if k not in KINDS]
    if unknown:
        raise ApiError(f"unknown event kind(s) {', '.join(unknown)} (kinds: {', '.join(KINDS)})")
    return wanted


def _aware(value: datetime | None) -> datetime | None:
    if value is None or value.tzinfo is not None:
        return value
    return value.replace(tzinfo=UTC)


async def _stored_document(
    request: Request,
    daemon: StationView,
    session_ids: list[int],
    score_sets: list[int] | None,
    verify: bool,
) -> dict[str, Any]:
    """The report document of the sessions from their stored score sets (scored again only
    with ``verify`` or for a set stored without its document; cached while the sessions'
    score sets do not change)."""
    versions = []
    for session_id in session_ids:
        detail = await _detail(daemon, session_id)  # 404 when unknown
        if detail["active"]:
            raise ApiError(f"session {session_id} is still running", 409)
        versions.append((session_id, detail["state"], len(detail["score_sets"])))
    key = (tuple(versions), tuple(score_sets or ()), verify)
    cache: dict[Any, dict[str, Any]] = request.app.state.scores
    if key in cache:
        return cache[key]

    def build() -> dict[str, Any]:
        from mocapbench.daemon.stored_scores import report_document

        return report_document(daemon.db, session_ids, score_sets=score_sets or (), verify=verify)

    try:
        document = await _in_executor(request, build)
    except MocapbenchError as exc:
        raise ApiError(f"sessions {', '.join(map(str, session_ids))}: {exc}", 409) from None
    if len(cache) > 64:
        cache.clear()
    cache[key] = document
    return document
