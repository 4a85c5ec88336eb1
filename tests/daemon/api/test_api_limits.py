"""The [api] settings do what they say: a real uvicorn on loopback configured as serve does it
(daemon/api/server.py) with short limits, raw sockets and httpx as clients; and the rules
themselves (wrong-token window, Host names) on their own."""

from __future__ import annotations

import time
from pathlib import Path

import httpx
import pytest
from api_testing import closed_by_server, read_response, status_of
from live_api_testing import AUTH, live_api

from mocapbench.daemon.api.guard import HostPolicy, host_name
from mocapbench.daemon.api.security import FailedTokens, client_key
from mocapbench.daemon.settings import ApiSettings

SHORT = ApiSettings(
    allowed_hosts=["Station-3.lab.example"],
    max_body_bytes=1000,
    header_timeout_s=1.0,
    body_timeout_s=1.0,
    keep_alive_s=1,
    token_failures=3,
    token_window_s=60.0,
)


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_wrong_tokens_lock_an_address_for_what_is_left_of_the_window() -> None:
    clock = Clock()
    failures = FailedTokens(3, 60.0, clock=clock)
    for _ in range(2):
        failures.record_failure("10.0.0.1")
        clock.now += 10
    assert failures.retry_after_s("10.0.0.1") is None  # two in the window: may try again
    failures.record_failure("10.0.0.1")
    assert failures.retry_after_s("10.0.0.1") == pytest.approx(40.0)  # first leaves at +60
    assert failures.retry_after_s("10.0.0.2") is None
    clock.now += 40.0
    assert failures.retry_after_s("10.0.0.1") is None


def test_the_wrong_token_record_is_bounded() -> None:
    failures = FailedTokens(1, 60.0, max_addresses=100, clock=Clock())
    for i in range(10_000):
        failures.record_failure(f"10.0.{i // 256}.{i % 256}")
    assert len(failures._failures) == 100
    assert failures.retry_after_s("10.0.39.15") is not None  # the latest is remembered
    assert failures.retry_after_s("10.0.0.0") is None  # the stalest was forgotten


def test_an_ipv6_host_is_one_client_whatever_address_of_its_64_it_uses() -> None:
    assert client_key("2001:db8:1:2:aaaa::1") == client_key("2001:db8:1:2:bbbb::7")
    assert client_key("2001:db8:1:2::1") == "2001:db8:1:2::/64"
    assert client_key("2001:db8:1:3::1") != client_key("2001:db8:1:2::1")
    assert client_key("::ffff:10.0.0.1") == "10.0.0.1" == client_key("10.0.0.1")
    assert client_key("10.0.0.1") != client_key("10.0.0.2")
    assert client_key("testclient") == "testclient"


@pytest.mark.parametrize(
    ("header", "name"),
    [
        ("127.0.0.1:8765", "127.0.0.1"),
        ("[::1]:8765", "::1"),
        ("LocalHost", "localhost"),
        ("user@evil.example.com", None),
        ("localhost:http", None),
        ("[::1", None),
        ("", None),
    ],
)
def test_host_names_are_read_as_a_browser_sends_them(header: str, name: str | None) -> None:
    assert host_name(header) == name


def test_loopback_and_configured_names_only() -> None:
    policy = HostPolicy(["station-3.lab.example"])
    assert policy.host_ok("127.0.0.2:80") and policy.host_ok("STATION-3.lab.example:8765")
    assert not policy.host_ok("station-3.lab.example.evil.example")
    assert not policy.host_ok(None)
    assert policy.origin_ok(None) and policy.origin_ok("http://localhost:8765")
    assert not policy.origin_ok("null") and not policy.origin_ok("file://localhost")
    assert not policy.origin_ok("http://[::1")


def test_configured_limits_over_a_real_socket(tmp_path: Path) -> None:
    with live_api(tmp_path, SHORT) as api:
        named = httpx.get(api.url + "/api/v1/health", headers={"Host": "station-3.lab.example"})
        assert named.status_code == 200
        other = httpx.get(api.url + "/api/v1/health", headers={"Host": "station-4.lab.example"})
        assert other.status_code == 400
        big = httpx.post(api.url + "/api/v1/control", content=b"{" * 1001, headers=AUTH)
        assert big.status_code == 413
        small = httpx.post(api.url + "/api/v1/control", json={"client": "x"}, headers=AUTH)
        assert small.status_code == 200
        wrong = {"Authorization": "Bearer wrong-wrong-wrong-wrong"}
        codes = [
            httpx.post(api.url + "/api/v1/control/renew", headers=wrong).status_code
            for _ in range(4)
        ]
        assert codes == [403, 403, 403, 429]


def test_a_silent_connection_is_answered_408_and_closed_after_the_head_timeout(
    tmp_path: Path,
) -> None:
    with live_api(tmp_path, SHORT) as api, api.connect() as sock:
        started = time.monotonic()
        response = read_response(sock, timeout_s=10.0)
        waited_s = time.monotonic() - started
    assert status_of(response) == 408 and b"connection: close" in response
    assert 0.8 < waited_s < 4.0, waited_s


def test_a_kept_alive_connection_that_trickles_its_next_head_is_closed(tmp_path: Path) -> None:
    """Every byte cancels uvicorn's keep-alive timer; the head timeout still runs."""
    patient = SHORT.model_copy(update={"keep_alive_s": 30})
    with live_api(tmp_path, patient) as api, api.connect() as sock:
        sock.sendall(b"GET /api/v1/health HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        assert status_of(sock.recv(65536)) == 200
        sock.sendall(b"GET /api/v1/health HTTP/1.1\r\n")
        sock.setblocking(False)
        started = time.monotonic()
        closed = False
        while not closed and time.monotonic() < started + 10.0:
            try:
                sock.sendall(b"X")  # a header name that never ends
            except OSError:
                break
            time.sleep(0.2)
            closed = closed_by_server(sock)
        waited_s = time.monotonic() - started
    assert waited_s < 4.0, f"held for {waited_s:.1f} s"


def test_an_idle_kept_alive_connection_is_closed_after_keep_alive_s(tmp_path: Path) -> None:
    with live_api(tmp_path, SHORT) as api, api.connect() as sock:
        sock.sendall(b"GET /api/v1/health HTTP/1.1\r\nHost: localhost\r\n\r\n")
        response = read_response(sock, timeout_s=10.0)  # the answer, then the close
    assert status_of(response) == 200 and response.count(b"HTTP/1.1") == 1


def test_a_stalled_body_gets_408_after_the_body_timeout(tmp_path: Path) -> None:
    head = (
        b"POST /api/v1/control HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\n"
        b"Authorization: Bearer " + AUTH["Authorization"].split()[1].encode() + b"\r\n"
        b"Content-Length: 100\r\n\r\n"
    )
    with live_api(tmp_path, SHORT) as api, api.connect() as sock:
        sock.sendall(head + b'{"client": ')
        started = time.monotonic()
        response = read_response(sock, timeout_s=10.0)
        waited_s = time.monotonic() - started
        assert status_of(response) == 408 and b"not complete in 1 s" in response
        assert 0.8 < waited_s < 4.0, waited_s
        assert api.daemon.control.holder is None  # the half body took nothing
