"""The daemon's HTTP API: ``create_app(Daemon(settings, database, token=...))``.

``Daemon`` (state.py) holds the station between sessions: the source hub (hub.py), the
treadmill, at most one session, the event bus (events.py) and the control lease
(security.py); ``create_app`` (app.py) is the FastAPI app over it. ``mocapbench serve``
(daemon/cli/serve_commands.py) runs both in one uvicorn process.
"""

from .app import create_app
from .errors import ApiError
from .state import Daemon

__all__ = ["ApiError", "Daemon", "create_app"]
