"""The diagnosis of one mocap source, step by step, in the order a technician would check:
interfaces and route, subnet, the local address the source binds, local ports, the vendor
server's hello, multicast membership, datagrams arriving, and the stream itself."""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import inspect
import ipaddress
import logging
import os
import socket
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

from mocapbench.adapters.mocap.source import open_source, source_factory
from mocapbench.adapters.net import open_udp_receiver
from mocapbench.motion import Frame, MocapbenchError, Skeleton

from .host import (
    Interface,
    firewall_fix,
    interface_with_address,
    local_interfaces,
    port_owners,
    resolve_ipv4,
    route_source,
)
from .model import Hello, Step, WirePlan, not_checked
from .wire import receive_datagrams

logger = logging.getLogger(__name__)

#: the sources with a hello probe next to their codec
PROBES = {
    "natnet": "mocapbench.adapters.mocap.natnet.probe",
    "vicon": "mocapbench.adapters.mocap.vicon.probe",
    "qualisys": "mocapbench.adapters.mocap.qualisys.probe",
    "captury": "mocapbench.adapters.mocap.captury.probe",
    "dtrack": "mocapbench.adapters.mocap.dtrack.probe",
}
_ANY = (None, "", "0.0.0.0")


@dataclass
class Diagnosis:
    """The steps of one source's diagnosis, and what the stream step received (for the
    coordinate checks that follow it)."""

    source: str
    steps: list[Step] = field(default_factory=list)
    skeleton: Skeleton | None = None
    frames: list[Frame] = field(default_factory=list)
    nominal_rate_hz: float | None = None

    @property
    def ok(self) -> bool:
        return bool(self.steps) and all(step.ok is True for step in self.steps)

    def as_dict(self) -> dict[str, Any]:
        return {"source": self.source, "ok": self.ok, "steps": [s.as_dict() for s in self.steps]}


def source_options(source: str, options: dict[str, Any]) -> dict[str, Any]:
    """``options`` over the defaults of the source's own signature (what it would use)."""
    factory = source_factory(source)
    defaults = {
        name: parameter.default
        for name, parameter in inspect.signature(factory).parameters.items()
        if parameter.default is not inspect.Parameter.empty
    }
    return {**defaults, **options}


def _probe(source: str) -> ModuleType | None:
    module = PROBES.get(source)
    return importlib.import_module(module) if module else None


@dataclass
class _Context:
    plan: WirePlan
    interfaces: list[Interface]
    server_ip: str | None = None
    facing: Interface | None = None  # the interface that routes to the server
    hello: Hello | None = None
    seen_sender: str | None = None  # where a running station's datagrams come from


