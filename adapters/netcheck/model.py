"""The words of a diagnosis: a step's verdict, the wires a source uses, a server's hello."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass(frozen=True)
class Step:
    """One step of a diagnosis: green (``ok`` True), red (False) or not checked (None, because
    a step before it is red); a red step says in one sentence what fixes it."""

    key: str
    label: str
    ok: bool | None
    detail: str
    fix: str = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def not_checked(key: str, label: str, because: str = "fix the red step above first") -> Step:
    return Step(key, label, None, f"not checked: {because}")


@dataclass(frozen=True)
class WirePlan:
    """The wires a source's options ask for: whom it talks to and what this host binds.

    ``server`` is None for a source that only receives (DTrack): its sender is learned from
    the first datagram. ``local_address`` is the configured local interface address (None or
    "0.0.0.0": the system's choice), set by the option ``local_address_option``.
    """

    vendor: str
    server: str | None
    server_port: int | None = None
    server_transport: str = "tcp"  # of server_port: "tcp" or "udp"
    port_option: str = "port"
    local_udp_ports: tuple[int, ...] = ()
    multicast_group: str | None = None
    local_address: str | None = None
    local_address_option: str = ""
    #: the protocol version the client asks the server for (where it asks for one)
    version: str | None = None


@dataclass(frozen=True)
class Hello:
    """What a vendor server said to our hello (or why it said nothing).

    ``version``: the protocol version it speaks, where the wire tells; what it announced
    about its data (NatNet: multicast group and port) refines the plan; ``sender``: the
    address its data came from (a data-only stream)."""

    ok: bool
    detail: str
    fix: str = ""
    version: str | None = None
    multicast_group: str | None = None
    data_port: int | None = None
    sender: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)
