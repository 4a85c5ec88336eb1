"""``mocapbench doctor`` for DTrack: it sends data only (no hello to ask for), so its hello
is the first datagrams arriving on the listen port, decoded as DTrack ASCII."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from mocapbench.adapters.net import EndpointError, is_multicast, open_udp_receiver, parse_udp_url
from mocapbench.adapters.netcheck.host import firewall_fix
from mocapbench.adapters.netcheck.model import Hello, WirePlan
from mocapbench.adapters.netcheck.wire import receive_datagrams

from .codec import DTrackDecodeError, decode

#: data-only: the doctor listens instead of asking
DATA_ONLY = True


def wire_plan(options: Mapping[str, Any]) -> WirePlan:
    host, port = parse_udp_url(str(options["listen"]))
    controller = options.get("controller")
    return WirePlan(
        vendor="DTrack",
        server=str(controller).partition(":")[0] if controller else None,
        server_port=None,
        port_option="listen",
        local_udp_ports=(port,),
        multicast_group=host if is_multicast(host) else None,
        local_address=options.get("interface") or (None if is_multicast(host) else host),
        local_address_option="interface" if is_multicast(host) else "listen",
    )


def _listen_address(plan: WirePlan) -> str:
    if plan.multicast_group:
        return plan.multicast_group
    return plan.local_address or "0.0.0.0"


async def hello(plan: WirePlan, timeout_s: float, *, interface: str | None = None) -> Hello:
    """Datagrams on the listen port within ``timeout_s``; a multicast group is joined on
    ``interface`` (default: the plan's)."""
    port = plan.local_udp_ports[0]
    where = f"udp://{_listen_address(plan)}:{port}"
    try:
        sock = open_udp_receiver(_listen_address(plan), port, interface or plan.local_address)
    except EndpointError as exc:
        return Hello(False, str(exc), "free the port or listen on another (-o listen=udp://...)")
    with sock:
        received = await receive_datagrams(sock, timeout_s, limit=5)
    if not received:
        return Hello(
            False,
            f"DTrack: no datagram on {where} in {timeout_s:g} s",
            firewall_fix(port)
            or "in DTrack's Output settings, send to this PC's address (or the group) and port "
            f"{port} and start the measurement",
        )
    data, sender = received[-1]
    try:
        frame = decode(data)
    except DTrackDecodeError as exc:
        return Hello(
            False,
            f"{len(received)} datagrams from {sender}, but not DTrack ASCII ({exc})",
            f"another program sends to port {port}: give DTrack a port of its own",
            sender=sender,
        )
    humans = len(frame.humans or ())
    detail = f"DTrack ASCII from {sender} ({len(received)} datagrams, {humans} 6dj human(s))"
    if not humans:
        return Hello(
            False,
            detail,
            "enable the 6dj (ART-Human) output in DTrack and calibrate the human model",
            sender=sender,
        )
    return Hello(True, detail + "; data only, no protocol version on the wire", sender=sender)
