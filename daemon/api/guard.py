"""What every request passes before the app sees it (README "The HTTP API under abuse"):
the Host and Origin names (a DNS-rebinding page must not read the API through the operator's
browser), the body size (refused before a byte of it is read, so before the token is
checked) and the time its body may take.

A pure ASGI middleware, so that it sees WebSocket handshakes too and a refused body is never
buffered. When it refuses a request that the app already runs (a chunked body past the limit,
a body that stalls), it answers itself and tells the app the client went away; whatever the
app sends after that is dropped.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Iterable
from urllib.parse import urlsplit

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .security import is_loopback

logger = logging.getLogger(__name__)

LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
DISCONNECT: Message = {"type": "http.disconnect"}


def host_name(authority: str) -> str | None:
    """The name of a Host header or an Origin's authority, without the port; None when it
    is not one (``user@host``, an unclosed ``[``, a port that is no number)."""
    try:
        parts = urlsplit(f"//{authority.strip()}")
        parts.port  # noqa: B018 - raises ValueError on a malformed port
    except ValueError:  # also an unclosed "["
        return None
    if parts.username is not None or parts.password is not None or not parts.hostname:
        return None
    return parts.hostname.lower()


class HostPolicy:
    """The names a client may call the daemon by: the loopback ones and the configured ones."""

    def __init__(self, allowed: Iterable[str] = ()) -> None:
        self.names = {name.strip().lower().strip("[]") for name in allowed if name.strip()}

    def allows(self, name: str | None) -> bool:
        if name is None:
            return False
        return name in self.names or name in LOOPBACK_NAMES or is_loopback(name)

    def host_ok(self, host: str | None) -> bool:
        return host is not None and self.allows(host_name(host))

    def origin_ok(self, origin: str | None) -> bool:
        """No Origin (not a browser, or a same-origin GET) passes; ``null`` does not."""
        if origin is None:
            return True
        try:
            parts = urlsplit(origin)
        except ValueError:
            return False
        return parts.scheme in ("http", "https") and self.allows(host_name(parts.netloc))


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key == name:
            return bytes(value).decode("latin-1")
    return None


async def _send_error(send: Send, status: int, detail: str) -> None:
    """A JSON error that also closes the connection (the client may still be sending)."""
    body = json.dumps({"detail": detail}).encode()
    headers = [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body)).encode()),
        (b"connection", b"close"),
    ]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class RequestGuard:
    """Host/Origin check, body size limit and body deadline in front of ``app``."""

    def __init__(
        self,
        app: ASGIApp,
        *,
        hosts: HostPolicy,
        max_body_bytes: int,
        body_timeout_s: float,
    ) -> None:
        self.app = app
        self.hosts = hosts
        self.max_body_bytes = max_body_bytes
        self.body_timeout_s = body_timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        refusal = self._refusal(scope)
        if refusal is not None:
            status, detail = refusal
            client = (scope.get("client") or ("?",))[0]
            logger.warning("refused %s from %s: %s", scope["path"], client, detail)
            if scope["type"] == "websocket":  # before accept: the client sees HTTP 403
                await send({"type": "websocket.close", "code": 1008})
            else:
                await _send_error(send, status, detail)
            return
        if scope["type"] == "websocket":
            await self.app(scope, receive, send)
            return
        body = BodyLimit(self.max_body_bytes, self.body_timeout_s)
        await body.run(self.app, scope, receive, send)

    def _refusal(self, scope: Scope) -> tuple[int, str] | None:
        host = _header(scope, b"host")
        if not self.hosts.host_ok(host):
            return 400, f"Host {host!r} is not a name of this daemon (settings: api.allowed_hosts)"
        origin = _header(scope, b"origin")
        if not self.hosts.origin_ok(origin):
            return 403, f"Origin {origin!r} may not use this daemon (settings: api.allowed_hosts)"
        length = _header(scope, b"content-length")
        if length is not None and length.strip().isdigit() and int(length) > self.max_body_bytes:
            return 413, f"request body of {int(length)} bytes; the limit is {self.max_body_bytes}"
        return None


class BodyLimit:
    """One request's body, counted and timed as the app reads it."""

    def __init__(self, max_bytes: int, timeout_s: float) -> None:
        self.max_bytes = max_bytes
        self.deadline = time.monotonic() + timeout_s
        self.timeout_s = timeout_s
        self.received = 0
        self.body_complete = False
        self.response_started = False
        self.refused = False

    async def run(self, app: ASGIApp, scope: Scope, receive: Receive, send: Send) -> None:
        async def limited_receive() -> Message:
            if self.refused:
                return DISCONNECT
            if self.body_complete:  # e.g. a streaming response listening for a disconnect
                return await receive()
            try:
                message = await asyncio.wait_for(receive(), self.deadline - time.monotonic())
            except TimeoutError:
                await self._refuse(send, 408, f"request body not complete in {self.timeout_s:g} s")
                return DISCONNECT
            if message["type"] == "http.request":
                self.body_complete = not message.get("more_body", False)
                self.received += len(message.get("body", b""))
                if self.received > self.max_bytes:
                    detail = f"request body over the limit of {self.max_bytes} bytes"
                    await self._refuse(send, 413, detail)
                    return DISCONNECT
            return message

        async def guarded_send(message: Message) -> None:
            if self.refused:
                return  # the guard has answered: the app's own answer is dropped
            if message["type"] == "http.response.start":
                self.response_started = True
            await send(message)

        await app(scope, limited_receive, guarded_send)

    async def _refuse(self, send: Send, status: int, detail: str) -> None:
        logger.warning("refused a request body: %s", detail)
        if not self.response_started:
            await _send_error(send, status, detail)
        self.refused = True
