"""SafeTreadmill: the only way the rest of the system drives a belt.

A person stands on the belt, so this layer enforces, whatever the driver:

* a speed cap (a request above it is refused before anything is sent);
* an acceleration limit (a software ramp of the setpoint unless the device ramps itself);
* the device's own comm-loss watchdog armed on connect (refused when the device has none, unless
  explicitly allowed), fed by a heartbeat task at a third of its timeout or faster, so a crash
  or ``kill -9`` of this process lets the *device* stop the belt;
* never starting the belt on connect, and setting the setpoint to zero before every start;
* belt state read back from the device, never inferred from the last command;
* a device fault or e-stop latches: no start until :meth:`SafeTreadmill.reset` by an operator;
* so does a belt that stops without a stop command (the device's watchdog tripped, or someone
  stopped it at the console), and a heartbeat gap long enough that the device's watchdog may
  have tripped (this process stalled): a belt that stopped under a person never starts again
  by itself;
* any driver error during a ramp ends in ``stop(success=False)``.

Usage::

    async with SafeTreadmill(open_treadmill("modbus-tcp", profile, host=h), limits) as belt:
        await belt.start()
        commanded = await belt.set_speed(4.0)     # ramps; returns the device-resolution value
        ...
        await belt.stop()                          # ramps down, then stops
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Self

from .contract import (
    KMH_PER_MPS,
    BeltState,
    Treadmill,
    TreadmillError,
    TreadmillNoAnswer,
    TreadmillRefused,
    TreadmillStatus,
)

logger = logging.getLogger(__name__)

#: a belt read back this slow stands still (a drive may report "stopped" while it coasts)
STILL_KMH = 0.05


class SpeedCapExceeded(TreadmillError):
    """A requested speed above the configured cap (nothing was sent)."""


class BeltLatched(TreadmillError):
    """The device reported a fault or e-stop; the belt stays stopped until an operator reset."""


class ContactLost(TreadmillError):
    """The device stopped answering; its own watchdog is now what stops the belt."""


class DriveNotAnswering(TreadmillNoAnswer):
    """A driver's no-answer, said for the operator: what failed, what stops the belt, what to do."""


class DriveAnsweredWrongly(TreadmillRefused):
    """A driver's refusal or garbled reply, said for the operator the same way."""


#: what an operator checks when the drive cannot be reached
CHECK_THE_LINK = "check the drive's power, its cable and its address, then start a new session"


@dataclass(frozen=True)
class SafetyLimits:
    """What SafeTreadmill enforces. Defaults suit the paper's 4 and 6 km/h protocol."""

    max_kmh: float = 8.0
    accel_mps2: float = 0.2
    #: how often the software ramp moves the setpoint
    ramp_tick_s: float = 0.1
    #: heartbeat period; None = a third of the device watchdog (at most 0.5 s)
    heartbeat_s: float | None = None
    #: how long the belt may take to read back "running" after a start command
    start_timeout_s: float = 3.0
    #: consecutive unanswered heartbeats before contact counts as lost
    heartbeat_failures: int = 2
    #: refuse a device without its own comm-loss watchdog (a crash would leave it running)
    require_device_watchdog: bool = True
    #: a heartbeat gap longer than this while the belt runs means this process stalled long
    #: enough for the device's watchdog to stop the belt: the belt is held. None = the device
    #: watchdog itself (two heartbeat periods for a device without one): a shorter stall left
    #: the belt running as commanded, and aborting then would stop it under the subject for
    #: nothing (measured: 0.7 s stalls beside two busy loops on a 2-core station)
    max_heartbeat_gap_s: float | None = None

    def __post_init__(self) -> None:
        if not (self.max_kmh > 0 and self.accel_mps2 > 0 and self.ramp_tick_s > 0):
            raise TreadmillError("safety limits: max_kmh, accel_mps2 and ramp_tick_s must be > 0")


