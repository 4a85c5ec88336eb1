"""An emulated CiA 402 velocity drive: a canopen ``LocalNode`` on a python-can bus.

The controlword drives the CiA 402 state machine; the velocity target drives a
:class:`~.belt_model.BeltModel`; the statusword and actual velocity are read from it. The drive
is a heartbeat consumer: once it has heard the master's heartbeat (0x700 + master id), silence
longer than the 0x1016 time triggers the 0x6007 abort-connection option (3 = quick stop, 1 =
fault, 2 = disable voltage) while the belt is enabled. SDO and heartbeat callbacks arrive on
python-can's notifier thread, so the model sits behind a lock and a thread advances it.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections.abc import Callable
from typing import Any

import canopen

from .belt_model import BeltModel, check_time_scale
from .canopen import (
    ABORT_CONNECTION_OPTION,
    CONSUMER_HEARTBEAT,
    CONTROLWORD,
    MODES_OF_OPERATION,
    PV_ACTUAL,
    PV_TARGET,
    STATUSWORD,
    VL_ACCELERATION,
    VL_ACTUAL,
    VL_TARGET,
    Cia402State,
    cia402_object_dictionary,
)

logger = logging.getLogger(__name__)

S = Cia402State


class Cia402DriveEmulator:
    """``emulator.attach(network)`` (a connected canopen Network); ``detach()`` to stop."""

    def __init__(
        self,
        node_id: int,
        *,
        rpm_per_kmh: float,
        belt: BeltModel | None = None,
        clock: Callable[[], float] = time.monotonic,
        time_scale: float = 1.0,
    ) -> None:
        scale = check_time_scale(time_scale, "CiA 402 drive emulator")
        self.node_id = node_id
        self.rpm_per_kmh = rpm_per_kmh
        self.belt = belt or BeltModel()
        if scale != 1.0:  # the motor runs k times faster; the heartbeat consumer stays wall time
            self.belt.time_scale = scale
        self.clock = clock
        self.state = S.SWITCH_ON_DISABLED
        self.abort_option = 0
        self.consumer_ms = 0
        self.consumer_of: int | None = None
        self.last_master_heartbeat: float | None = None
        self.heartbeat_lost = False
        self.controlwords: list[int] = []
        self._last_controlword = 0
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.node = canopen.LocalNode(node_id, cia402_object_dictionary())
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        self._network: canopen.Network | None = None

    @property
    def time_scale(self) -> float:
        """The belt runs this many times faster than the wall clock (watchdogs do not)."""
        return self.belt.time_scale

    def actual_kmh(self) -> float:
        """The belt speed now (the model advanced to the clock)."""
        with self._lock:
            self.belt.advance(self.clock())
            return self.belt.actual_kmh

    def attach(self, network: canopen.Network) -> None:
        self._network = network
        network.add_node(self.node)
        self._thread = threading.Thread(target=self._run, name="cia402-drive", daemon=True)
        self._thread.start()

    def detach(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._network is not None:
            if self.consumer_of is not None:
                self._network.unsubscribe(0x700 + self.consumer_of, self._on_heartbeat)
            self.node.remove_network()

    def fault(self) -> None:
        """A drive fault (over-current, safe torque off, ...): the belt stops, the state latches."""
        with self._lock:
            self.belt.trip(self.clock())
            self.state = S.FAULT

    # -- callbacks (notifier thread) ------------------------------------------------------

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        with self._lock:
            now = self.clock()
            value = od.decode_raw(data)
            if index == CONTROLWORD:
                self.controlwords.append(value)
                self._on_controlword(value, now)
            elif index in (VL_TARGET, PV_TARGET):
                self.belt.set_target(max(0.0, value / self.rpm_per_kmh), now)
            elif index == VL_ACCELERATION and subindex == 1:
                self.belt.accel_mps2 = value / self.rpm_per_kmh / 3.6
            elif index == ABORT_CONNECTION_OPTION:
                self.abort_option = value
            elif index == CONSUMER_HEARTBEAT and subindex == 1:
                self._configure_consumer(value)

    def _configure_consumer(self, value: int) -> None:
        assert self._network is not None
        if self.consumer_of is not None:
            self._network.unsubscribe(0x700 + self.consumer_of, self._on_heartbeat)
        self.consumer_ms = value & 0xFFFF
        self.consumer_of = (value >> 16) & 0xFF
        self.last_master_heartbeat = None  # monitoring starts with the next heartbeat heard
        if self.consumer_ms:
            self._network.subscribe(0x700 + self.consumer_of, self._on_heartbeat)

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            self.last_master_heartbeat = self.clock()
            self.heartbeat_lost = False

    def _on_read(self, index: int, subindex: int, od: Any) -> int | None:
        with self._lock:
            self.belt.advance(self.clock())
            if index == STATUSWORD:
                return self.state.statusword
            if index in (VL_ACTUAL, PV_ACTUAL):
                return round(self.belt.actual_kmh * self.rpm_per_kmh)
            if index in (VL_TARGET, PV_TARGET):
                return round(self.belt.target_kmh * self.rpm_per_kmh)
            if index == MODES_OF_OPERATION:
                stored = self.node.data_store.get(MODES_OF_OPERATION, {}).get(0)
                return struct.unpack("<b", stored)[0] if stored else 0
        return None

    # -- CiA 402 state machine ------------------------------------------------------------

    def _on_controlword(self, word: int, now: float) -> None:
        rising_reset = word & 0x80 and not self._last_controlword & 0x80
        self._last_controlword = word
        if self.state in (S.FAULT, S.FAULT_REACTION_ACTIVE):
            if rising_reset:
                self.belt.reset(now)
                self.state = S.SWITCH_ON_DISABLED
            return
        if word & 0x02 == 0:  # disable voltage
            self._leave_operation(now)
            self.state = S.SWITCH_ON_DISABLED
        elif word & 0x04 == 0:  # quick stop (bit 2 low)
            self._quick_stop(now)
        elif word & 0x8F == 0x0F and self.state in (S.SWITCHED_ON, S.QUICK_STOP_ACTIVE):
            if self.belt.start(now):
                self.belt.target_kmh = 0.0  # target cleared on enable, as real drives do
                self.state = S.OPERATION_ENABLED
        elif word & 0x8F == 0x07 and self.state in (S.READY_TO_SWITCH_ON, S.OPERATION_ENABLED):
            self._leave_operation(now)
            self.state = S.SWITCHED_ON
        elif word & 0x87 == 0x06 and self.state in (
            S.SWITCH_ON_DISABLED,
            S.SWITCHED_ON,
            S.OPERATION_ENABLED,
        ):
            self._leave_operation(now)
            self.state = S.READY_TO_SWITCH_ON

    def _leave_operation(self, now: float) -> None:
        self.belt.stop(now)

    def _quick_stop(self, now: float) -> None:
        if self.state in (S.OPERATION_ENABLED, S.SWITCHED_ON, S.READY_TO_SWITCH_ON):
            self.belt.stop(now)
            self.state = S.QUICK_STOP_ACTIVE if self.belt.moving else S.SWITCH_ON_DISABLED

    # -- time -----------------------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.wait(0.005):
            with self._lock:
                now = self.clock()
                self.belt.advance(now)
                self._check_heartbeat(now)
                if self.state is S.QUICK_STOP_ACTIVE and not self.belt.moving:
                    self.state = S.SWITCH_ON_DISABLED

    def _check_heartbeat(self, now: float) -> None:
        last = self.last_master_heartbeat
        if not self.consumer_ms or last is None or self.heartbeat_lost:
            return
        if now - last <= self.consumer_ms / 1000.0:
            return
        self.heartbeat_lost = True
        logger.warning("emulated drive %d: master heartbeat lost", self.node_id)
        if self.state is not S.OPERATION_ENABLED:
            return
        if self.abort_option == 3:
            self._quick_stop(now)
        elif self.abort_option == 1:
            self.belt.trip(now)
            self.state = S.FAULT
        elif self.abort_option == 2:
            self.belt.stop(now)
            self.state = S.SWITCH_ON_DISABLED