async def diagnose(
    source: str,
    options: dict[str, Any],
    *,
    timeout_s: float = 2.0,
    stream_s: float = 3.0,
    rate_tolerance: float = 0.05,
    passive: bool = False,
    own_pids: frozenset[int] = frozenset(),
    seen_sender: str | None = None,
) -> Diagnosis:
    """Every step for ``source`` opened with ``options``; raises only for a source name or
    options that cannot be used at all (a SourceError the CLI shows in one line).

    ``passive``: beside a station that has the source open (the API), nothing that would take
    its data is done: no listening on its ports, no stream of our own (the station's own
    stream health tells those); ``own_pids`` hold its ports without being "another process";
    ``seen_sender`` is the host the station's datagrams come from, the server of a push stream
    configured without one (DTrack without ``controller``).
    """
    diagnosis = Diagnosis(source)
    probe = _probe(source)
    if probe is None:  # no wires of its own to check (zmq, the Vicon SDK): the stream tells
        logger.info("doctor: no network probe for %r, the stream steps only", source)
        if not passive:
            await _stream_steps(diagnosis, source, options, stream_s, rate_tolerance)
        return diagnosis
    plan: WirePlan = probe.wire_plan(source_options(source, options))
    ctx = _Context(plan, local_interfaces(), seen_sender=seen_sender)
    data_only = getattr(probe, "DATA_ONLY", False)
    if data_only and not passive:  # its sender is learned from the data
        ctx.hello = await probe.hello(plan, timeout_s)
    steps = diagnosis.steps
    steps.append(_route_step(ctx))
    steps.append(_subnet_step(ctx))
    if plan.local_address_option:
        steps.append(_local_address_step(ctx))
    ours = own_pids | {os.getpid()}
    steps += [_port_step(plan, port, ours) for port in plan.local_udp_ports]
    if data_only and passive:
        pass  # the station's stream health shows whether its data arrives
    elif ctx.hello is None:
        if _any_red(steps):
            steps.append(not_checked("hello", "Server hello"))
        else:
            ctx.hello = await probe.hello(plan, timeout_s)
    if ctx.hello is not None:
        steps.append(_hello_step(ctx.hello, plan))
    group = plan.multicast_group
    if ctx.hello is not None and ctx.hello.extra.get("multicast") is False:
        group = None  # the server said: unicast
    elif ctx.hello is not None and ctx.hello.multicast_group:
        group = ctx.hello.multicast_group
    hello_missing = ctx.hello is None and not (data_only and passive)
    if group and (hello_missing or (ctx.hello is not None and not ctx.hello.ok)):
        steps.append(not_checked("multicast", f"Multicast group {group} joined"))
    elif group:
        steps.append(_multicast_step(ctx, group))
        if not data_only and not passive:
            port = (ctx.hello.data_port if ctx.hello else None) or plan.local_udp_ports[0]
            steps.append(await _datagram_step(ctx, group, port, timeout_s))
    if passive:
        return diagnosis
    if _any_red(steps):
        steps.append(not_checked("frames", "Frames at the expected rate"))
        steps.append(not_checked("skeleton", "Skeleton recognised"))
        return diagnosis
    await _stream_steps(diagnosis, source, options, stream_s, rate_tolerance)
    return diagnosis


def _any_red(steps: list[Step]) -> bool:
    return any(step.ok is False for step in steps)


# -- the network ----------------------------------------------------------------------------


def _listing(interfaces: list[Interface]) -> str:
    return ", ".join(i.describe() for i in interfaces) or "none with an IPv4 address"


def _route_step(ctx: _Context) -> Step:
    key, label = "route", "Interface that routes to the server"
    server = ctx.plan.server or (ctx.hello.sender if ctx.hello else None) or ctx.seen_sender
    if server is None:
        return Step(
            key,
            label,
            None,
            f"the sender is unknown until data arrives (interfaces: {_listing(ctx.interfaces)})",
            "give -o controller=HOST (the DTrack controller) to check the route to it",
        )
    try:
        ctx.server_ip = resolve_ipv4(server)
    except (socket.gaierror, UnicodeError):
        return Step(
            key,
            label,
            False,
            f"the server name {server!r} does not resolve",
            "give the server's IP address instead of its name",
        )
    try:
        source_address = route_source(ctx.server_ip)
    except OSError as exc:
        return Step(
            key,
            label,
            False,
            f"no route to {ctx.server_ip} ({exc.strerror or exc}); interfaces: "
            f"{_listing(ctx.interfaces)}",
            "connect the network card that faces the capture system (or correct the server "
            "address)",
        )
    ctx.facing = interface_with_address(source_address, ctx.interfaces)
    name = ctx.facing.describe() if ctx.facing else source_address
    learned = "" if server != ctx.seen_sender else " (the sender of the station's datagrams)"
    return Step(
        key,
        label,
        True,
        f"{name} routes to {ctx.server_ip}{learned}; interfaces: {_listing(ctx.interfaces)}",
    )


def _is_loopback(address: str | None) -> bool:
    return address is not None and ipaddress.IPv4Address(address).is_loopback


