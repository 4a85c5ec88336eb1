"""``mocapbench serve`` under abuse (issue 14, item 6), over real sockets: one daemon for the
module, its HTTP process as serve spawns it, with the shipped defaults of [api]; clients are
httpx, the websockets library and raw sockets (for what polite clients never do).

What the defaults promise (config/default.toml): a body over 64 KiB gets 413 before it is read
(and before the token is checked); a request head must arrive within 10 s; at most 256
connections wait for a request at once; 10 wrong tokens in 60 s lock that address out (429);
Host and Origin must be loopback names; every bad input is a 4xx; the docs need no CDN.
"""

from __future__ import annotations

import contextlib
import json
import re
import socket
import threading
import time
from collections.abc import Iterator
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest
from api_testing import (
    DaemonProcess,
    closed_by_server,
    daemon_process,
    lab_profile,
    read_response,
    status_of,
)
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect as websocket_connect

MAX_BODY = 65536  # api.max_body_bytes
HEADER_TIMEOUT_S = 10.0  # api.header_timeout_s
MAX_WAITING = 256  # api.max_waiting_connections
TOKEN_FAILURES = 10  # api.token_failures
MIB = 1 << 20


@pytest.fixture(scope="module")
def serve(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DaemonProcess]:
    tmp_path = tmp_path_factory.mktemp("serve")
    with daemon_process(lab_profile(tmp_path, None), tmp_path) as daemon:
        yield daemon


def address(daemon: DaemonProcess) -> tuple[str, int]:
    parts = urlsplit(daemon.url)
    assert parts.hostname is not None and parts.port is not None
    return parts.hostname, parts.port


def raw(daemon: DaemonProcess, source: str = "127.0.0.1", timeout_s: float = 10.0) -> socket.socket:
    return socket.create_connection(address(daemon), timeout=timeout_s, source_address=(source, 0))


def http_process_rss_kib(daemon: DaemonProcess) -> int:
    (pid,) = daemon.children()
    status = Path(f"/proc/{pid}/status").read_text()
    found = re.search(r"^VmRSS:\s+(\d+) kB", status, re.MULTILINE)
    assert found, status
    return int(found.group(1))


def head(daemon: DaemonProcess, method: str, path: str, *lines: str) -> bytes:
    host = "{}:{}".format(*address(daemon))
    return "\r\n".join([f"{method} {path} HTTP/1.1", f"Host: {host}", *lines, "", ""]).encode()


# -- body size ------------------------------------------------------------------------------


def test_a_declared_body_over_the_limit_gets_413_before_a_byte_of_it_is_read(
    serve: DaemonProcess,
) -> None:
    """No token, 50 MB announced, nothing of it sent: the answer comes at once."""
    with raw(serve) as sock:
        sock.sendall(
            head(serve, "POST", "/api/v1/sessions", "Content-Type: application/json",
                 f"Content-Length: {50 * MIB}")
        )  # fmt: skip
        started = time.monotonic()
        response = read_response(sock, timeout_s=5.0)
    assert status_of(response) == 413, response[:300]
    assert time.monotonic() - started < 4.0
    assert b"connection: close" in response.lower()
    assert b"the limit is 65536" in response


def test_a_chunked_body_is_cut_off_at_the_limit(serve: DaemonProcess) -> None:
    """A chunked body has no length to check: it is counted as it comes, refused past the
    limit, and the connection closed (the client is never read to the end)."""
    chunk = b"x" * 8192
    with raw(serve) as sock:
        sock.sendall(head(serve, "POST", "/api/v1/sessions", "Transfer-Encoding: chunked",
                          "Content-Type: application/json"))  # fmt: skip
        sent = 0
        with contextlib.suppress(OSError):  # the server closes while we still send
            while sent < 2 * MAX_BODY:
                sock.sendall(b"%x\r\n%s\r\n" % (len(chunk), chunk))
                sent += len(chunk)
        response = read_response(sock, timeout_s=5.0)
    assert status_of(response) == 413, response[:300]
    assert b"over the limit of 65536 bytes" in response


