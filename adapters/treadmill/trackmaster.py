"""``trackmaster`` and ``woodway``: treadmills on the one-byte-opcode serial protocol.

4800 baud 8N1. The belt is only ever started with ``A0`` (Communication Disconnect Stop on:
the treadmill stops when it hears nothing for 0.5 s), and a Trackmaster start is confirmed by
its belt-status byte ``32h`` ("started, CDS enabled"); anything else is stopped and refused.
Every acknowledgement byte is checked. pyserial is blocking, so each request/response runs in a
worker thread, one at a time.

Woodway's ``C0`` state byte is not publicly documented, so the ``woodway`` driver takes the belt
state from the device's own acknowledgements of start/stop and from its measured speed.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from typing import Any, ClassVar

import serial

from . import trackmaster_codec as codec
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


class TrackmasterTreadmill(Treadmill):
    name: ClassVar[str] = "trackmaster"
    protocol: ClassVar[str] = "trackmaster"
    resolution_kmh = codec.MPH_TENTH_KMH
    watchdog_s = codec.WATCHDOG_S
    #: Woodway prefixes speeds with a direction digit ('0' forward, '3' reverse)
    direction_digit: ClassVar[bool] = False
    #: whether C0 answers with the documented Trackmaster belt-status codes
    status_byte_documented: ClassVar[bool] = True

    def __init__(self, port: str, *, baud: int = 4800, timeout_s: float = 0.25) -> None:
        self.port = port
        self.baud = baud
        self.timeout_s = timeout_s
        self._serial: Any = None
        self._read_only = False
        self._io_lock = threading.Lock()
        self._acknowledged_running = False

    @classmethod
    def from_profile(
        cls,
        profile: TreadmillProfile,
        *,
        serial: str | None = None,
        baud: int | None = None,
        **_: Any,
    ) -> TrackmasterTreadmill:
        link = profile.section("serial")
        port = serial or link.get("port")
        if not port:
            raise TreadmillError(f"{cls.name} needs --serial DEVICE")
        return cls(
            str(port),
            baud=int(baud or link.get("baud", 4800)),
            timeout_s=float(link.get("timeout_s", 0.25)),
        )

    # -- wire -----------------------------------------------------------------------------

    async def _request(self, opcode: int, data: bytes = b"") -> bytes:
        """Send one request, return the reply's data bytes (after the checked reply byte)."""
        if self._serial is None:
            raise TreadmillError(f"{self.name}: not connected")
        if self._read_only and opcode < codec.STATUS:  # 0xA0-0xAA command, 0xC0-0xC4 read
            raise TreadmillError(f"{self.name}: connected read-only, no commands")
        return await asyncio.to_thread(self._request_blocking, opcode, data)

    def _request_blocking(self, opcode: int, data: bytes) -> bytes:
        with self._io_lock:
            link = self._serial
            try:
                link.reset_input_buffer()  # a late reply to an earlier request is stale
                link.write(codec.encode_request(opcode, data))
                first = link.read(1)
                if not first:
                    raise TreadmillNoAnswer(
                        f"{self.name} on {self.port}: no answer to {opcode:#04x} "
                        f"within {self.timeout_s:g} s"
                    )
                try:
                    codec.check_reply_byte(opcode, first[0])
                except codec.TrackmasterCodecError as exc:
                    if first[0] == codec.ERROR_MASTER_TIMEOUT:
                        self._acknowledged_running = False
                    raise TreadmillRefused(f"{self.name} on {self.port}: {exc}") from None
                wanted = codec.REPLY_DATA.get(opcode, 0)
                payload: bytes = link.read(wanted) if wanted else b""
            except serial.SerialException as exc:
                raise TreadmillNoAnswer(f"{self.name} on {self.port}: {exc}") from None
            if len(payload) != wanted:
                raise TreadmillNoAnswer(
                    f"{self.name} on {self.port}: reply to {opcode:#04x} cut short ({payload!r})"
                )
            return payload

    # -- contract -------------------------------------------------------------------------

    async def connect(self) -> None:
        await self._open()
        self._read_only = False
        try:
            await self.status()  # the comms test; never a start
        except TreadmillError:
            await self.close()
            raise

    async def connect_read_only(self) -> None:
        """Opens the port only. The protocol has no passive read: every request, a status
        read too, feeds the controller's watchdog, so a monitor here must poll sparingly."""
        await self._open()
        self._read_only = True

    async def _open(self) -> None:
        try:
            self._serial = await asyncio.to_thread(
                serial.serial_for_url,
                self.port,
                baudrate=self.baud,
                bytesize=8,
                parity="N",
                stopbits=1,
                timeout=self.timeout_s,
            )
        except (serial.SerialException, ValueError) as exc:
            raise TreadmillNoAnswer(f"{self.name}: cannot open {self.port}: {exc}") from None

    async def close(self) -> None:
        link, self._serial = self._serial, None
        if link is not None:
            await asyncio.to_thread(link.close)

    async def set_speed(self, kmh: float) -> float:
        digits = codec.encode_speed(kmh)
        await self._request(codec.SET_SPEED, digits)
        return codec.decode_speed(digits)

    async def read_speed(self) -> float:
        data = await self._request(codec.ACTUAL_SPEED)
        return codec.decode_speed(data, direction_digit=self.direction_digit)

    async def start(self) -> None:
        await self._request(codec.START_WITH_WATCHDOG)
        self._acknowledged_running = True
        if not self.status_byte_documented:
            return
        state = (await self._request(codec.STATUS))[0]
        if state != codec.BELT_RUNNING_WATCHDOG:
            await self._request(codec.STOP)
            raise TreadmillRefused(
                f"{self.name}: belt status {state:#04x} after a watchdog start, not 0x32 "
                "(started with comm-loss stop); stopped it"
            )

    async def stop(self, success: bool = True) -> None:
        await self._request(codec.STOP)
        self._acknowledged_running = False

    async def status(self) -> TreadmillStatus:
        state_byte = (await self._request(codec.STATUS))[0]
        actual = await self.read_speed()
        if not self.status_byte_documented:
            running = self._acknowledged_running or actual > 0
            return TreadmillStatus(
                state=BeltState.RUNNING if running else BeltState.STOPPED,
                actual_kmh=actual,
                detail="state from start/stop acknowledgements and speed",
            )
        states = {
            codec.BELT_STOPPED: (BeltState.STOPPED, None),
            codec.BELT_RUNNING_WATCHDOG: (BeltState.RUNNING, True),
            codec.BELT_RUNNING_NO_WATCHDOG: (BeltState.RUNNING, False),
        }
        state, armed = states.get(state_byte, (BeltState.UNKNOWN, None))
        target = codec.decode_speed(await self._request(codec.SET_SPEED_READBACK))
        return TreadmillStatus(
            state=state,
            actual_kmh=actual,
            target_kmh=target,
            watchdog_armed=armed,
            detail="" if state is not BeltState.UNKNOWN else f"belt status {state_byte:#04x}",
        )

    async def heartbeat(self) -> None:
        await self._request(codec.ACTUAL_SPEED)  # any command feeds the 0.5 s CDS


class WoodwayTreadmill(TrackmasterTreadmill):
    """Woodway belts on the Trackmaster-compatible byte protocol (one port per belt)."""

    name: ClassVar[str] = "woodway"
    protocol: ClassVar[str] = "woodway"
    # The length of Woodway's "start with timer" timeout is not public; we assume Trackmaster's
    # 0.5 s, so the heartbeat (a third of it) is frequent enough for anything longer.
    direction_digit: ClassVar[bool] = True
    status_byte_documented: ClassVar[bool] = False
