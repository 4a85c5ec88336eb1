"""``canopen``: a CiA 402 drive (frequency inverter or servo) turning the belt, over CANopen.

python-can carries the frames, the ``canopen`` package the SDO and NMT services. On connect the
driver selects the velocity mode (vl 0x6042/0x6044 or profile velocity 0x60FF/0x606C), makes
the drive a **heartbeat consumer** of this master (0x1016) and sets the **abort-connection
option** 0x6007 = 3, so the drive quick-stops when the master's heartbeat stops: a crashed or
killed controller stops the belt. The drive is brought to "ready to switch on" only; "operation
enabled" (the belt may move) comes with ``start``. SDO calls block, so they run in a thread.
"""

from __future__ import annotations

import asyncio
import enum
import logging
from typing import Any, ClassVar

import canopen
from canopen.objectdictionary import (
    INTEGER8,
    INTEGER16,
    INTEGER32,
    UNSIGNED8,
    UNSIGNED16,
    UNSIGNED32,
    ODArray,
    ODRecord,
    ODVariable,
)

from .contract import (
    BeltState,
    Treadmill,
    TreadmillError,
    TreadmillNoAnswer,
    TreadmillRefused,
    TreadmillStatus,
)
from .registry import TreadmillProfile

logger = logging.getLogger(__name__)

CONTROLWORD = 0x6040
STATUSWORD = 0x6041
MODES_OF_OPERATION = 0x6060
ABORT_CONNECTION_OPTION = 0x6007
CONSUMER_HEARTBEAT = 0x1016
PRODUCER_HEARTBEAT = 0x1017
VL_TARGET = 0x6042
VL_ACTUAL = 0x6044
VL_ACCELERATION = 0x6048
VL_DECELERATION = 0x6049
PV_TARGET = 0x60FF
PV_ACTUAL = 0x606C

CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_QUICK_STOP = 0x0002
CW_DISABLE_VOLTAGE = 0x0000
CW_FAULT_RESET = 0x0080

ABORT_QUICK_STOP = 3
NMT_OPERATIONAL = 0x05


class Cia402State(enum.Enum):
    """Statusword states as (mask, value), CiA 402."""

    NOT_READY = (0x4F, 0x00)
    SWITCH_ON_DISABLED = (0x4F, 0x40)
    READY_TO_SWITCH_ON = (0x6F, 0x21)
    SWITCHED_ON = (0x6F, 0x23)
    OPERATION_ENABLED = (0x6F, 0x27)
    QUICK_STOP_ACTIVE = (0x6F, 0x07)
    FAULT_REACTION_ACTIVE = (0x4F, 0x0F)
    FAULT = (0x4F, 0x08)

    @classmethod
    def from_statusword(cls, word: int) -> Cia402State:
        for state in cls:
            mask, value = state.value
            if word & mask == value:
                return state
        return cls.NOT_READY

    @property
    def statusword(self) -> int:
        return self.value[1]


class VelocityMode(enum.Enum):
    VL = ("velocity", 2, VL_TARGET, VL_ACTUAL)
    PV = ("profile-velocity", 3, PV_TARGET, PV_ACTUAL)

    def __init__(self, label: str, code: int, target: int, actual: int) -> None:
        self.label = label
        self.code = code
        self.target = target
        self.actual = actual

    @classmethod
    def named(cls, label: str) -> VelocityMode:
        for mode in cls:
            if mode.label == label:
                return mode
        raise TreadmillError(
            f"unknown CiA 402 velocity mode {label!r} (velocity, profile-velocity)"
        )


def _variable(name: str, index: int, data_type: int, subindex: int = 0) -> ODVariable:
    var = ODVariable(name, index, subindex)
    var.data_type = data_type
    var.access_type = "rw"
    var.default = 0
    return var


def cia402_object_dictionary() -> canopen.ObjectDictionary:
    """The objects this driver uses, for the master and for an emulated drive alike."""
    od = canopen.ObjectDictionary()
    for name, index, data_type in (
        ("Producer heartbeat time", PRODUCER_HEARTBEAT, UNSIGNED16),
        ("Abort connection option code", ABORT_CONNECTION_OPTION, INTEGER16),
        ("Controlword", CONTROLWORD, UNSIGNED16),
        ("Statusword", STATUSWORD, UNSIGNED16),
        ("vl target velocity", VL_TARGET, INTEGER16),
        ("vl velocity actual value", VL_ACTUAL, INTEGER16),
        ("Modes of operation", MODES_OF_OPERATION, INTEGER8),
        ("Target velocity", PV_TARGET, INTEGER32),
        ("Velocity actual value", PV_ACTUAL, INTEGER32),
    ):
        od.add_object(_variable(name, index, data_type))
    consumer = ODArray("Consumer heartbeat time", CONSUMER_HEARTBEAT)
    consumer.add_member(_variable("Number of entries", CONSUMER_HEARTBEAT, UNSIGNED8, 0))
    consumer.add_member(_variable("Consumer heartbeat time 1", CONSUMER_HEARTBEAT, UNSIGNED32, 1))
    od.add_object(consumer)
    for name, index in (
        ("vl velocity acceleration", VL_ACCELERATION),
        ("vl deceleration", VL_DECELERATION),
    ):
        record = ODRecord(name, index)
        record.add_member(_variable("Highest sub-index", index, UNSIGNED8, 0))
        record.add_member(_variable("Delta speed", index, UNSIGNED32, 1))
        record.add_member(_variable("Delta time", index, UNSIGNED16, 2))
        od.add_object(record)
    return od


