"""``web_router()``: the operator's pages, server-rendered with Jinja2 (spec8, issue #9).

Pages: ``/`` the guided session, ``/sessions`` the history, ``/sessions/{id}`` the results of one
session, ``/compare?sessions=..`` a comparison across systems; ``/static/..`` our own CSS and
JavaScript; ``/web/preflight`` the pre-flight check list as JSON (the page polls it).

The pages read the daemon through its HTTP API only, in-process (an ASGI transport to
``request.app``), and the page's JavaScript calls the same API and listens on its WebSocket.
The API token is put into the page only for a request from this machine (loopback); a remote
browser must paste it (it is kept in sessionStorage, for that tab only).
"""

from __future__ import annotations

import json
import logging
import tomllib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import urlencode

import httpx
from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.templating import Jinja2Templates

from mocapbench.daemon.api.errors import ApiError, api_error
from mocapbench.daemon.results import side_by_side
from mocapbench.motion import SOFTWARE_VERSION

from . import data
from .preflight import Limits, all_green, preflight

logger = logging.getLogger(__name__)

HERE = Path(__file__).resolve().parent
STATIC_DIR = HERE / "static"
API = "/api/v1"

SessionIds = Annotated[list[int] | None, Query(max_length=20)]
#: where the token comes from: a string, a function returning it, or None (the app's state)
TokenSource = str | Callable[[], str | None] | None


class ApiClient:
    """The daemon's API, asked in-process (what any client of the API would see)."""

    def __init__(self, request: Request) -> None:
        self._transport = httpx.ASGITransport(app=request.app, client=("127.0.0.1", 0))

    async def get(self, path: str, **params: Any) -> Any:
        query = {k: v for k, v in params.items() if v not in (None, "", [])}
        async with httpx.AsyncClient(transport=self._transport, base_url="http://localhost") as c:
            response = await c.get(API + path, params=query)
        if response.status_code >= 400:
            try:
                detail = str(response.json().get("detail"))
            except (ValueError, AttributeError):
                detail = response.text[:300]
            raise api_error(detail, response.status_code)
        return response.json()

    async def get_or(self, path: str, default: Any, **params: Any) -> Any:
        try:
            return await self.get(path, **params)
        except ApiError as exc:
            logger.info("web: GET %s: %s %s", path, exc.status, exc)
            return default


def _state_attr(request: Request, *names: str) -> Any:
    """An attribute of the app's state (or of its daemon) by the first name that exists."""
    state = request.app.state
    daemon = getattr(state, "daemon", None)
    for holder in (state, daemon):
        if holder is None:
            continue
        for name in names:
            value = getattr(holder, name, None)
            if value is not None:
                return value
    return None


def _settings(request: Request) -> Any:
    return _state_attr(request, "settings")


def _limits(request: Request) -> Limits:
    settings = _settings(request)
    session = getattr(settings, "session", None)
    if session is None:
        return Limits()
    return Limits(
        rate_tolerance=float(session.rate_tolerance),
        max_drop_fraction=float(session.max_drop_fraction),
        stream_lost_s=float(session.stream_lost_s),
        coordinate_override=bool(getattr(session, "coordinate_override", False)),
    )


def lab_profiles() -> list[dict[str, Any]]:
    """The shipped lab profiles with what the page prefills from them."""
    from mocapbench.config import config_path

    out = []
    for path in sorted(config_path("labs").glob("*.toml")):
        try:
            doc = tomllib.loads(path.read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError):
            continue
        out.append(
            {
                "name": path.stem,
                "system": (doc.get("system") or {}).get("name", ""),
                "protocol": (doc.get("session") or {}).get("protocol", ""),
                "source": (doc.get("source") or {}).get("name", ""),
                "treadmill": (doc.get("treadmill") or {}).get("driver", ""),
            }
        )
    return out


def _timing_rows(detail: dict[str, Any]) -> list[tuple[str, str]] | None:
    """Table 1 (measured) of the session's frames recording, as the report shows it."""
    from mocapbench.daemon.timing import session_timing, timing_rows

    timing = session_timing(detail)
    return None if timing is None else timing_rows(timing)