class SafeTreadmill:
    """A driver wrapped in the safety rules above; an async context manager."""

    def __init__(
        self,
        driver: Treadmill,
        limits: SafetyLimits | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.driver = driver
        self.limits = limits or SafetyLimits()
        self._clock = clock
        self._lock = asyncio.Lock()
        self._heartbeat_task: asyncio.Task[None] | None = None
        self._connected = False
        self._device_ramp = False
        self._latched: str | None = None
        self._contact_lost: BaseException | None = None
        self._commanded_kmh = 0.0
        #: the belt was started by us and not stopped by us since: reading it stopped is a fault
        self._expect_running = False
        self._last_beat: float | None = None
        self._status_inflight: asyncio.Future[TreadmillStatus] | None = None
        self._previous_state: BeltState | None = None
        self.last_status: TreadmillStatus | None = None
        #: when (this clock) ``last_status`` was read; a reading only ever gets older
        self.last_status_at: float | None = None

    # -- lifecycle ------------------------------------------------------------------------

    async def __aenter__(self) -> Self:
        await self.connect()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is not None and not isinstance(exc, asyncio.CancelledError | KeyboardInterrupt):
            logger.error("leaving treadmill control on %s: stopping the belt now", exc_type)
            with contextlib.suppress(Exception):
                await self.stop(success=False)
        await self.close()

    async def connect(self) -> None:
        """Connect, arm the device watchdog, read the belt state, start heartbeats.

        Never starts the belt.
        """
        if self.limits.require_device_watchdog and not self.driver.watchdog_s:
            raise TreadmillError(
                f"{self.driver.name}: the device has no comm-loss watchdog, so a crash of this "
                "process would leave the belt running; refusing (require_device_watchdog=False "
                "overrides, for a supervised bench only)"
            )
        watchdog = self.driver.watchdog_s
        if watchdog and self.heartbeat_period_s > watchdog / 3.0 + 1e-9:
            raise TreadmillError(
                f"heartbeat every {self.heartbeat_period_s:g} s cannot keep a {watchdog:g} s "
                "device watchdog fed reliably; use at most a third of it"
            )
        await self.driver.connect()
        self._connected = True
        try:
            self._device_ramp = await self.driver.configure_ramp(self.limits.accel_mps2)
            async with self._lock:
                status = await self.driver.status()
        except BaseException:
            await self._close_driver()
            raise
        # ramps start from what the device is set to (or, lacking that, what it measures)
        known = status.target_kmh if status.target_kmh is not None else status.actual_kmh
        self._commanded_kmh = max(0.0, known)
        self._observe(status)
        if self._latched is not None and status.state is BeltState.RUNNING:
            await self._emergency_stop(self._latched)
        self._last_beat = self._clock()
        logger.info(
            "%s connected: belt %s at %.3f km/h, device watchdog %s, %s ramp",
            self.driver.name,
            status.state.value,
            status.actual_kmh,
            f"{self.driver.watchdog_s:g} s" if self.driver.watchdog_s else "none",
            "device" if self._device_ramp else "software",
        )
        self._heartbeat_task = asyncio.create_task(self._heartbeat_loop(), name="treadmill-hb")

    async def close(self) -> None:
        """Ramp a moving belt down and stop it, then release the device."""
        if not self._connected:
            return
        try:
            if self._contact_lost is None:
                status = await self._read_status()
                if status.state is BeltState.RUNNING:
                    await self.stop(success=True)
        except TreadmillError as exc:
            logger.error("could not stop the belt cleanly on close: %s", exc)
        finally:
            await self._close_driver()

    async def _close_driver(self) -> None:
        task, self._heartbeat_task = self._heartbeat_task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._connected = False
        await self.driver.close()

    # -- state ----------------------------------------------------------------------------

    @property
    def latched(self) -> str | None:
        """Why the belt is held (a device fault or e-stop), or None."""
        return self._latched

    @property
    def contact_lost(self) -> str | None:
        """Why the device is taken to be gone (unanswered heartbeats), or None."""
        return None if self._contact_lost is None else str(self._contact_lost) or "no answer"

    def status_age_s(self) -> float | None:
        """Seconds since the belt was last read back (None: never)."""
        return None if self.last_status_at is None else self._clock() - self.last_status_at

    @property
    def commanded_kmh(self) -> float:
        """The setpoint last sent, at device resolution."""
        return self._commanded_kmh

    @property
    def heartbeat_period_s(self) -> float:
        if self.limits.heartbeat_s is not None:
            return self.limits.heartbeat_s
        return self._default_heartbeat_s()

    def _default_heartbeat_s(self) -> float:
        watchdog = self.driver.watchdog_s
        return min(0.5, watchdog / 3.0) if watchdog else 0.5

    @property
    def max_heartbeat_gap_s(self) -> float:
        """The longest heartbeat gap that still counts as "this process kept up"."""
        if self.limits.max_heartbeat_gap_s is not None:
            return self.limits.max_heartbeat_gap_s
        return self.driver.watchdog_s or 2.0 * self._default_heartbeat_s()

    def heartbeat_gap_s(self) -> float:
        """Seconds since the device last heard a heartbeat from us (0 before connect)."""
        return 0.0 if self._last_beat is None else self._clock() - self._last_beat

    def quantise(self, kmh: float) -> float:
        """The speed the device will actually be commanded for a request of ``kmh``."""
        return self.driver.quantise(kmh)

    async def status(self) -> TreadmillStatus:
        """Read the belt state back from the device."""
        self._require_contact()
        async with self._explained():
            return await self._read_status()

    @contextlib.asynccontextmanager
    async def _explained(self) -> AsyncIterator[None]:
        """A driver error leaves this layer in words an operator can act on (the driver's own
        text kept in brackets): the session journals it as the reason it stopped."""
        try:
            yield
        except (DriveNotAnswering, DriveAnsweredWrongly):
            raise
        except TreadmillNoAnswer as exc:
            raise DriveNotAnswering(
                f"the belt drive is not answering ({exc}); {self._who_stops_the_belt()}; "
                f"{CHECK_THE_LINK}"
            ) from exc
        except TreadmillRefused as exc:
            raise DriveAnsweredWrongly(
                f"the belt drive refused a command or answered what this driver cannot read "
                f"({exc}); {self._who_stops_the_belt()}; check the drive's display for a fault "
                "and the cable for noise, then start a new session"
            ) from exc

    def _who_stops_the_belt(self) -> str:
        watchdog = self.driver.watchdog_s
        if watchdog:
            return (
                "the belt is being stopped (if no command gets through, the drive's own "
                f"{watchdog:g} s comm-loss watchdog stops it)"
            )
        return "the belt may still run: stop it at its console"

    async def _read_status(self) -> TreadmillStatus:
        """One read-back; callers that ask while one is on the wire share its answer, so the
        engine's polls never queue up in front of the heartbeat on a slow link."""
        inflight = self._status_inflight
        if inflight is None or inflight.done():
            inflight = self._status_inflight = asyncio.ensure_future(self._fetch_status())
            # a caller cancelled while it waited leaves the read to finish unawaited: its
            # failure is the callers' to see (if any still wait), not asyncio's to log
            inflight.add_done_callback(_consume_outcome)
        return await asyncio.shield(inflight)

    async def _fetch_status(self) -> TreadmillStatus:
        async with self._lock:
            status = await self.driver.status()
        self._observe(status)
        return status

    def _observe(self, status: TreadmillStatus) -> None:
        self._previous_state = self.last_status.state if self.last_status else None
        self.last_status, self.last_status_at = status, self._clock()
        if self._latched is not None:
            return
        self._check_heartbeat_gap()
        if self._latched is not None:
            return
        if status.state.is_latched:
            self._latched = f"device reports {status.state.value}" + (
                f" ({status.detail})" if status.detail else ""
            )
        elif status.state is BeltState.RUNNING and status.watchdog_armed is False:
            # someone started it without the comm-loss stop: a crash would leave it running
            self._latched = "belt running without the device's comm-loss watchdog"
        elif self._expect_running and self._stopped_unasked(status):
            self._expect_running = False
            self._latched = (
                f"the belt stopped without a stop command (reads {status.state.value} at "
                f"{status.actual_kmh:.2f} km/h): the device's comm-loss watchdog or its own "
                "controls stopped it"
            )
        elif status.state is BeltState.RUNNING and self._setpoint_disagrees(status):
            # a device that clamps or ignores setpoints is not doing what we think
            self._latched = (
                f"device setpoint reads {status.target_kmh:.3f} km/h, "
                f"commanded {self._commanded_kmh:.3f}"
            )
        else:
            return
        logger.error("%s: belt held until operator reset", self._latched)

    def _stopped_unasked(self, status: TreadmillStatus) -> bool:
        """A belt we drive that reads not running. A device that reads running only while
        the belt moves may read stopped at rest: then only a stop from speed counts."""
        if status.state is BeltState.RUNNING:
            return False
        if self.driver.reports_running_at_rest or status.state is not BeltState.STOPPED:
            return True
        previous = self._previous_state
        return previous is BeltState.RUNNING and self._commanded_kmh > STILL_KMH

    def _setpoint_disagrees(self, status: TreadmillStatus) -> bool:
        if status.target_kmh is None:
            return False
        tolerance = max(self.driver.resolution_kmh, 1e-6) * 0.5 + 1e-9
        return abs(status.target_kmh - self._commanded_kmh) > tolerance

    def _check_heartbeat_gap(self) -> None:
        """Latch when the device may have gone without a heartbeat long enough to trip."""
        if self._latched is not None or self._heartbeat_task is None:
            return
        # a stopped belt cannot be stopped under anyone: only a belt we drive is at stake
        gap = self.heartbeat_gap_s()
        if not self._expect_running or gap <= self.max_heartbeat_gap_s:
            return
        watchdog = self.driver.watchdog_s
        tripped = (
            f"; the device's {watchdog:g} s comm-loss watchdog has stopped the belt"
            if watchdog and gap > watchdog
            else "; the belt is being stopped"
        )
        self._latched = (
            f"the station stalled for {gap:.1f} s without a heartbeat to the treadmill "
            f"(limit {self.max_heartbeat_gap_s:.2f} s){tripped}"
        )
        self._expect_running = False
        logger.error("%s: belt held until operator reset", self._latched)

    def _require_contact(self) -> None:
        if not self._connected:
            raise TreadmillError("treadmill not connected")
        self._check_heartbeat_gap()
        if self._contact_lost is not None:
            raise ContactLost(
                f"the belt drive ({self.driver.name}) stopped answering ({self._contact_lost}); "
                f"{self._who_stops_the_belt()}; {CHECK_THE_LINK}"
            )

    # -- commands -------------------------------------------------------------------------

    async def start(self) -> None:
        """Start the belt at zero speed and wait until the device reads back running."""
        self._require_contact()
        async with self._explained():
            await self._start()

    async def _start(self) -> None:
        status = await self._read_status()
        if self._latched is not None:
            raise BeltLatched(f"not starting: {self._latched}; an operator reset is required")
        if status.state is BeltState.RUNNING:
            self._expect_running = True
            return
        async with self._lock:
            # a leftover setpoint would make the belt jump to it on start
            self._commanded_kmh = await self.driver.set_speed(0.0)
            await self.driver.start()
        deadline = self._clock() + self.limits.start_timeout_s
        while True:
            status = await self._read_status()
            if self._latched is not None:
                await self._emergency_stop(self._latched)
                raise BeltLatched(f"belt did not start: {self._latched}")
            if status.state is BeltState.RUNNING or self._started_at_rest(status):
                self._expect_running = True
                return
            if self._clock() > deadline:
                await self._emergency_stop("start not confirmed")
                raise TreadmillError(
                    f"{self.driver.name}: start command sent, but the belt still reads "
                    f"{status.state.value} after {self.limits.start_timeout_s:g} s"
                )
            await asyncio.sleep(0.02)

    def _started_at_rest(self, status: TreadmillStatus) -> bool:
        """A start the device accepted, for a device that reads running only when moving."""
        return (
            not self.driver.reports_running_at_rest
            and status.state is BeltState.STOPPED
            and status.actual_kmh <= STILL_KMH
        )

    async def set_speed(self, kmh: float, *, accel_mps2: float | None = None) -> float:
        """Ramp the running belt to ``kmh``; returns the speed commanded at device resolution.

        The ramp runs at the acceleration limit, or at ``accel_mps2`` when that is gentler (a
        protocol's own ramp; never faster than the limit). Refuses (before sending anything) a
        negative speed or one above the cap.
        """
        self._require_contact()
        target = self.check_speed(kmh)
        async with self._explained():
            await self._set_speed(kmh, target, self._ramp_rate_kmh_s(accel_mps2))
        return target

    def _ramp_rate_kmh_s(self, accel_mps2: float | None) -> float | None:
        """The software ramp's rate for a requested acceleration; None: the limit's, where
        the device may ramp by itself."""
        limit = self.limits.accel_mps2
        if accel_mps2 is None or accel_mps2 >= limit - 1e-12:
            return None
        if not math.isfinite(accel_mps2) or accel_mps2 <= 0:
            raise TreadmillError(f"acceleration must be > 0 m/s², not {accel_mps2}")
        return accel_mps2 * KMH_PER_MPS

    async def _set_speed(self, kmh: float, target: float, rate_kmh_s: float | None) -> None:
        if self._latched is not None:
            raise BeltLatched(f"not changing speed: {self._latched}")
        status = await self._read_status()
        started = self._expect_running and self._started_at_rest(status)
        if status.state is not BeltState.RUNNING and not started:
            raise TreadmillError(f"belt is {status.state.value}: start it before setting a speed")
        if not math.isclose(target, kmh, abs_tol=1e-6):
            logger.info(
                "%.3f km/h requested; device resolution %.4f km/h: commanding %.3f km/h",
                kmh,
                self.driver.resolution_kmh,
                target,
            )
        await self._ramp_to(target, rate_kmh_s)

    def check_speed(self, kmh: float) -> float:
        """The device-resolution speed for a request, or a refusal (negative, above the cap)."""
        if not math.isfinite(kmh) or kmh < 0:
            raise TreadmillError(f"speed must be a finite number >= 0 km/h, not {kmh}")
        cap = self.limits.max_kmh
        if kmh > cap:
            raise SpeedCapExceeded(f"{kmh:g} km/h is above the speed cap of {cap:g} km/h")
        target = self.driver.quantise(kmh)
        if target > cap:  # rounding to the device resolution must not cross the cap
            target -= self.driver.resolution_kmh
        return max(0.0, target)

    async def _ramp_to(self, target: float, rate_kmh_s: float | None = None) -> None:
        """To ``target`` at the limit (the device's own ramp where it has one), or along a
        software ramp at ``rate_kmh_s`` (gentler than the limit)."""
        try:
            if self._device_ramp and rate_kmh_s is None:
                await self._command(target)
            else:
                limit_kmh_s = self.limits.accel_mps2 * KMH_PER_MPS
                await self._software_ramp(target, min(rate_kmh_s or limit_kmh_s, limit_kmh_s))
        except (TreadmillError, OSError, TimeoutError) as exc:
            await self._emergency_stop(f"ramp to {target:.3f} km/h failed")
            if isinstance(exc, TreadmillError):
                raise
            raise TreadmillError(f"ramp to {target:.3f} km/h failed: {exc}") from exc

    async def _software_ramp(self, target: float, rate_kmh_s: float) -> None:
        """Move the setpoint along v0 ± a·t, rounded towards v0 so the line is never crossed."""
        start_kmh = self._commanded_kmh
        resolution = self.driver.resolution_kmh or 1e-9
        rising = target > start_kmh
        t0 = self._clock()
        while not math.isclose(self._commanded_kmh, target, abs_tol=1e-9):
            travelled = rate_kmh_s * (self._clock() - t0)
            if rising:
                ideal = min(target, start_kmh + travelled)
                step = math.floor(ideal / resolution + 1e-9) * resolution
            else:
                ideal = max(target, start_kmh - travelled)
                step = math.ceil(ideal / resolution - 1e-9) * resolution
            if math.isclose(ideal, target, abs_tol=1e-9):
                step = target
            if not math.isclose(step, self._commanded_kmh, abs_tol=1e-9):
                await self._command(step)
            if math.isclose(self._commanded_kmh, target, abs_tol=1e-9):
                break
            await asyncio.sleep(self.limits.ramp_tick_s)
            self._require_contact()
            if self._latched is not None:
                raise BeltLatched(f"ramp interrupted: {self._latched}")

    async def _command(self, kmh: float) -> None:
        async def send() -> None:
            async with self._lock:
                self._commanded_kmh = await self.driver.set_speed(kmh)

        # a command on the wire is always recorded, even when our caller is cancelled mid-way
        # (Ctrl-C during a ramp), or the next read-back would look like a disagreeing device
        await asyncio.shield(send())

    async def stop(self, success: bool = True) -> None:
        """Stop the belt: ``success=True`` ramps down first, False stops at once (quick stop)."""
        if not success:
            await self._emergency_stop("stop(success=False)")
            return
        self._require_contact()
        async with self._explained():
            await self._ramp_down_and_stop()

    async def _ramp_down_and_stop(self) -> None:
        status = await self._read_status()
        if status.state is BeltState.RUNNING and self._latched is None:
            await self._ramp_to(0.0)
        self._expect_running = False
        async with self._lock:
            await self.driver.stop(success=True)
        await self._read_status()

    async def _emergency_stop(self, reason: str) -> None:
        logger.error("%s: stopping the belt (stop(success=False))", reason)
        self._expect_running = False
        try:
            async with self._lock:
                await self.driver.stop(success=False)
        except Exception as exc:  # the device watchdog is the last line; say so
            logger.error("stop command failed (%s); relying on the device watchdog", exc)
        else:
            self._commanded_kmh = 0.0

    async def reset(self) -> None:
        """Operator reset after a fault or e-stop: clears the device fault and our latch."""
        self._require_contact()
        async with self._lock:
            await self.driver.reset_fault()
            status = await self.driver.status()
        if status.state.is_latched:
            self.last_status = status
            raise BeltLatched(f"device still reports {status.state.value} after reset")
        logger.warning("operator reset: clearing %s", self._latched)
        self._latched = None
        self._expect_running = False
        self._last_beat = self._clock()
        self._observe(status)

    # -- heartbeat ------------------------------------------------------------------------

    async def _heartbeat_loop(self) -> None:
        failures = 0
        period = self.heartbeat_period_s
        stopped_for = self._latched  # a latch found on connect was handled there
        while True:
            # beats on a fixed schedule from the previous send, so the device's interval is the
            # period (not period + the exchange's round trips) on a slow link or loaded host
            last = self._last_beat if self._last_beat is not None else self._clock()
            await asyncio.sleep(max(0.0, last + period - self._clock()))
            if self._latched is None:
                self._check_heartbeat_gap()
                if self._latched is not None:
                    stopped_for = self._latched
                    await self._emergency_stop(self._latched)
            try:
                async with self._lock:
                    # the gap measures this process keeping time, not the device answering
                    # (an unanswered heartbeat is the contact check below)
                    self._last_beat = self._clock()
                    await self.driver.heartbeat()
                await self._read_status()  # observed there: faults, e-stops, stops
            except (TreadmillError, OSError, TimeoutError) as exc:
                failures += 1
                logger.warning("treadmill heartbeat failed (%d): %s", failures, exc)
                if failures >= self.limits.heartbeat_failures:
                    self._contact_lost = exc
                    logger.error("lost contact with the treadmill; its watchdog stops the belt")
                    await self._emergency_stop("contact lost")
                    return
                continue
            failures = 0
            if self._latched is not None and self._latched != stopped_for:
                # take the run command away too, so clearing the e-stop cannot restart the belt
                stopped_for = self._latched
                await self._emergency_stop(self._latched)


def _consume_outcome(future: asyncio.Future[TreadmillStatus]) -> None:
    if not future.cancelled():
        future.exception()
