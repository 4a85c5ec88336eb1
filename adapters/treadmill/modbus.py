"""``modbus-tcp`` and ``modbus-rtu``: a treadmill drive (VFD or belt controller) over Modbus.

pymodbus 3.x (``device_id=``, keyword-only request arguments; tested range pinned in the
``modbus`` extra). The register map comes from the profile (:mod:`.modbus_map`). On connect the
driver writes the profile's comm-loss timeout into the drive so that the *drive* stops the belt
when this process goes silent; the heartbeat re-writes the setpoint because many drives reset
that timer on writes only.
"""

from __future__ import annotations

import logging
from collections.abc import Collection
from typing import Any, ClassVar

from pymodbus import FramerType
from pymodbus.client import AsyncModbusSerialClient, AsyncModbusTcpClient
from pymodbus.exceptions import ModbusException

from .contract import (
    BeltState,
    Treadmill,
    TreadmillError,
    TreadmillNoAnswer,
    TreadmillRefused,
    TreadmillStatus,
)
from .modbus_map import ModbusRegisterMap, StatusCondition, Table
from .registry import TreadmillProfile

logger = logging.getLogger(__name__)

ModbusClient = AsyncModbusTcpClient | AsyncModbusSerialClient
_MAX_BLOCK = 32  # read nearby registers in one request


class ModbusTreadmill(Treadmill):
    protocol: ClassVar[str] = "modbus"

    def __init__(self, client: ModbusClient, register_map: ModbusRegisterMap, where: str) -> None:
        self.client = client
        self.map = register_map
        self.where = where
        self._read_only = False
        self.resolution_kmh = register_map.resolution_kmh
        self.watchdog_s = (
            register_map.watchdog_s if register_map.watchdog_address is not None else None
        )
        self._last_setpoint_raw = 0

    # -- raw access -----------------------------------------------------------------------

    async def _write(self, address: int, value: int) -> None:
        if self._read_only:
            raise TreadmillError(f"{self.name} {self.where}: connected read-only, no writes")
        try:
            reply = await self.client.write_register(address, value, device_id=self.map.unit_id)
        except ModbusException as exc:
            raise TreadmillNoAnswer(f"{self.name} {self.where}: no answer ({exc})") from None
        if reply.isError():
            raise TreadmillRefused(
                f"{self.name} {self.where}: drive refused writing {value} to register "
                f"{address} (Modbus exception {getattr(reply, 'exception_code', '?')})"
            )

    async def _read(self, table: Table, address: int, count: int) -> list[int]:
        read = (
            self.client.read_holding_registers
            if table == "holding"
            else self.client.read_input_registers
        )
        try:
            reply = await read(address, count=count, device_id=self.map.unit_id)
        except ModbusException as exc:
            raise TreadmillNoAnswer(f"{self.name} {self.where}: no answer ({exc})") from None
        if reply.isError():
            raise TreadmillRefused(
                f"{self.name} {self.where}: drive refused reading {table} register {address} "
                f"(Modbus exception {getattr(reply, 'exception_code', '?')})"
            )
        return list(reply.registers)

    async def _read_many(
        self, wanted: Collection[tuple[Table, int]]
    ) -> dict[tuple[Table, int], int]:
        """Read each wanted register, nearby ones in one request."""
        values: dict[tuple[Table, int], int] = {}
        for table in ("holding", "input"):
            addresses = sorted({a for t, a in wanted if t == table})
            while addresses:
                first = addresses[0]
                block = [a for a in addresses if a - first < _MAX_BLOCK]
                registers = await self._read(table, first, block[-1] - first + 1)
                for a in block:
                    values[(table, a)] = registers[a - first]
                addresses = addresses[len(block) :]
        return values

    # -- contract -------------------------------------------------------------------------

    async def connect(self) -> None:
        await self._open()
        self._read_only = False
        await self._arm_watchdog()

    async def connect_read_only(self) -> None:
        await self._open()
        self._read_only = True

    async def _open(self) -> None:
        try:
            connected = await self.client.connect()
        except (OSError, ModbusException) as exc:
            raise TreadmillNoAnswer(f"{self.name} {self.where}: cannot connect ({exc})") from None
        if not connected:
            raise TreadmillNoAnswer(f"{self.name} {self.where}: cannot connect")
        setpoint = await self._read_many([(self.map.setpoint.table, self.map.setpoint.address)])
        self._last_setpoint_raw = next(iter(setpoint.values()))

    async def _arm_watchdog(self) -> None:
        address = self.map.watchdog_address
        if address is None:
            logger.warning(
                "%s %s: profile has no comm-loss watchdog register", self.name, self.where
            )
            return
        for setup in self.map.watchdog_setup:
            await self._write(setup.address, setup.value)
        await self._write(address, self.map.watchdog_raw)
        readback = await self._read("holding", address, 1)
        if readback[0] != self.map.watchdog_raw:
            raise TreadmillRefused(
                f"{self.name} {self.where}: comm-loss timeout reads back {readback[0]}, "
                f"not {self.map.watchdog_raw}; the watchdog is not armed"
            )
        logger.info(
            "%s %s: comm-loss watchdog armed (%g s)", self.name, self.where, self.watchdog_s
        )

    async def close(self) -> None:
        self.client.close()

    async def set_speed(self, kmh: float) -> float:
        raw = self.map.setpoint.raw(kmh)
        await self._write(self.map.setpoint.address, raw)
        self._last_setpoint_raw = raw
        return self.map.setpoint.kmh(raw)

    async def read_speed(self) -> float:
        actual = self.map.actual
        return actual.kmh((await self._read(actual.table, actual.address, 1))[0])

    async def start(self) -> None:
        await self._write(self.map.command_address, self.map.run_value)

    async def stop(self, success: bool = True) -> None:
        value = self.map.stop_value if success else self.map.quick_stop_value
        await self._write(self.map.command_address, value)

    async def heartbeat(self) -> None:
        await self._write(self.map.setpoint.address, self._last_setpoint_raw)

    async def reset_fault(self) -> None:
        if self.map.reset_value is None:
            return  # cleared at the drive by the operator; the status read tells
        await self._write(self.map.command_address, self.map.reset_value)

    async def status(self) -> TreadmillStatus:
        m = self.map
        wanted = [(c.table, c.address) for c in m.conditions()]
        wanted += [(m.actual.table, m.actual.address), (m.setpoint.table, m.setpoint.address)]
        if m.watchdog_address is not None:  # read back: a power-cycled drive may have lost it
            wanted.append(("holding", m.watchdog_address))
        values = await self._read_many(wanted)

        def holds(condition: StatusCondition | None) -> bool:
            return condition is not None and condition.holds(
                values[(condition.table, condition.address)]
            )

        if holds(m.estop):
            state = BeltState.ESTOP
        elif holds(m.fault):
            state = BeltState.FAULT
        elif holds(m.running):
            state = BeltState.RUNNING
        else:
            state = BeltState.STOPPED
        return TreadmillStatus(
            state=state,
            actual_kmh=m.actual.kmh(values[(m.actual.table, m.actual.address)]),
            target_kmh=m.setpoint.kmh(values[(m.setpoint.table, m.setpoint.address)]),
            watchdog_armed=(
                None
                if m.watchdog_address is None
                else values[("holding", m.watchdog_address)] == m.watchdog_raw
            ),
        )


