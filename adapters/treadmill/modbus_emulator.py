"""An emulated Modbus treadmill drive: a real pymodbus server whose registers follow a belt model.

The profile's register map decides the semantics, so one emulator plays ``generic-kmh``, the
Delta and the Invertek profiles: writes of the command, setpoint and comm-loss registers drive a
:class:`~.belt_model.BeltModel`; reads see its actual speed and status bits. Any write to a
register the driver writes feeds the comm-loss watchdog (reads do not: a monitor left running
must not keep a belt alive). Serves Modbus TCP, or RTU framing on a ``socket://`` URL or a
serial port.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable

from pymodbus import FramerType
from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from .belt_model import BeltModel, check_time_scale
from .modbus_map import ModbusRegisterMap, StatusCondition, Table

logger = logging.getLogger(__name__)

_WRITE_CODES = {6, 16}
_TABLE_OF_CODE: dict[int, Table] = {3: "holding", 6: "holding", 16: "holding", 4: "input"}


class ModbusDriveEmulator:
    """``await emulator.start_tcp(host, port)`` … ``await emulator.stop()``."""

    def __init__(
        self,
        register_map: ModbusRegisterMap,
        belt: BeltModel | None = None,
        *,
        refuse_setpoint_above_kmh: float | None = None,
        clock: Callable[[], float] = time.monotonic,
        tick_s: float = 0.005,
        time_scale: float = 1.0,
    ) -> None:
        scale = check_time_scale(time_scale, "Modbus drive emulator")
        self.map = register_map
        self.belt = belt or BeltModel()
        if scale != 1.0:  # the motor runs k times faster; the comm-loss watchdog stays wall time
            self.belt.time_scale = scale
        self.refuse_setpoint_above_kmh = refuse_setpoint_above_kmh
        self.clock = clock
        self.tick_s = tick_s
        self.writes: list[tuple[int, int]] = []  # (address, value) as received, for tests
        self._server: ModbusTcpServer | ModbusSerialServer | None = None
        self._tasks: list[asyncio.Task[None]] = []

    @property
    def time_scale(self) -> float:
        """The belt runs this many times faster than the wall clock (watchdogs do not)."""
        return self.belt.time_scale

    def actual_kmh(self) -> float:
        """The belt speed now (the model advanced to the clock)."""
        self.belt.advance(self.clock())
        return self.belt.actual_kmh

    # -- pymodbus plumbing ----------------------------------------------------------------

    def _device(self) -> SimDevice:
        blocks: dict[Table, list[SimData]] = {}
        for table in ("holding", "input"):
            used = self._addresses(table)
            if not used:
                used = {0}
            first, last = min(used), max(used)
            blocks[table] = [
                SimData(first, count=last - first + 1, values=0, datatype=DataType.REGISTERS)
            ]
        bits = [SimData(0, count=1, values=False, datatype=DataType.BITS)]
        return SimDevice(
            id=self.map.unit_id,
            simdata=(bits, list(bits), blocks["holding"], blocks["input"]),
            action=self._on_access,
        )

    def _addresses(self, table: Table) -> set[int]:
        m = self.map
        used = {c.address for c in m.conditions() if c.table == table}
        for reg in (m.setpoint, m.actual):
            if reg.table == table:
                used.add(reg.address)
        if table == "holding":
            used |= m.holding_writes()
        return used

    async def start_tcp(self, host: str = "127.0.0.1", port: int = 5020) -> None:
        self._server = ModbusTcpServer(self._device(), address=(host, port))
        await self._serve()

    async def start_rtu(self, port: str, baudrate: int = 19200) -> None:
        """RTU framing on a serial port or a ``socket://host:port`` URL (no cable needed)."""
        self._server = ModbusSerialServer(
            self._device(), framer=FramerType.RTU, port=port, baudrate=baudrate
        )
        await self._serve()

    async def _serve(self) -> None:
        assert self._server is not None
        self._tasks = [
            asyncio.create_task(self._server.serve_forever()),
            asyncio.create_task(self._tick()),
        ]
        await asyncio.sleep(0.05)  # let the listener bind

    async def stop(self) -> None:
        if self._server is not None:
            await self._server.shutdown()
        for task in self._tasks:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks = []

    async def write_holding(self, address: int, values: list[int]) -> None:
        """Write holding registers as a panel or another master would (drive semantics apply)."""
        assert self._server is not None, "start the emulator first"
        await self._server.async_setValues(self.map.unit_id, 16, address, values)

    async def _tick(self) -> None:
        # a belt keeps moving (and its watchdog keeps counting) when nobody talks to it
        while True:
            self.belt.advance(self.clock())
            await asyncio.sleep(self.tick_s)

    # -- drive semantics ------------------------------------------------------------------

    async def _on_access(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        now = self.clock()
        table = _TABLE_OF_CODE.get(function_code)
        if table is None:
            return ExcCodes.ILLEGAL_FUNCTION
        if function_code in _WRITE_CODES and set_values is not None:
            refused = self._apply_writes(address, [int(v) for v in set_values], now)
            if refused is not None:
                return refused
        self.belt.advance(now)
        self._publish(table, start_address, registers)
        return None

    def _apply_writes(self, address: int, values: list[int], now: float) -> ExcCodes | None:
        m = self.map
        if any(address + i in m.holding_writes() for i in range(len(values))):
            self.belt.contact(now)  # the frame arrived; then it takes effect (e.g. arming)
        for offset, value in enumerate(values):
            register = address + offset
            if register == m.setpoint.address:
                kmh = m.setpoint.kmh(value)
                limit = self.refuse_setpoint_above_kmh
                if limit is not None and kmh > limit + 1e-9:
                    return ExcCodes.ILLEGAL_VALUE
                self.belt.set_target(kmh, now)
            elif register == m.command_address:
                self._apply_command(value, now)
            elif register == m.watchdog_address:
                self.belt.watchdog_s = value / m.watchdog_units_per_s
            self.writes.append((register, value))
        return None

    def _apply_command(self, value: int, now: float) -> None:
        m = self.map
        if value == m.run_value:
            if not self.belt.start(now):
                logger.info("emulated drive: start refused, belt held by %s", self.belt.state)
        elif value in (m.stop_value, m.quick_stop_value):
            self.belt.stop(now)
        elif m.reset_value is not None and value == m.reset_value:
            self.belt.reset(now)

    def _publish(self, table: Table, start_address: int, registers: list[int]) -> None:
        """Write what the drive measures into the block being accessed."""
        m = self.map
        if m.actual.table == table:
            registers[m.actual.address - start_address] = m.actual.raw(self.belt.actual_kmh)
        active = {
            id(m.running): self.belt.running,
            id(m.fault): self.belt.fault,
            id(m.estop): self.belt.estop,
        }
        by_address: dict[int, list[StatusCondition]] = {}
        for condition in m.conditions():
            if condition.table == table:
                by_address.setdefault(condition.address, []).append(condition)
        for addr, conditions in by_address.items():
            value = registers[addr - start_address]
            for condition in conditions:
                value &= ~condition.mask & 0xFFFF
            for condition in conditions:
                if active[id(condition)]:
                    value = condition.raw_for(value, True)
            registers[addr - start_address] = value
