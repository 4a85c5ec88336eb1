"""The API's access rules: the bearer token (a 0600 file in the data directory) and the
control lease (one controlling client at a time)."""

from __future__ import annotations

import hmac
import ipaddress
import os
import secrets
import stat
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mocapbench.motion import MocapbenchError

TOKEN_FILE = "api-token"


class TokenError(MocapbenchError):
    """The token file cannot be used (missing where required, readable by others, empty)."""


def token_path(data_dir: Path) -> Path:
    return Path(data_dir) / TOKEN_FILE


def read_token(path: Path) -> str:
    """The token in ``path``; refuses a file that others can read (like ssh does)."""
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise TokenError(f"no API token file at {path}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise TokenError(
            f"API token file {path} is accessible by others (mode {stat.S_IMODE(mode):o}); "
            f"chmod 600 {path}"
        )
    token = path.read_text(encoding="utf-8").strip()
    if len(token) < 16:
        raise TokenError(f"API token file {path} holds no usable token (16+ characters)")
    return token


def ensure_token(path: Path) -> tuple[str, bool]:
    """(token, created): the token of ``path``, generated into a new 0600 file if missing."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        return read_token(path), False
    token = secrets.token_urlsafe(32)
    with os.fdopen(fd, "w", encoding="utf-8") as stream:
        stream.write(token + "\n")
    return token, True


def token_matches(expected: str, given: str) -> bool:
    return hmac.compare_digest(expected.encode(), given.encode())


def is_loopback(host: str) -> bool:
    """127.0.0.0/8, ::1 and ``localhost``; anything else (0.0.0.0 too) is remote."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class LeaseConflict(MocapbenchError):
    """Another client holds control, or the lease given is not the one in force."""


@dataclass(frozen=True)
class Lease:
    id: str
    client: str
    expires_at: float


class ControlLease:
    """At most one controlling client; its lease lapses ``duration_s`` after the last renewal."""

    def __init__(self, duration_s: float = 10.0, clock: Callable[[], float] = time.monotonic):
        self.duration_s = duration_s
        self._clock = clock
        self._lease: Lease | None = None

    def current(self) -> Lease | None:
        lease = self._lease
        if lease is not None and self._clock() >= lease.expires_at:
            self._lease = lease = None
        return lease

    @property
    def holder(self) -> str | None:
        lease = self.current()
        return lease.client if lease is not None else None

    def acquire(self, client: str) -> Lease:
        held = self.current()
        if held is not None:
            left = held.expires_at - self._clock()
            raise LeaseConflict(
                f"control is held by {held.client!r} (lapses in {left:.1f} s unless renewed)"
            )
        self._lease = Lease(secrets.token_urlsafe(16), client, self._clock() + self.duration_s)
        return self._lease

    def check(self, lease_id: str | None) -> Lease:
        held = self.current()
        if held is None:
            raise LeaseConflict("no client holds control: POST /api/v1/control first")
        if lease_id is None or not token_matches(held.id, lease_id):
            raise LeaseConflict(
                f"control is held by {held.client!r}; this needs its lease (X-Control-Lease)"
            )
        return held

    def renew(self, lease_id: str | None) -> Lease:
        held = self.check(lease_id)
        self._lease = Lease(held.id, held.client, self._clock() + self.duration_s)
        return self._lease

    def release(self, lease_id: str | None) -> None:
        self.check(lease_id)
        self._lease = None

    def expires_s(self) -> float:
        lease = self.current()
        return 0.0 if lease is None else max(0.0, lease.expires_at - self._clock())


def client_key(address: str) -> str:
    """Whose wrong tokens these are: an IPv4 address, or an IPv6 address's /64 (one host
    usually holds a whole /64 and can pick a new address in it for every guess)."""
    try:
        ip = ipaddress.ip_address(address)
    except ValueError:
        return address
    if isinstance(ip, ipaddress.IPv6Address):
        if ip.ipv4_mapped is not None:
            return str(ip.ipv4_mapped)
        return str(ipaddress.ip_network(f"{ip}/64", strict=False))
    return str(ip)


class FailedTokens:
    """Wrong tokens per client address in a sliding window: at ``limit`` failures within
    ``window_s`` the address is locked out until its oldest counted failure leaves the window.

    While locked out a token is not even compared (guessing stops, not only slows down); a
    request that needs no token is never affected, nor is another address. At most
    ``max_addresses`` addresses are tracked (the stalest is forgotten first), so a flood from
    many addresses cannot grow memory without bound.
    """

    def __init__(
        self,
        limit: int = 10,
        window_s: float = 60.0,
        *,
        max_addresses: int = 10_000,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.limit = limit
        self.window_s = window_s
        self.max_addresses = max_addresses
        self._clock = clock
        self._failures: OrderedDict[str, deque[float]] = OrderedDict()

    def _recent(self, address: str) -> deque[float]:
        times = self._failures.get(address)
        if times is None:
            return deque()
        horizon = self._clock() - self.window_s
        while times and times[0] <= horizon:
            times.popleft()
        if not times:
            del self._failures[address]
        return times

    def retry_after_s(self, address: str) -> float | None:
        """Seconds until ``address`` may try a token again; None when it may now."""
        times = self._recent(address)
        if len(times) < self.limit:
            return None
        return max(0.0, times[-self.limit] + self.window_s - self._clock())

    def record_failure(self, address: str) -> None:
        times = self._recent(address)
        times.append(self._clock())
        self._failures[address] = times
        self._failures.move_to_end(address)
        while len(self._failures) > self.max_addresses:
            self._failures.popitem(last=False)