def web_router(templates_dir: Path | str | None = None, *, token: TokenSource = None) -> APIRouter:
    """The operator's pages. ``templates_dir`` replaces the shipped templates (a lab's own
    look); ``token`` is the API token (default: ``app.state.api_token``, ``app.state.token``
    or the same on ``app.state.daemon``)."""
    templates = Jinja2Templates(directory=str(templates_dir or HERE / "templates"))
    templates.env.filters["fmt"] = data.fmt
    templates.env.globals["version"] = SOFTWARE_VERSION
    router = APIRouter(include_in_schema=False)

    def page_token(request: Request) -> str | None:
        client = request.client.host if request.client else None
        if not data.is_loopback(client):
            return None
        value: Any = token() if callable(token) else token
        if value is None:
            value = _state_attr(request, "api_token", "token")
            if callable(value):
                value = value()
        return str(value) if value else None

    def render(request: Request, name: str, status: int = 200, **context: Any) -> HTMLResponse:
        context |= {"api_token": page_token(request), "nav": name}
        response = templates.TemplateResponse(request, name, context, status_code=status)
        response.headers["Cache-Control"] = "no-store"  # the page may carry the token
        return response

    def failed(request: Request, exc: ApiError) -> HTMLResponse:
        return render(request, "error.html", status=exc.status, code=exc.status, detail=str(exc))

    # -- the guided session -----------------------------------------------------------------

    @router.get("/", response_class=HTMLResponse)
    async def session_page(request: Request) -> HTMLResponse:
        api = ApiClient(request)
        health = await api.get_or("/health", {})
        protocols = await api.get_or("/protocols", [])
        sessions = await api.get_or("/sessions", [])
        active = None
        if health.get("session") is not None:
            active = await api.get_or(f"/sessions/{health['session']}", None)
        settings = _settings(request)
        system = getattr(getattr(settings, "system", None), "name", "") if settings else ""
        protocol = getattr(getattr(settings, "session", None), "protocol", "") if settings else ""
        profile = _state_attr(request, "profile", "profile_name")
        initial = {
            "session": _live_view(active) if active else None,
            "limits": _limits(request).__dict__,
            "protocols": protocols,
        }
        return render(
            request,
            "session.html",
            protocols=protocols,
            profiles=lab_profiles(),
            active_profile=str(profile) if profile else "",
            default_system=system,
            default_protocol=protocol or "paper",
            systems=data.system_names(sessions),
            subjects=data.subject_codes(sessions),
            active=active,
            initial_json=json.dumps(initial, default=str).replace("<", "\\u003c"),
        )

    @router.get("/web/preflight")
    async def preflight_json(request: Request) -> JSONResponse:
        api = ApiClient(request)
        sources = await api.get_or("/sources", [])
        treadmill = await api.get_or("/treadmill", None)
        items = preflight(sources, treadmill, _limits(request))
        return JSONResponse(
            {
                "items": [item.as_dict() for item in items],
                "all_green": all_green(items),
                "blocking": [item.key for item in items if item.ok is False],
                "source": sources[0] if sources else None,
                "treadmill": treadmill,
            },
            headers={"Cache-Control": "no-store"},
        )

    # -- history, results, comparison -------------------------------------------------------

    @router.get("/sessions", response_class=HTMLResponse)
    async def history_page(
        request: Request,
        system: str | None = None,
        subject: str | None = None,
        state: str | None = None,
        since: str | None = None,
        until: str | None = None,
    ) -> HTMLResponse:
        api = ApiClient(request)
        filters = {
            "system": system,
            "subject": subject,
            "state": state,
            "since": since,
            "until": until,
        }
        try:
            sessions = await api.get("/sessions", **filters)
        except ApiError as exc:
            return failed(request, exc)
        everything = await api.get_or("/sessions", sessions)
        return render(
            request,
            "history.html",
            sessions=list(reversed(sessions)),  # newest first
            filters={k: v or "" for k, v in filters.items()},
            systems=data.system_names(everything),
            subjects=data.subject_codes(everything),
            states=data.STATES,
        )

    @router.get("/sessions/{session_id}", response_class=HTMLResponse)
    async def results_page(request: Request, session_id: int) -> HTMLResponse:
        api = ApiClient(request)
        try:
            detail = await api.get(f"/sessions/{session_id}")
        except ApiError as exc:
            return failed(request, exc)
        sets = data.latest_score_sets(detail.get("score_sets") or [])
        primary = sets[0] if sets else None
        return render(
            request,
            "results.html",
            s=detail,
            score_sets=[
                {"set": score_set, "tables": data.measure_tables(score_set)} for score_set in sets
            ],
            primary=primary,
            # live stream against the vendor's post-processed export (mocapbench import)
            post_processed=side_by_side(detail.get("score_sets") or []),
            parameters=data.flatten(primary.get("parameters") if primary else {}),
            durations=data.step_durations(detail.get("steps") or [], detail.get("stages") or []),
            health=data.health_rows(detail.get("recordings") or [], data.time_scale_of(detail)),
            timing=_timing_rows(detail),
            finishing=bool(detail.get("active")),
            config=data.flatten(detail.get("config") or {}),
            system_info=data.flatten(detail.get("system_info") or {}),
            terminal=detail.get("state") in data.TERMINAL,
            api=API,
        )

    @router.get("/compare", response_class=HTMLResponse)
    async def compare_page(request: Request, sessions: SessionIds = None) -> HTMLResponse:
        sessions = sessions or []
        api = ApiClient(request)
        if len(sessions) < 2:
            everything = await api.get_or("/sessions", [])
            scored = [s for s in everything if s.get("state") == "done"]
            return render(
                request, "compare.html", comparison=None, sessions=[], candidates=scored[::-1]
            )
        try:
            comparison = await api.get("/results/compare", sessions=sessions)
            details = [await api.get(f"/sessions/{sid}") for sid in sessions]
        except ApiError as exc:
            return failed(request, exc)
        rows = []
        for detail in details:
            sets = data.latest_score_sets(detail.get("score_sets") or [])
            pooled = data.pooled_scores(sets[0] if sets else None)
            rows.append(
                {
                    "id": detail["id"],
                    "system": detail.get("system"),
                    "subject": detail.get("subject"),
                    "measures": {
                        key: {
                            side: data.with_interval(pooled.get(key, {}).get(side), kind)
                            for side in data.SIDES
                        }
                        for key, _, kind in data.MEASURES
                    },
                }
            )
        from mocapbench.daemon.timing import session_timing, timing_columns

        timing_labels, timing = timing_columns(
            {f"{d.get('system')} (session {d['id']})": session_timing(d) for d in details}
        )
        return render(
            request,
            "compare.html",
            comparison=comparison,
            timing_labels=timing_labels,
            timing=timing,
            sessions=rows,
            candidates=[],
            measure_labels=data.MEASURE_LABELS,
            measures=data.MEASURES,
            figure_query=urlencode([("sessions", s) for s in sessions]),
            api=API,
        )

    @router.get("/compare/figure.svg")
    async def compare_figure(request: Request, sessions: SessionIds = None) -> Response:
        sessions = sessions or []
        api = ApiClient(request)
        systems: dict[str, Mapping[str, Mapping[str, float | None]]] = {}
        intervals: dict[str, Mapping[str, Mapping[str, tuple[float, float]]]] = {}
        for sid in sessions:
            try:
                detail = await api.get(f"/sessions/{sid}")
            except ApiError as exc:
                raise HTTPException(exc.status, str(exc)) from None
            sets = data.latest_score_sets(detail.get("score_sets") or [])
            if not sets:
                raise HTTPException(409, f"session {sid} has no scores")
            label = str(detail.get("system"))
            if label in systems:
                label = data.session_label(detail)
            systems[label] = data.pooled_measures(sets[0])
            intervals[label] = data.pooled_intervals(sets[0])
        if not systems:
            raise HTTPException(422, "name the sessions to compare: ?sessions=1&sessions=2")
        from .figures import comparison_figure

        svg = comparison_figure(systems, intervals)
        return Response(svg, media_type="image/svg+xml")

    # -- our own static files ---------------------------------------------------------------

    @router.get("/static/{name}")
    async def static_file(name: str) -> FileResponse:
        path = (STATIC_DIR / name).resolve()
        if path.parent != STATIC_DIR or not path.is_file():
            raise HTTPException(404, f"no static file {name}")
        return FileResponse(path, headers={"Cache-Control": "no-cache"})

    return router


def _live_view(detail: Mapping[str, Any]) -> dict[str, Any]:
    """What the guided page needs of the active session to restore its view after a reload."""
    return {
        "id": detail.get("id"),
        "state": detail.get("state"),
        "system": detail.get("system"),
        "subject": detail.get("subject"),
        "protocol": detail.get("protocol"),
        "live": detail.get("live"),
        "journal": (detail.get("journal") or [])[-8:],
    }
