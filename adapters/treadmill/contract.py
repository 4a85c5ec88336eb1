"""The Treadmill contract every driver fulfils, the belt state it reports, and its errors.

A driver is a thin, honest translation of one wire protocol: it never ramps, never clamps and
never decides that a belt is safe. That is the job of :class:`~.safety.SafeTreadmill`, the only
way the rest of the system drives a belt.
"""

from __future__ import annotations

import abc
import enum
import math
from dataclasses import dataclass
from types import TracebackType
from typing import ClassVar, Self

from mocapbench.motion import MocapbenchError

KMH_PER_MPS = 3.6
KMH_PER_MPH = 1.609344


class TreadmillError(MocapbenchError):
    """A treadmill that cannot be reached, refuses a command, or is not safe to drive."""


class TreadmillRefused(TreadmillError):
    """The device answered, but rejected the command (exception response, NAK, error code)."""


class TreadmillNoAnswer(TreadmillError):
    """The device did not answer in time (cable, address, port or power)."""


class BeltState(enum.Enum):
    """What the device says the belt is doing (never what we last told it)."""

    STOPPED = "stopped"
    RUNNING = "running"
    FAULT = "fault"
    ESTOP = "estop"
    UNKNOWN = "unknown"

    @property
    def is_latched(self) -> bool:
        """Faults and emergency stops hold the belt until an operator resets them."""
        return self in (BeltState.FAULT, BeltState.ESTOP)


@dataclass(frozen=True)
class TreadmillStatus:
    """One read-back of the device."""

    state: BeltState
    actual_kmh: float
    target_kmh: float | None = None
    watchdog_armed: bool | None = None
    detail: str = ""


def quantise_speed(kmh: float, resolution_kmh: float) -> float:
    """The speed a device with this resolution actually runs when asked for ``kmh``."""
    if resolution_kmh <= 0:
        return kmh
    steps = math.floor(kmh / resolution_kmh + 0.5 + 1e-9)
    return steps * resolution_kmh


class Treadmill(abc.ABC):
    """One belt drive, as ``../shared/DESIGN.md`` §4 states it.

    Subclasses set the class attributes that describe the device and implement the coroutines.
    ``stop(success=False)`` means something went wrong: make the belt safe the fastest way the
    device offers (quick stop), without any ramp of ours.
    """

    #: driver name in the registry (``modbus-tcp``, ``trackmaster``, ...)
    name: ClassVar[str] = "abstract"
    #: smallest speed step the wire format can express, in km/h
    resolution_kmh: float = 0.01
    #: whether the device limits its own acceleration once configured (else we ramp in software)
    has_device_ramp: bool = False
    #: the device's own comm-loss timeout once armed, in seconds (None: the device has none)
    watchdog_s: float | None = None
    #: the device reads "running" once started, even at 0 km/h; False for a controller that
    #: reports running only while the belt moves (profile key ``reports_running_at_rest``)
    reports_running_at_rest: bool = True

    async def __aenter__(self) -> Self:
        await self.connect()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    def quantise(self, kmh: float) -> float:
        return quantise_speed(kmh, self.resolution_kmh)

    @abc.abstractmethod
    async def connect(self) -> None:
        """Open the link and arm the device's comm-loss watchdog where it has one.

        Must never start the belt.
        """

    async def connect_read_only(self) -> None:
        """Open the link to read the device's state only: nothing written, nothing armed.

        For a monitor beside the master that drives the belt: a monitor that wrote (armed the
        watchdog, say) would feed the device watchdog and keep a belt alive whose master died.
        Only :meth:`status` and :meth:`read_speed` may follow.
        """
        raise TreadmillError(f"{self.name}: this driver cannot read the belt without writing")

    @abc.abstractmethod
    async def close(self) -> None:
        """Release the link (the device watchdog then stops a belt still running)."""

    @abc.abstractmethod
    async def set_speed(self, kmh: float) -> float:
        """Command the belt speed; returns the value actually commanded (device resolution)."""

    @abc.abstractmethod
    async def read_speed(self) -> float:
        """The belt speed the device measures, in km/h."""

    @abc.abstractmethod
    async def start(self) -> None:
        """Start the belt (with the device watchdog armed where the protocol allows it)."""

    @abc.abstractmethod
    async def stop(self, success: bool = True) -> None:
        """Stop the belt; ``success=False`` asks for the device's fastest safe stop."""

    @abc.abstractmethod
    async def status(self) -> TreadmillStatus:
        """Read the belt state back from the device."""

    async def heartbeat(self) -> None:
        """Feed the device watchdog; by default any status request does."""
        await self.status()

    async def configure_ramp(self, accel_mps2: float) -> bool:
        """Set the device's own acceleration limit; True when the device now enforces it."""
        return False

    async def reset_fault(self) -> None:  # noqa: B027  (a hook: no-op by default)
        """Clear a latched device fault (operator action) where the protocol can.

        Devices without a remote reset are cleared at the device; the next status read tells.
        """