def test_memory_of_the_http_process_stays_flat_under_8_concurrent_50_mb_bodies(
    serve: DaemonProcess,
) -> None:
    """Four bodies with a Content-Length, four chunked, all at once and without a token; the
    HTTP process's resident memory is sampled every 20 ms while they are sent."""
    before_kib = http_process_rss_kib(serve)
    peak_kib = before_kib
    statuses: list[int | None] = []
    sent_bytes: list[int] = []
    megabyte = b"y" * MIB

    def send(chunked: bool) -> None:
        framing = "Transfer-Encoding: chunked" if chunked else f"Content-Length: {50 * MIB}"
        sent = 0
        with raw(serve, timeout_s=30.0) as sock:
            sock.sendall(head(serve, "POST", "/api/v1/sessions", framing))
            with contextlib.suppress(OSError):
                while sent < 50 * MIB:
                    sock.sendall(b"100000\r\n%s\r\n" % megabyte if chunked else megabyte)
                    sent += MIB
            response = read_response(sock, timeout_s=10.0)
        statuses.append(status_of(response) if response else None)
        sent_bytes.append(sent)

    senders = [threading.Thread(target=send, args=(i % 2 == 1,)) for i in range(8)]
    for sender in senders:
        sender.start()
    while any(s.is_alive() for s in senders):
        peak_kib = max(peak_kib, http_process_rss_kib(serve))
        time.sleep(0.02)
    after_kib = http_process_rss_kib(serve)
    growth_mib = (peak_kib - before_kib) / 1024
    print(
        f"HTTP process RSS: {before_kib / 1024:.0f} MiB before, peak {peak_kib / 1024:.0f} MiB, "
        f"{after_kib / 1024:.0f} MiB after; clients got {statuses}, "
        f"sent {[s // MIB for s in sent_bytes]} MiB before the server closed"
    )
    assert growth_mib < 20, f"RSS grew by {growth_mib:.0f} MiB"
    assert all(status in (413, None) for status in statuses), statuses
    assert statuses.count(413) >= 4, statuses  # the refusal is seen, not only a reset
    assert httpx.get(serve.url + "/api/v1/health", timeout=10).status_code == 200


# -- slow clients ---------------------------------------------------------------------------


def test_slow_loris_connections_are_closed_in_bounded_time_and_never_lock_others_out(
    serve: DaemonProcess,
) -> None:
    """More silent or trickling connections than may wait at once: a normal request still
    answers at once, and every slow one is closed within the head timeout."""
    silent = [raw(serve, timeout_s=30.0) for _ in range(MAX_WAITING + 100)]
    trickling = [raw(serve, timeout_s=30.0) for _ in range(20)]
    opened = time.monotonic()
    try:
        for sock in trickling:
            sock.sendall(b"GET /api/v1/health HTTP/1.1\r\n")
        started = time.monotonic()
        health = httpx.get(serve.url + "/api/v1/health", timeout=10)
        answered_s = time.monotonic() - started
        assert health.status_code == 200 and answered_s < 5.0, answered_s
        closed_at: dict[int, float] = {}
        deadline = opened + HEADER_TIMEOUT_S + 10.0
        for sock in [*silent, *trickling]:
            sock.setblocking(False)
        while len(closed_at) < len(silent) + len(trickling) and time.monotonic() < deadline:
            for index, sock in enumerate([*silent, *trickling]):
                if index in closed_at:
                    continue
                if index >= len(silent):
                    with contextlib.suppress(OSError):
                        sock.send(b"X")  # one more byte of a header that never ends
                if closed_by_server(sock):
                    closed_at[index] = time.monotonic() - opened
            time.sleep(0.5)
        still_open = len(silent) + len(trickling) - len(closed_at)
        print(
            f"{len(closed_at)} slow connections closed, the last "
            f"{max(closed_at.values(), default=float('nan')):.1f} s "
            f"after opening; a normal request answered in {answered_s * 1000:.0f} ms"
        )
        assert still_open == 0, f"{still_open} slow connections still open"
        assert max(closed_at.values()) < HEADER_TIMEOUT_S + 5.0
    finally:
        for sock in [*silent, *trickling]:
            sock.close()
    assert httpx.get(serve.url + "/api/v1/health", timeout=10).status_code == 200


