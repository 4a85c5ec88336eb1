"""``mocapbench doctor`` for QTM RT: the little-endian TCP port's welcome, the protocol
version we ask for (``Version 1.25``) and QTM's own version."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from mocapbench.adapters.netcheck.model import Hello, WirePlan
from mocapbench.adapters.netcheck.wire import Endpoint, NoAnswer, TcpExchange

from .client import DEFAULT_PORT, PROTOCOL_VERSION, WELCOME
from .codec import Packet, PacketSplitter, PacketType, QtmDecodeError, decode_text, encode_text

_RIGHT_PORT = f"QTM's little-endian RT port is {DEFAULT_PORT} (-o port={DEFAULT_PORT})"


def wire_plan(options: Mapping[str, Any]) -> WirePlan:
    udp_port = options.get("udp_port")
    return WirePlan(
        vendor="QTM RT",
        server=str(options["host"]),
        server_port=int(options["port"]),
        local_udp_ports=(int(udp_port),) if udp_port else (),
        version=str(options.get("version") or PROTOCOL_VERSION),
    )


class _TextAnswers:
    """The text packets of a QTM RT byte stream, one at a time (data packets skipped)."""

    def __init__(self) -> None:
        self._splitter = PacketSplitter()
        self._texts: list[str] = []
        self._fed = 0

    def __call__(self, received: bytearray) -> str | None:
        fresh = bytes(received[self._fed :])
        self._fed = len(received)
        packets: list[Packet] = self._splitter.feed(fresh) if fresh else []
        for packet in packets:
            if packet.type in (PacketType.COMMAND, PacketType.ERROR):
                self._texts.append(decode_text(packet.body))
        return self._texts.pop(0) if self._texts else None


async def hello(plan: WirePlan, timeout_s: float) -> Hello:
    assert plan.server is not None and plan.server_port is not None
    version = plan.version or PROTOCOL_VERSION
    endpoint = Endpoint(plan.server, plan.server_port, "tcp")
    answers = _TextAnswers()
    try:
        async with TcpExchange(endpoint, timeout_s) as talk:
            welcome = await talk.read_until(answers)
            if not welcome.startswith(WELCOME):
                return Hello(False, f"{endpoint} greeted {welcome[:60]!r}, not as QTM", _RIGHT_PORT)
            talk.send(encode_text(PacketType.COMMAND, f"Version {version}"))
            set_version = await talk.read_until(answers)
            talk.send(encode_text(PacketType.COMMAND, "QTMVersion"))
            qtm = await talk.read_until(answers)
    except NoAnswer as exc:
        return Hello(False, f"QTM RT: {exc}", "start QTM with real-time output on; " + _RIGHT_PORT)
    except QtmDecodeError as exc:
        return Hello(False, f"{endpoint} does not speak QTM RT ({exc})", _RIGHT_PORT)
    if set_version != f"Version set to {version}":
        return Hello(
            False,
            f"{qtm}: refused RT protocol {version} ({set_version!r})",
            f"set -o version={PROTOCOL_VERSION} (mocapbench speaks RT 1.25; a QTM that refuses "
            "it is too old: update QTM)",
            version=version,
        )
    return Hello(True, f"{qtm}: RT protocol {version} accepted", version=version)
