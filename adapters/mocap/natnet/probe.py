"""``mocapbench doctor`` for NatNet: the wires Motive's stream uses and its hello
(NAT_CONNECT answered by NAT_SERVERINFO, which names the NatNet version and the data path)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from mocapbench.adapters.netcheck.model import Hello, WirePlan
from mocapbench.adapters.netcheck.wire import Endpoint, NoAnswer, udp_request

from . import codec
from .client import CLIENT_NATNET_VERSION, DEFAULT_MULTICAST_GROUP
from .codec import OLDEST_DECODABLE, SUPPORTED_BITSTREAMS, MessageId, SenderInfo, ServerInfo
from .emulator import DEFAULT_DATA_PORT

NEWEST_SPOKEN = max(SUPPORTED_BITSTREAMS)
_START_STREAMING = (
    "start Motive and enable its streaming (Settings > Streaming, Local Interface = the address "
    "facing this PC)"
)


def wire_plan(options: Mapping[str, Any]) -> WirePlan:
    multicast = options.get("multicast")
    group = options.get("multicast_group") or DEFAULT_MULTICAST_GROUP
    data_port = int(options.get("data_port") or DEFAULT_DATA_PORT)
    return WirePlan(
        vendor="NatNet",
        server=str(options["server"]),
        server_port=int(options["command_port"]),
        server_transport="udp",
        port_option="command_port",
        local_udp_ports=() if multicast is False else (data_port,),
        multicast_group=None if multicast is False else group,
        local_address=options.get("local_address"),
        local_address_option="local_address",
    )


def speaks(version: codec.Version) -> bool:
    """mocapbench decodes this NatNet version."""
    return version >= OLDEST_DECODABLE and version[:2] <= NEWEST_SPOKEN[:2]


async def hello(plan: WirePlan, timeout_s: float) -> Hello:
    assert plan.server is not None and plan.server_port is not None
    endpoint = Endpoint(plan.server, plan.server_port, "udp")
    ask = SenderInfo(MessageId.CONNECT, "mocapbench doctor", (0, 1, 0, 0), CLIENT_NATNET_VERSION)
    local = plan.local_address if plan.local_address not in (None, "0.0.0.0") else None
    try:
        answer = await udp_request(endpoint, codec.encode(ask), timeout_s, local)
    except NoAnswer as exc:
        fix = _START_STREAMING + ", or correct -o server= and -o command_port= (default 1510)"
        return Hello(False, f"NatNet: {exc}", fix)
    except OSError as exc:  # local_address is not an address of this host
        return Hello(
            False,
            f"NatNet: cannot send from {local}: {exc}",
            "set -o local_address= to an address of this PC",
        )
    try:
        info = codec.decode(answer, None)
    except codec.NatNetError as exc:
        return Hello(
            False,
            f"{endpoint} answered, but not as a NatNet server ({exc})",
            "point -o server= and -o command_port= at Motive (default command port 1510)",
        )
    if not isinstance(info, ServerInfo):
        return Hello(
            False,
            f"{endpoint} answered NAT_CONNECT with {type(info).__name__}, not server info",
            "point -o server= and -o command_port= at Motive (default command port 1510)",
        )
    version = info.natnet_version
    about = f"{info.app_name} {'.'.join(map(str, info.app_version))}, NatNet {version}"
    if not speaks(version):
        return Hello(
            False,
            f"{about}: mocapbench speaks NatNet {OLDEST_DECODABLE} to {NEWEST_SPOKEN}",
            "set Motive's streaming to a NatNet version from "
            f"{OLDEST_DECODABLE} to {NEWEST_SPOKEN} (Settings > Streaming > Advanced)",
            version=str(version),
        )
    path = (
        f"multicast {info.multicast_group}:{info.data_port}"
        if info.is_multicast
        else "unicast"
        if info.is_multicast is not None
        else "data path not announced (NatNet < 3)"
    )
    return Hello(
        True,
        f"{about} (mocapbench speaks it); data: {path}",
        version=str(version),
        multicast_group=info.multicast_group if info.is_multicast else None,
        data_port=info.data_port if info.is_multicast else None,
        extra={"multicast": info.is_multicast},
    )