# -- wrong tokens ---------------------------------------------------------------------------


def client_from(source: str, daemon: DaemonProcess) -> httpx.Client:
    """An HTTP client whose connections come from ``source`` (another loopback address)."""
    transport = httpx.HTTPTransport(local_address=source)
    return httpx.Client(base_url=daemon.url, transport=transport, timeout=10)


def test_wrong_tokens_lock_their_address_out_and_no_other(serve: DaemonProcess) -> None:
    wrong = {"Authorization": "Bearer not-the-token-at-all"}
    with client_from("127.0.0.3", serve) as guesser, client_from("127.0.0.4", serve) as other:
        answers = [
            guesser.post("/api/v1/control/renew", headers=wrong).status_code
            for _ in range(TOKEN_FAILURES)
        ]
        assert answers == [403] * TOKEN_FAILURES
        locked = guesser.post("/api/v1/control/renew", headers=wrong)
        assert locked.status_code == 429, locked.text
        assert 1 <= int(locked.headers["Retry-After"]) <= 60
        assert "too many wrong tokens" in locked.json()["detail"]
        # the right token from the locked address is not compared either (no guessing)
        assert guesser.post("/api/v1/control/renew", headers=serve.auth).status_code == 429
        assert guesser.get("/api/v1/health").status_code == 200  # open endpoints stay open
        # another address with the right token: unaffected (409: it holds no lease)
        assert other.post("/api/v1/control/renew", headers=serve.auth).status_code == 409


def test_successful_requests_are_never_limited(serve: DaemonProcess) -> None:
    with client_from("127.0.0.5", serve) as client:
        answers = {
            client.post("/api/v1/control/renew", headers=serve.auth).status_code
            for _ in range(5 * TOKEN_FAILURES)
        }
    assert answers == {409}  # the token was right every time (no lease held)


# -- Host and Origin ------------------------------------------------------------------------


def test_only_loopback_host_names_are_accepted(serve: DaemonProcess) -> None:
    port = address(serve)[1]
    for host in ("127.0.0.1", f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}"):
        response = httpx.get(serve.url + "/api/v1/health", headers={"Host": host})
        assert response.status_code == 200, (host, response.text)
    for host in ("evil.example.com", f"evil.example.com:{port}", "127.0.0.1.evil.example"):
        for path in ("/api/v1/health", "/api/v1/sessions", "/"):
            response = httpx.get(serve.url + path, headers={"Host": host})
            assert response.status_code == 400, (host, path, response.text)
            assert "api.allowed_hosts" in response.json()["detail"]
    # the page itself would carry the token to a rebinding page: refused before it renders
    page = httpx.get(serve.url + "/", headers={"Host": "evil.example.com"})
    assert serve.token not in page.text


def test_a_foreign_origin_is_refused_on_reads_writes_and_the_websocket(
    serve: DaemonProcess,
) -> None:
    evil = {"Origin": "http://evil.example.com"}
    assert httpx.get(serve.url + "/api/v1/health", headers=evil).status_code == 403
    write = httpx.post(
        serve.url + "/api/v1/control", json={"client": "x"}, headers={**serve.auth, **evil}
    )
    assert write.status_code == 403 and "Origin" in write.json()["detail"]
    assert httpx.get(serve.url + "/api/v1/health", headers={"Origin": "null"}).status_code == 403
    own = {"Origin": serve.url}
    assert httpx.get(serve.url + "/api/v1/health", headers=own).status_code == 200
    ws_url = serve.url.replace("http://", "ws://") + "/api/v1/events"
    with pytest.raises(InvalidStatus) as refused:
        websocket_connect(ws_url, origin="http://evil.example.com", open_timeout=10)  # type: ignore[arg-type]
    assert refused.value.response.status_code == 403
    with websocket_connect(ws_url, origin=serve.url, open_timeout=10) as ws:  # type: ignore[arg-type]
        json.loads(ws.recv(timeout=10))  # the between-sessions health event