def _subnet_step(ctx: _Context) -> Step:
    key, label = "subnet", "Server and this PC on one subnet"
    if ctx.server_ip is None:
        return not_checked(key, label, "the server's address is not known")
    if _is_loopback(ctx.server_ip):
        return Step(key, label, True, f"{ctx.server_ip} is this PC (loopback)")
    facing = ctx.facing
    if facing is None:
        return not_checked(key, label, "no local interface routes to the server")
    if facing.holds(ctx.server_ip):
        return Step(key, label, True, f"{ctx.server_ip} is on {facing.name}'s {facing.network}")
    return Step(
        key,
        label,
        False,
        f"{ctx.server_ip} is not on {facing.name}'s subnet {facing.network}: the traffic goes "
        "through a router (which drops multicast)",
        f"give this PC an address in the server's subnet on {facing.name} (or the server one "
        f"in {facing.network})",
    )


def _local_address_step(ctx: _Context) -> Step:
    plan = ctx.plan
    key, label = "local_address", f"Local address (-o {plan.local_address_option})"
    configured = plan.local_address
    if configured in _ANY:
        return Step(key, label, True, "any interface (the system's choice)")
    assert configured is not None
    own = interface_with_address(configured, ctx.interfaces)
    if own is None:
        return Step(
            key,
            label,
            False,
            f"{configured} is not an address of this PC ({_listing(ctx.interfaces)})",
            f"set -o {plan.local_address_option}= to the address of the interface facing the "
            "capture system",
        )
    facing = ctx.facing
    if facing is None or facing.name == own.name or _is_loopback(ctx.server_ip):
        return Step(key, label, True, f"{configured} is {own.name}'s address")
    return Step(
        key,
        label,
        False,
        f"{configured} is {own.name}'s address, but the server is reached through {facing.name}",
        f"set -o {plan.local_address_option}={facing.address} ({facing.name}, the interface "
        "facing the server)",
    )


def _port_step(plan: WirePlan, port: int, ours: frozenset[int]) -> Step:
    key, label = f"port_{port}", f"UDP port {port} free on this PC"
    owners = port_owners("udp", port)
    if owners is None:
        return Step(key, label, True, "this system does not say who holds ports (not Linux)")
    others = [owner for owner in owners if owner.pid not in ours]
    if not others:
        return Step(key, label, True, f"no other process holds udp port {port}")
    names = ", ".join(owner.describe() for owner in others)
    if plan.multicast_group:
        return Step(
            key, label, True, f"shared with {names} (multicast: each socket gets every datagram)"
        )
    return Step(
        key,
        label,
        False,
        f"udp port {port} is held by {names}: it would get the datagrams instead of mocapbench",
        f"stop {names}, or give this source another port (-o {plan.port_option}=)",
    )


def _hello_step(hello: Hello, plan: WirePlan) -> Step:
    label = f"{plan.vendor} server hello" + (f" (version {hello.version})" if hello.version else "")
    fix = hello.fix
    if not hello.ok and "no datagram" in hello.detail:
        fix = firewall_fix(plan.local_udp_ports[0]) or fix
    return Step("hello", label, hello.ok, hello.detail, fix)


def _membership_interface(ctx: _Context, group: str) -> Interface | None:
    """The interface a membership of ``group`` goes on: the configured local address's, or
    (any address) the one the kernel's route to the group names."""
    configured = ctx.plan.local_address
    if configured not in _ANY:
        assert configured is not None
        return interface_with_address(configured, ctx.interfaces)
    try:
        return interface_with_address(route_source(group), ctx.interfaces)
    except OSError:
        return None


def _multicast_step(ctx: _Context, group: str) -> Step:
    key, label = "multicast", f"Multicast group {group} joined on the right interface"
    joined = _membership_interface(ctx, group)
    option = ctx.plan.local_address_option
    facing = ctx.facing
    if joined is None:
        where = facing.address if facing else "ADDRESS"
        return Step(
            key,
            label,
            False,
            f"no interface takes the membership of {group} (no multicast route)",
            f"set -o {option}={where} (the interface facing the server)",
        )
    if facing is None or facing.name == joined.name or _is_loopback(ctx.server_ip):
        return Step(key, label, True, f"joined on {joined.describe()}")
    how = (
        "-o " + option + "=" + str(ctx.plan.local_address)
        if ctx.plan.local_address not in _ANY
        else "the kernel's multicast route"
    )
    return Step(
        key,
        label,
        False,
        f"{group} would be joined on {joined.name} ({how}), but the server is reached "
        f"through {facing.name}",
        f"set -o {option}={facing.address} so the group is joined on {facing.name}",
    )


