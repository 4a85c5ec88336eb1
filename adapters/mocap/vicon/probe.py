"""``mocapbench doctor`` for Vicon DataStream: TCP 801 and its greeting (the ObjectEnums
packet that lists the object types the server offers; DataStream names no version number,
so what we speak is judged by the types we need)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from mocapbench.adapters.netcheck.model import Hello, WirePlan
from mocapbench.adapters.netcheck.wire import Endpoint, NoAnswer, TcpExchange

from .client import DEFAULT_PORT, REQUIRED_TYPES, TRACKER_UDP_PORT
from .codec import HEADER, ObjectEnums, ObjectType, ViconDecodeError, VObject, decode_body
from .codec import packet_length as body_length

_RIGHT_PORT = (
    f"DataStream is TCP {DEFAULT_PORT} (-o port={DEFAULT_PORT}); 3883 is the SDK's legacy "
    f"multicast port and {TRACKER_UDP_PORT} Tracker's UDP object stream"
)


def wire_plan(options: Mapping[str, Any]) -> WirePlan:
    host, port = str(options["host"]), int(options["port"])
    if host.count(":") == 1:  # "HOST:PORT", as the SDK's Connect takes it
        host, _, port_text = host.partition(":")
        port = int(port_text)
    return WirePlan(vendor="Vicon DataStream", server=host, server_port=port)


def _first_packet(received: bytearray) -> list[VObject] | None:
    if len(received) < HEADER.size:
        return None
    length = body_length(bytes(received[: HEADER.size]))
    if len(received) < HEADER.size + length:
        return None
    return decode_body(bytes(received[HEADER.size : HEADER.size + length]))


async def hello(plan: WirePlan, timeout_s: float) -> Hello:
    assert plan.server is not None and plan.server_port is not None
    endpoint = Endpoint(plan.server, plan.server_port, "tcp")
    start_server = "start Nexus, Tracker or Shogun with DataStream enabled; " + _RIGHT_PORT
    try:
        async with TcpExchange(endpoint, timeout_s) as talk:
            objects = await talk.read_until(_first_packet)
    except NoAnswer as exc:
        return Hello(False, f"Vicon DataStream: {exc}", start_server)
    except ViconDecodeError as exc:
        return Hello(False, f"{endpoint} does not speak Vicon DataStream ({exc})", _RIGHT_PORT)
    offer = next((o for o in objects if isinstance(o, ObjectEnums)), None)
    if offer is None:
        return Hello(False, f"{endpoint}: the greeting lists no object types", _RIGHT_PORT)
    missing = REQUIRED_TYPES - offer.enums
    if missing:
        names = ", ".join(ObjectType(t).name for t in sorted(missing))
        return Hello(
            False,
            f"{endpoint} offers {len(offer.enums)} object types but not {names}",
            "switch segment data on in the Vicon software (or update it: an older DataStream "
            "than mocapbench speaks)",
            version=f"{len(offer.enums)} object types",
        )
    return Hello(
        True,
        f"Vicon DataStream greeting: {len(offer.enums)} object types offered, "
        "subjects and global segments among them (mocapbench speaks it)",
        version=f"{len(offer.enums)} object types",
    )