class CanopenTreadmill(Treadmill):
    name: ClassVar[str] = "canopen"
    protocol: ClassVar[str] = "canopen"
    has_device_ramp = False

    def __init__(
        self,
        *,
        node_id: int,
        master_node_id: int,
        rpm_per_kmh: float,
        mode: VelocityMode = VelocityMode.VL,
        heartbeat_consumer_ms: int = 500,
        bus_options: dict[str, Any] | None = None,
        network: canopen.Network | None = None,
        sdo_timeout_s: float = 0.3,
    ) -> None:
        if rpm_per_kmh <= 0:
            raise TreadmillError("canopen profile: rpm_per_kmh must be > 0")
        self.node_id = node_id
        self.master_node_id = master_node_id
        self.rpm_per_kmh = rpm_per_kmh
        self.mode = mode
        self.heartbeat_consumer_ms = heartbeat_consumer_ms
        self.watchdog_s = heartbeat_consumer_ms / 1000.0
        self.resolution_kmh = 1.0 / rpm_per_kmh
        self.bus_options = bus_options or {}
        self.network = network
        self._read_only = False
        self._own_network = network is None
        self.sdo_timeout_s = sdo_timeout_s
        self.node: canopen.RemoteNode | None = None
        self._watchdog_readback: int | None = None

    @classmethod
    def from_profile(
        cls,
        profile: TreadmillProfile,
        *,
        can_interface: str | None = None,
        can_channel: str | None = None,
        node_id: int | None = None,
        network: canopen.Network | None = None,
        **_: Any,
    ) -> CanopenTreadmill:
        section = profile.section("canopen")
        bus = {
            "interface": can_interface or section.get("interface", "socketcan"),
            "channel": can_channel or section.get("channel", "can0"),
        }
        if "bitrate" in section:
            bus["bitrate"] = int(section["bitrate"])
        try:
            return cls(
                node_id=int(node_id or section["node_id"]),
                master_node_id=int(section.get("master_node_id", 0x7F)),
                rpm_per_kmh=float(section["rpm_per_kmh"]),
                mode=VelocityMode.named(str(section.get("mode", "velocity"))),
                heartbeat_consumer_ms=int(section.get("heartbeat_consumer_ms", 500)),
                bus_options=bus,
                network=network,
            )
        except KeyError as exc:
            raise TreadmillError(f"profile {profile.name}: [canopen] needs {exc}") from None

    # -- SDO ------------------------------------------------------------------------------

    def _node(self) -> canopen.RemoteNode:
        if self.node is None:
            raise TreadmillError("canopen: not connected")
        return self.node

    async def _write(self, index: int, value: int, subindex: int | None = None) -> None:
        await asyncio.to_thread(self._write_blocking, index, value, subindex)

    def _write_blocking(self, index: int, value: int, subindex: int | None) -> None:
        if self._read_only:
            raise TreadmillError(f"canopen node {self.node_id}: connected read-only, no writes")
        node = self._node()
        try:
            entry = node.sdo[index] if subindex is None else node.sdo[index][subindex]
            entry.raw = value
        except canopen.SdoAbortedError as exc:
            raise TreadmillRefused(
                f"canopen node {self.node_id}: write {value} to {index:#06x} refused ({exc})"
            ) from None
        except canopen.SdoCommunicationError as exc:
            raise TreadmillNoAnswer(f"canopen node {self.node_id}: no SDO answer ({exc})") from None

    async def _read(self, index: int, subindex: int | None = None) -> int:
        return await asyncio.to_thread(self._read_blocking, index, subindex)

    def _read_blocking(self, index: int, subindex: int | None) -> int:
        node = self._node()
        try:
            entry = node.sdo[index] if subindex is None else node.sdo[index][subindex]
            return int(entry.raw)
        except canopen.SdoAbortedError as exc:
            raise TreadmillRefused(
                f"canopen node {self.node_id}: read of {index:#06x} refused ({exc})"
            ) from None
        except canopen.SdoCommunicationError as exc:
            raise TreadmillNoAnswer(f"canopen node {self.node_id}: no SDO answer ({exc})") from None

    async def _state(self) -> Cia402State:
        return Cia402State.from_statusword(await self._read(STATUSWORD))

    async def _wait_for_state(self, wanted: Cia402State, timeout_s: float = 0.5) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while (state := await self._state()) is not wanted:
            if state in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE):
                raise TreadmillRefused(f"canopen node {self.node_id}: drive in fault")
            if loop.time() > deadline:
                raise TreadmillRefused(
                    f"canopen node {self.node_id}: drive stays {state.name}, not {wanted.name}"
                )
            await asyncio.sleep(0.01)

    # -- contract -------------------------------------------------------------------------

    async def connect(self) -> None:
        await self._open()
        self._read_only = False
        assert self.network is not None and self.node is not None
        self.node.nmt.send_command(0x80)  # this node only: pre-operational for configuration
        await self._write(MODES_OF_OPERATION, self.mode.code)
        await self._arm_watchdog()
        self.node.nmt.send_command(0x01)  # operational
        state = await self._state()
        if state in (Cia402State.SWITCH_ON_DISABLED, Cia402State.SWITCHED_ON):
            await self._write(CONTROLWORD, CW_SHUTDOWN)  # ready to switch on; motor off

    async def connect_read_only(self) -> None:
        # SDO reads only: no NMT command, no heartbeat, so a running belt's drive sees nothing
        await self._open()
        self._read_only = True

    async def _open(self) -> None:
        if self.network is None:
            self.network = canopen.Network()
            self.network.NOTIFIER_CYCLE = 0.1  # close within 0.1 s, not the default 1 s
        if self._own_network:
            try:
                await asyncio.to_thread(self.network.connect, **self.bus_options)
            except Exception as exc:  # python-can raises many types for a missing bus
                raise TreadmillNoAnswer(
                    f"canopen: cannot open CAN bus {self.bus_options}: {exc}"
                ) from None
        self.node = canopen.RemoteNode(self.node_id, cia402_object_dictionary())
        self.node.sdo.RESPONSE_TIMEOUT = self.sdo_timeout_s
        self.network.add_node(self.node)

    async def _arm_watchdog(self) -> None:
        await self.heartbeat()  # the drive starts monitoring on the first heartbeat it hears
        await self._write(ABORT_CONNECTION_OPTION, ABORT_QUICK_STOP)
        consumer = (self.master_node_id << 16) | self.heartbeat_consumer_ms
        await self._write(CONSUMER_HEARTBEAT, consumer, 1)
        readback = await self._read(CONSUMER_HEARTBEAT, 1)
        if readback != consumer or await self._read(ABORT_CONNECTION_OPTION) != ABORT_QUICK_STOP:
            raise TreadmillRefused(
                f"canopen node {self.node_id}: heartbeat consumer / abort option did not read back"
            )
        self._watchdog_readback = readback

    async def close(self) -> None:
        if self.network is not None and self.node is not None:
            self.network.nodes.pop(self.node_id, None)
        self.node = None
        if self._own_network and self.network is not None:
            await asyncio.to_thread(self.network.disconnect)
            self.network = None

    async def configure_ramp(self, accel_mps2: float) -> bool:
        if self.mode is not VelocityMode.VL:
            return False  # pv ramp units are device-specific: ramp in software
        rpm_per_s = max(1, round(accel_mps2 * 3.6 * self.rpm_per_kmh))
        for index in (VL_ACCELERATION, VL_DECELERATION):
            await self._write(index, rpm_per_s, 1)
            await self._write(index, 1, 2)
        return True

    async def set_speed(self, kmh: float) -> float:
        rpm = round(kmh * self.rpm_per_kmh)
        await self._write(self.mode.target, rpm)
        return rpm / self.rpm_per_kmh

    async def read_speed(self) -> float:
        return await self._read(self.mode.actual) / self.rpm_per_kmh

    async def start(self) -> None:
        state = await self._state()
        if state is Cia402State.SWITCH_ON_DISABLED:
            await self._write(CONTROLWORD, CW_SHUTDOWN)
            await self._wait_for_state(Cia402State.READY_TO_SWITCH_ON)
        await self._write(CONTROLWORD, CW_SWITCH_ON)
        await self._wait_for_state(Cia402State.SWITCHED_ON)
        await self._write(CONTROLWORD, CW_ENABLE_OPERATION)
        await self._wait_for_state(Cia402State.OPERATION_ENABLED)
        await self._write(self.mode.target, 0)  # some drives clear it on enable; be explicit

    async def stop(self, success: bool = True) -> None:
        await self._write(CONTROLWORD, CW_SHUTDOWN if success else CW_QUICK_STOP)

    async def status(self) -> TreadmillStatus:
        state = await self._state()
        actual = await self.read_speed()
        target = await self._read(self.mode.target) / self.rpm_per_kmh
        if state in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE):
            belt = BeltState.FAULT
        elif state is Cia402State.OPERATION_ENABLED:
            belt = BeltState.RUNNING
        else:
            belt = BeltState.STOPPED
        return TreadmillStatus(
            state=belt,
            actual_kmh=actual,
            target_kmh=target,
            watchdog_armed=self._watchdog_readback is not None,
            detail=state.name.lower(),
        )

    async def heartbeat(self) -> None:
        if self.network is None:
            raise TreadmillError("canopen: not connected")
        try:
            self.network.send_message(0x700 + self.master_node_id, bytes([NMT_OPERATIONAL]))
        except Exception as exc:  # python-can's CanError family and OS errors
            raise TreadmillNoAnswer(f"canopen: heartbeat not sent ({exc})") from None

    async def reset_fault(self) -> None:
        await self._write(CONTROLWORD, CW_DISABLE_VOLTAGE)
        await self._write(CONTROLWORD, CW_FAULT_RESET)