class ModbusTcpTreadmill(ModbusTreadmill):
    name: ClassVar[str] = "modbus-tcp"

    @classmethod
    def from_profile(
        cls,
        profile: TreadmillProfile,
        *,
        host: str = "127.0.0.1",
        port: int = 502,
        timeout_s: float = 0.5,
        **_: Any,
    ) -> ModbusTcpTreadmill:
        register_map = ModbusRegisterMap.from_profile(profile)  # a bad map fails first
        client = AsyncModbusTcpClient(host, port=port, timeout=timeout_s, retries=0)
        return cls(client, register_map, f"{host}:{port}")


class ModbusRtuTreadmill(ModbusTreadmill):
    name: ClassVar[str] = "modbus-rtu"

    @classmethod
    def from_profile(
        cls,
        profile: TreadmillProfile,
        *,
        serial: str | None = None,
        baud: int | None = None,
        timeout_s: float = 0.5,
        **_: Any,
    ) -> ModbusRtuTreadmill:
        register_map = ModbusRegisterMap.from_profile(profile)
        link = profile.section("serial")
        port = serial or link.get("port")
        if not port:
            raise TreadmillRefused("modbus-rtu needs --serial DEVICE (or a socket:// URL)")
        client = AsyncModbusSerialClient(
            str(port),
            framer=FramerType.RTU,
            baudrate=int(baud or link.get("baud", 19200)),
            parity=str(link.get("parity", "N")),
            stopbits=int(link.get("stopbits", 1)),
            timeout=timeout_s,
            retries=0,
        )
        return cls(client, register_map, str(port))
