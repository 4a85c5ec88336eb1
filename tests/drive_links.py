"""Fault layers between a belt driver and its emulated drive, in threads of their own (the
session's event loop must not carry them): a serial line (two pty pairs and a relay) and a CAN
bus (two python-can virtual channels and a relay). The TCP one is ``tcp_relay.TcpRelay``.

Each has ``silence()`` (the cable pulled: nothing passes either way), ``garble()`` (requests
reach the drive, its answers arrive as seeded random bytes) and ``restore()``. The relays never
look inside what they carry, except that the CAN relay garbles only the drive's SDO answers
(``0x580 + node``) and can ``inject`` frames of its own.
"""

from __future__ import annotations

import contextlib
import os
import random
import select
import threading
import tty
import uuid
from types import TracebackType
from typing import Self

import can


class _Faults:
    def __init__(self) -> None:
        self.silent = False
        self._garbage: random.Random | None = None
        self._stopped = threading.Event()
        self._threads: list[threading.Thread] = []

    def silence(self) -> None:
        self.silent = True

    def garble(self, seed: int = 14) -> None:
        self._garbage = random.Random(seed)

    def restore(self) -> None:
        self.silent = False
        self._garbage = None

    def _answer(self, data: bytes) -> bytes:
        garbage = self._garbage
        return data if garbage is None else garbage.randbytes(len(data))

    def __enter__(self) -> Self:
        for thread in self._threads:
            thread.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._stopped.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._close()

    def _close(self) -> None:
        raise NotImplementedError


class SerialRelay(_Faults):
    """A pty pair for the driver (``host_port``) relayed to the drive's serial port path."""

    def __init__(self, device_port: str) -> None:
        super().__init__()
        self._device = os.open(device_port, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self._device)
        self._master, host_end = os.openpty()
        tty.setraw(self._master)
        tty.setraw(host_end)
        self.host_port = os.ttyname(host_end)
        self._host_end = host_end  # kept open so the master never reads EOF between opens
        self._threads = [threading.Thread(target=self._pump, name="serial-relay", daemon=True)]

    def _close(self) -> None:
        for fd in (self._device, self._master, self._host_end):
            with contextlib.suppress(OSError):
                os.close(fd)

    def _pump(self) -> None:
        while not self._stopped.is_set():
            readable, _, _ = select.select([self._master, self._device], [], [], 0.05)
            for fd in readable:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue  # the driver's end is closed between sessions
                if self.silent:
                    continue
                if fd == self._device:
                    os.write(self._master, self._answer(data))
                else:
                    os.write(self._device, data)


class CanRelay(_Faults):
    """A virtual CAN channel for the driver (``host_channel``) relayed to the drive's channel."""

    def __init__(self, device_channel: str, node_id: int) -> None:
        super().__init__()
        self.host_channel = f"relay-{uuid.uuid4().hex[:8]}"
        self._sdo_answer_id = 0x580 + node_id
        self._host = can.Bus(interface="virtual", channel=self.host_channel)
        self._device = can.Bus(interface="virtual", channel=device_channel)
        self._threads = [
            threading.Thread(target=self._pump, args=(self._host, self._device), daemon=True),
            threading.Thread(target=self._pump, args=(self._device, self._host), daemon=True),
        ]

    def _close(self) -> None:
        self._host.shutdown()
        self._device.shutdown()

    def inject(self, arbitration_id: int, data: bytes) -> None:
        """A frame of our own on the driver's side (another node talking nonsense)."""
        self._host.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))

    def _pump(self, source: can.BusABC, sink: can.BusABC) -> None:
        while not self._stopped.is_set():
            message = source.recv(0.05)
            if message is None or self.silent:
                continue
            if source is self._device and message.arbitration_id == self._sdo_answer_id:
                message = can.Message(
                    arbitration_id=message.arbitration_id,
                    data=self._answer(bytes(message.data)),
                    is_extended_id=False,
                )
            sink.send(message)
