"""An emulated Trackmaster controller on the device end of a pty (or any file descriptor).

Speaks the byte protocol of :mod:`.trackmaster_codec` back to the driver, including the
Communication Disconnect Stop: after an ``A0`` start the belt stops when no byte arrives for
0.5 s. ``power_off()`` plays the e-stop, which removes power from the control board: the belt
stops and the controller falls silent until ``power_on()``, which comes back stopped.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import time
from collections.abc import Callable

from . import trackmaster_codec as codec
from .belt_model import BeltModel, check_time_scale
from .contract import KMH_PER_MPH

logger = logging.getLogger(__name__)


class TrackmasterEmulator:
    """``emulator.attach(master_fd)`` inside a running loop; ``detach()`` to stop."""

    def __init__(
        self,
        belt: BeltModel | None = None,
        *,
        watchdog_s: float = codec.WATCHDOG_S,
        max_mph: float = 15.0,
        clock: Callable[[], float] = time.monotonic,
        time_scale: float = 1.0,
    ) -> None:
        scale = check_time_scale(time_scale, "Trackmaster emulator")
        self.belt = belt or BeltModel()
        if scale != 1.0:  # the motor runs k times faster; the disconnect stop stays wall time
            self.belt.time_scale = scale
        self.watchdog_s = watchdog_s
        self.max_mph = max_mph
        self.clock = clock
        self.requests: list[int] = []  # opcodes as received, for tests
        self.powered = True
        self.elevation_tenths = 0  # the deck moves instantly here; we never command it
        self._fd: int | None = None
        self._buffer = bytearray()
        self._ticker: asyncio.Task[None] | None = None

    @property
    def time_scale(self) -> float:
        """The belt runs this many times faster than the wall clock (watchdogs do not)."""
        return self.belt.time_scale

    def actual_kmh(self) -> float:
        """The belt speed now (the model advanced to the clock)."""
        self.belt.advance(self.clock())
        return self.belt.actual_kmh

    def attach(self, fd: int) -> None:
        os.set_blocking(fd, False)
        self._fd = fd
        asyncio.get_running_loop().add_reader(fd, self._on_readable)
        self._ticker = asyncio.create_task(self._tick())

    async def detach(self) -> None:
        if self._fd is not None:
            asyncio.get_running_loop().remove_reader(self._fd)
            self._fd = None
        if self._ticker is not None:
            self._ticker.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._ticker

    async def _tick(self) -> None:
        while True:
            self.belt.advance(self.clock())
            await asyncio.sleep(0.005)

    def power_off(self) -> None:
        """The e-stop: power leaves the control board; the belt stops; no more answers."""
        self.belt.trip(self.clock(), estop=True)
        self.powered = False

    def power_on(self) -> None:
        self.belt.reset(self.clock())
        self.belt.running = False
        self.powered = True

    # -- protocol -------------------------------------------------------------------------

    def _on_readable(self) -> None:
        assert self._fd is not None
        try:
            chunk = os.read(self._fd, 256)
        except BlockingIOError:
            return
        except OSError:  # the host end closed
            return
        if not self.powered:
            return
        self._buffer += chunk
        while self._buffer:
            opcode = self._buffer[0]
            needed = 1 + codec.REQUEST_DATA.get(opcode, 0)
            if len(self._buffer) < needed:
                return
            data = bytes(self._buffer[1:needed])
            del self._buffer[:needed]
            self.requests.append(opcode)
            self._send(self._answer(opcode, data))

    def _send(self, reply: bytes) -> None:
        if self._fd is not None and reply:
            os.write(self._fd, reply)

    def _answer(self, opcode: int, data: bytes) -> bytes:
        now = self.clock()
        self.belt.contact(now)
        ack = bytes([codec.reply_byte(opcode)])
        if opcode == codec.START_WITH_WATCHDOG:
            self.belt.watchdog_s = self.watchdog_s
            self.belt.start(now)
            return ack
        if opcode == codec.START_WITHOUT_WATCHDOG:
            self.belt.watchdog_s = 0.0
            self.belt.start(now)
            return ack
        if opcode in (codec.STOP, codec.AUTO_STOP):
            self.belt.stop(now)
            return ack
        if opcode == codec.SET_SPEED:
            return self._set_speed(data, now)
        if opcode == codec.STATUS:
            return ack + bytes([self._status_byte()])
        if opcode == codec.ACTUAL_SPEED:
            return ack + codec.encode_speed(self.belt.actual_kmh)
        if opcode == codec.SET_SPEED_READBACK:
            return ack + codec.encode_speed(self.belt.target_kmh)
        if opcode == codec.SET_ELEVATION:
            return self._set_elevation(data)
        if opcode in (codec.ACTUAL_ELEVATION, codec.SET_ELEVATION_READBACK):
            return ack + f"{self.elevation_tenths:04d}".encode("ascii")
        if opcode in codec.ACCEPTED_NOT_IMPLEMENTED:
            return ack
        return bytes([codec.ERROR_ILLEGAL_COMMAND])

    def _set_elevation(self, data: bytes) -> bytes:
        # tenths of a percent, in 0.5 % steps (last digit 0 or 5), at most 25 %
        if not data.isdigit() or data[-1:] not in (b"0", b"5") or int(data) > 250:
            return bytes([codec.ERROR_OUT_OF_RANGE])
        self.elevation_tenths = int(data)
        return bytes([codec.reply_byte(codec.SET_ELEVATION)])

    def _set_speed(self, data: bytes, now: float) -> bytes:
        try:
            kmh = codec.decode_speed(data)
        except codec.TrackmasterCodecError:
            return bytes([codec.ERROR_OUT_OF_RANGE])
        if kmh > self.max_mph * KMH_PER_MPH + 1e-9:
            return bytes([codec.ERROR_OUT_OF_RANGE])
        self.belt.set_target(kmh, now)
        return bytes([codec.reply_byte(codec.SET_SPEED)])

    def _status_byte(self) -> int:
        if not self.belt.running:
            return codec.BELT_STOPPED
        if self.belt.watchdog_s > 0:
            return codec.BELT_RUNNING_WATCHDOG
        return codec.BELT_RUNNING_NO_WATCHDOG