def test_a_websocket_handshake_with_a_foreign_host_is_refused(serve: DaemonProcess) -> None:
    upgrade = [
        "Host: evil.example.com",
        "Upgrade: websocket",
        "Connection: Upgrade",
        "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==",
        "Sec-WebSocket-Version: 13",
    ]
    request = "\r\n".join(["GET /api/v1/events HTTP/1.1", *upgrade, "", ""]).encode()
    with raw(serve) as sock:
        sock.sendall(request)
        response = read_response(sock, timeout_s=5.0)
    assert status_of(response) == 403, response[:300]


# -- bad input ------------------------------------------------------------------------------


@pytest.fixture
def lease(serve: DaemonProcess) -> Iterator[dict[str, str]]:
    taken = httpx.post(serve.url + "/api/v1/control", json={"client": "abuse"}, headers=serve.auth)
    assert taken.status_code == 200, taken.text
    headers = {**serve.auth, "X-Control-Lease": taken.json()["lease"]}
    yield headers
    httpx.delete(serve.url + "/api/v1/control", headers=headers)


@pytest.mark.parametrize(
    ("body", "status", "says"),
    [
        (b'{"subject": "\\ud800", "operator": "o"}', 422, "body.subject"),  # a lone surrogate
        (b'{"subject": "S01", "operator": "op \\udfff"}', 422, "body.operator"),
        (b'{"subject": "S 01", "operator": "o"}', 422, "body.subject"),  # not a subject code
        (b'{"subject": "Jane Doe", "operator": "o"}', 422, "body.subject"),
        (b'{"subject": 5, "operator": "o"}', 422, "body.subject"),  # a wrong type
        (b'{"subject": "S01", "operator": ["o"]}', 422, "body.operator"),
        (b'{"subject": "S01", "operator": "o", "\\ud800": 1}', 422, "unicode string"),
        (b'{"subject": "S01", "operator": "o"', 422, "JSON decode error"),  # cut short
        (b'\xff\xfe{"subject"}', 400, "error parsing the body"),  # not UTF-8
    ],
)
def test_bad_input_gets_a_4xx_that_says_what_is_wrong(
    serve: DaemonProcess, lease: dict[str, str], body: bytes, status: int, says: str
) -> None:
    response = httpx.post(
        serve.url + "/api/v1/sessions",
        content=body,
        headers={**lease, "Content-Type": "application/json"},
    )
    assert response.status_code == status, response.text
    assert says in response.json()["detail"]
    assert httpx.get(serve.url + "/api/v1/health").json()["session"] is None  # nothing created


def test_bad_query_and_path_values_get_a_4xx(serve: DaemonProcess) -> None:
    # an encoded lone surrogate is decoded with replacement characters: no such subject
    surrogate = httpx.get(serve.url + "/api/v1/sessions?subject=%ED%A0%80", timeout=10)
    assert surrogate.status_code == 200 and surrogate.json() == []
    for path in (
        "/api/v1/sessions?since=yesterday",
        "/api/v1/sessions/abc",
        "/api/v1/sessions/99999999999999999999",
        "/api/v1/results/compare?sessions=1&sessions=x",
        "/api/v1/protocols/%00",
        "/api/v1/events/stream?kinds=%ED%A0%80",
    ):
        response = httpx.get(serve.url + path, timeout=10)
        assert 400 <= response.status_code < 500, (path, response.status_code, response.text)


# -- the docs -------------------------------------------------------------------------------


class _References(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.urls += [v for k, v in attrs if k in ("src", "href") and v]


def test_the_docs_page_loads_nothing_from_another_host(serve: DaemonProcess) -> None:
    page = httpx.get(serve.url + "/api/v1/docs", timeout=10)
    assert page.status_code == 200
    references = _References()
    references.feed(page.text)
    script_urls = re.findall(r"url: ['\"]([^'\"]+)['\"]", page.text)
    urls = [*references.urls, *script_urls]
    assert any(u.endswith("swagger-ui-bundle.js") for u in urls), urls
    assert re.findall(r"https?://", page.text) == [], "the page names another host"
    for url in urls:
        assert not urlsplit(url).netloc, url
        asset = httpx.get(serve.url + url, timeout=10)
        assert asset.status_code == 200 and len(asset.content) > 0, url
    assert '"validatorUrl": null' in page.text  # no badge fetched from validator.swagger.io
