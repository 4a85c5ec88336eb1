"""``mocapbench doctor`` for CapturyLive: the RemoteCaptury TCP port (2101) sends its actors
on connect; the joint layout version of the actor packet is the protocol version we judge."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from mocapbench.adapters.netcheck.model import Hello, WirePlan
from mocapbench.adapters.netcheck.wire import Endpoint, NoAnswer, TcpExchange

from . import codec
from .codec import ACTOR_TYPES, Actor, CapturyDecodeError, Framerate, PacketType, Request
from .emulator import DEFAULT_PORT

_RIGHT_PORT = f"RemoteCaptury is TCP {DEFAULT_PORT} (-o port={DEFAULT_PORT})"


def wire_plan(options: Mapping[str, Any]) -> WirePlan:
    return WirePlan(
        vendor="RemoteCaptury", server=str(options["host"]), server_port=int(options["port"])
    )


class _FirstActor:
    def __init__(self) -> None:
        self.rate_hz: float | None = None

    def __call__(self, received: bytearray) -> Actor | None:
        for packet in codec.split_packets(received):  # consumes what it has read
            message = codec.decode(packet)
            if isinstance(message, Framerate):
                self.rate_hz = message.hz
            if isinstance(message, Actor):
                return message
        return None


async def hello(plan: WirePlan, timeout_s: float) -> Hello:
    assert plan.server is not None and plan.server_port is not None
    endpoint = Endpoint(plan.server, plan.server_port, "tcp")
    first_actor = _FirstActor()
    try:
        async with TcpExchange(endpoint, timeout_s) as talk:
            talk.send(codec.encode(Request(PacketType.GET_FRAMERATE)))
            actor = await talk.read_until(first_actor)
    except NoAnswer as exc:
        fix = (
            "track someone in CapturyLive (no actor, no description)"
            if exc.cause == "silent"
            else "start CapturyLive; " + _RIGHT_PORT
        )
        return Hello(False, f"RemoteCaptury: {exc}", fix)
    except CapturyDecodeError as exc:
        return Hello(False, f"{endpoint} does not speak RemoteCaptury ({exc})", _RIGHT_PORT)
    layouts = sorted(ACTOR_TYPES.values())
    if actor.version not in layouts:
        return Hello(
            False,
            f"actor {actor.name!r}: joint layout {actor.version}, not one mocapbench reads",
            "update mocapbench, or stream an older actor layout from CapturyLive",
            version=str(actor.version),
        )
    return Hello(
        True,
        f"RemoteCaptury actor {actor.name!r} ({actor.num_joints} joints, layout {actor.version}; "
        "mocapbench speaks it)",
        version=str(actor.version),
    )