async def _datagram_step(ctx: _Context, group: str, port: int, timeout_s: float) -> Step:
    key, label = "datagrams", f"Datagrams arriving on {group}:{port}"
    interface = ctx.facing.address if ctx.facing else None
    try:
        sock = open_udp_receiver(group, port, interface)
    except MocapbenchError as exc:
        return Step(key, label, False, str(exc), f"free udp port {port} on this PC")
    with sock:
        received = await receive_datagrams(sock, timeout_s, limit=3)
    if received:
        senders = ", ".join(sorted({sender for _, sender in received}))
        return Step(key, label, True, f"{len(received)} datagrams from {senders}")
    return Step(
        key,
        label,
        False,
        f"no datagram in {timeout_s:g} s on {group}:{port}, joined on "
        f"{ctx.facing.name if ctx.facing else 'any interface'}",
        firewall_fix(port)
        or "the server does not send to this group and port: check the multicast group and data "
        "port in its streaming settings, and IGMP snooping on the switch",
    )


# -- the stream -----------------------------------------------------------------------------


async def _stream_steps(
    diagnosis: Diagnosis,
    source: str,
    options: dict[str, Any],
    stream_s: float,
    rate_tolerance: float,
) -> None:
    frames_label, skeleton_label = "Frames at the expected rate", "Skeleton recognised"
    try:
        mocap = open_source(source, **options)
        async with mocap:
            diagnosis.skeleton = mocap.skeleton
            await _collect(mocap.frames(), diagnosis.frames, stream_s)
            snapshot = mocap.health.snapshot()
            diagnosis.skeleton = mocap.skeleton
            diagnosis.nominal_rate_hz = mocap.rate_hz
    except (MocapbenchError, OSError) as exc:
        diagnosis.steps.append(
            Step(
                "frames",
                frames_label,
                False,
                f"{source}: {exc}",
                "fix what the message names (the steps above passed)",
            )
        )
        diagnosis.steps.append(not_checked("skeleton", skeleton_label, "no stream"))
        return
    diagnosis.steps.append(
        _rate_step(len(diagnosis.frames), snapshot.rate_hz, mocap.rate_hz, stream_s, rate_tolerance)
    )
    diagnosis.steps.append(_skeleton_step(diagnosis.skeleton))


async def _collect(frames: Any, into: list[Frame], seconds: float) -> None:
    async def pull() -> None:
        async for frame in frames:
            into.append(frame)

    with contextlib.suppress(TimeoutError):  # the window is over
        await asyncio.wait_for(pull(), seconds)


def _rate_step(
    count: int, measured: float, nominal: float | None, seconds: float, tolerance: float
) -> Step:
    key, label = "frames", "Frames at the expected rate"
    if count < 2:
        return Step(
            key,
            label,
            False,
            f"{count} frame(s) in {seconds:g} s: the server answers but sends no frames",
            "start the live stream in the mocap software and put the subject in the volume",
        )
    if not nominal:
        return Step(key, label, True, f"{count} frames in {seconds:g} s, {measured:.1f} Hz")
    detail = f"{count} frames in {seconds:g} s, {measured:.1f} Hz (nominal {nominal:g} Hz)"
    if abs(measured / nominal - 1.0) > tolerance:
        return Step(
            key,
            label,
            False,
            detail,
            "frames are lost or late: use a wired link to the capture system and close what "
            "loads this PC",
        )
    return Step(key, label, True, detail)


def _skeleton_step(skeleton: Skeleton | None) -> Step:
    key, label = "skeleton", "Skeleton recognised"
    if skeleton is None or skeleton.n_joints == 0:
        return Step(
            key,
            label,
            False,
            "the server described no skeleton",
            "create (or calibrate) the subject's skeleton in the mocap software and stream it",
        )
    names = ", ".join(skeleton.names[:4])
    return Step(key, label, True, f"{skeleton.n_joints} joints ({names}, ...)")
