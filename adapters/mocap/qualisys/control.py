"""QTM's own capture of a stage, through the RT protocol on a control connection of its own.

The stream keeps its connection; take control opens a second one (QTM serves several clients
and makes one of them master), so a slow answer of QTM never holds up frames and a stream
reconnect does not lose the master role. Per take:

* ``TakeControl <password>`` once (QTM: "You are now master"),
* ``New`` (back to real-time preview after a saved capture; "Already connected" otherwise),
  ``Start`` ("Starting measurement"),
* ``Stop`` ("Stopping measurement"), ``Save <name>.qtm`` ("Measurement saved"), ``New``.

Answers are matched in order (QTM answers commands in the order it gets them); events and
data on this connection are skipped.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time

from mocapbench.adapters.mocap.source import TakeControlError

from .codec import PacketSplitter, PacketType, QtmDecodeError, decode_text, encode_text

logger = logging.getLogger(__name__)

PROTOCOL_VERSION = "1.25"
WELCOME = "QTM RT Interface connected"


class QtmTakeControl:
    """``await control.start_take("000012_4kmh")`` ... ``await control.stop_take()``;
    ``await control.close()`` releases control and closes the connection."""

    commands = "QTM RT TakeControl / New / Start / Stop / Save <name>.qtm"

    def __init__(self, host: str, port: int, password: str = "", *, timeout_s: float = 5.0) -> None:
        self.host = host
        self.port = port
        self.password = password
        self.timeout_s = timeout_s
        self.saved: list[str] = []
        self._name: str | None = None
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._splitter = PacketSplitter()
        self._pending: list[tuple[int, str]] = []
        self._lock = asyncio.Lock()

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    async def _open(self) -> None:
        try:
            self._reader, self._writer = await asyncio.wait_for(
                asyncio.open_connection(self.host, self.port), self.timeout_s
            )
        except (TimeoutError, OSError) as exc:
            reason = str(exc) or "timed out"
            raise TakeControlError(
                f"QTM: cannot open a control connection to {self.address}: {reason}"
            ) from None
        self._splitter = PacketSplitter()
        self._pending.clear()
        kind, text = await self._answer("the welcome message")
        if kind != PacketType.COMMAND or not text.startswith(WELCOME):
            await self.close()
            raise TakeControlError(f"QTM: {self.address} did not greet as QTM does ({text!r})")
        await self._command(f"Version {PROTOCOL_VERSION}", f"Version set to {PROTOCOL_VERSION}")
        command = f"TakeControl {self.password}".strip()
        await self._command(command, "You are now master", shown="TakeControl")

    async def close(self) -> None:
        writer, self._writer, self._reader = self._writer, None, None
        if writer is None:
            return
        with contextlib.suppress(OSError, ConnectionError):
            writer.write(encode_text(PacketType.COMMAND, "ReleaseControl"))
            await writer.drain()
        writer.close()
        with contextlib.suppress(OSError, ConnectionError):
            await writer.wait_closed()

    async def _answer(self, what: str) -> tuple[int, str]:
        """The next command, error or XML packet as (type, text)."""
        reader = self._reader
        assert reader is not None
        deadline = time.monotonic() + self.timeout_s
        while not self._pending:
            remaining = deadline - time.monotonic()
            try:
                chunk = await asyncio.wait_for(reader.read(65536), max(remaining, 0.0))
            except TimeoutError:
                raise TakeControlError(
                    f"QTM: no answer from {self.address} to {what} within {self.timeout_s:g} s"
                ) from None
            except (OSError, ConnectionError) as exc:
                raise TakeControlError(f"QTM: control connection lost ({exc})") from None
            if not chunk:
                raise TakeControlError(f"QTM: {self.address} closed the control connection")
            try:
                for packet in self._splitter.feed(chunk):
                    if packet.type in (PacketType.COMMAND, PacketType.ERROR, PacketType.XML):
                        self._pending.append((packet.type, decode_text(packet.body)))
            except QtmDecodeError as exc:
                raise TakeControlError(f"QTM: {self.address}: {exc}") from None
        return self._pending.pop(0)

    async def _command(self, command: str, *accepted: str, shown: str | None = None) -> str:
        writer = self._writer
        assert writer is not None
        try:
            writer.write(encode_text(PacketType.COMMAND, command))
            await writer.drain()
        except (OSError, ConnectionError) as exc:
            raise TakeControlError(f"QTM: control connection lost ({exc})") from None
        what = repr(shown or command)
        kind, text = await self._answer(what)
        if kind != PacketType.COMMAND or text not in accepted:
            raise TakeControlError(f"QTM refused {what}: {text}")
        return text

    async def _ensure_open(self) -> None:
        if self._writer is None:
            await self._open()

    async def start_take(self, name: str) -> None:
        if not name or any(c.isspace() for c in name):
            raise TakeControlError(f"take name {name!r}: give a name without spaces")
        async with self._lock:
            try:
                await self._ensure_open()
                await self._command("New", "Creating new connection", "Already connected")
                await self._command("Start", "Starting measurement")
            except TakeControlError:
                await self.close()  # the next take starts from a fresh connection
                raise
            self._name = name

    async def stop_take(self) -> None:
        async with self._lock:
            name, self._name = self._name, None
            if name is None:
                raise TakeControlError("QTM: no capture of ours is running")
            try:
                await self._ensure_open()
                await self._command("Stop", "Stopping measurement")
                await self._command(f"Save {name}.qtm", "Measurement saved")
                self.saved.append(f"{name}.qtm")
                await self._command("New", "Creating new connection", "Already connected")
            except TakeControlError:
                await self.close()
                raise
