"""SafeTreadmill over the simulated belt: the safety rules that need no wire."""

from __future__ import annotations

import asyncio
import gc
import re
import time
from dataclasses import replace

import pytest
from treadmill_helpers import max_acceleration_mps2, wait_for

from mocapbench.adapters.treadmill.contract import (
    KMH_PER_MPH,
    BeltState,
    TreadmillError,
    TreadmillStatus,
)
from mocapbench.adapters.treadmill.safety import (
    BeltLatched,
    SafeTreadmill,
    SafetyLimits,
    SpeedCapExceeded,
)
from mocapbench.adapters.treadmill.sim import SimTreadmill

FAST = SafetyLimits(accel_mps2=8.0, ramp_tick_s=0.02, heartbeat_s=0.05)
RAMP = SafetyLimits(accel_mps2=2.0, ramp_tick_s=0.02, heartbeat_s=0.05)


def test_connect_never_starts_the_belt_and_start_clears_a_leftover_setpoint() -> None:
    async def scenario() -> None:
        sim = SimTreadmill(accel_mps2=20.0)
        sim.belt.target_kmh = 6.0  # left over from an earlier session
        async with SafeTreadmill(sim, FAST) as belt:
            await asyncio.sleep(0.15)  # a few heartbeats
            assert (await belt.status()).state is BeltState.STOPPED
            assert sim.belt.actual_kmh == 0.0
            await belt.start()
            await asyncio.sleep(0.1)
            assert sim.belt.target_kmh == 0.0
            assert sim.belt.actual_kmh == 0.0

    asyncio.run(scenario())


def test_speed_above_the_cap_is_refused_before_anything_is_sent() -> None:
    async def scenario() -> None:
        sim = SimTreadmill()
        async with SafeTreadmill(sim, SafetyLimits(max_kmh=6.5, heartbeat_s=0.05)) as belt:
            await belt.start()
            with pytest.raises(SpeedCapExceeded, match=r"6\.5"):
                await belt.set_speed(6.6)
            with pytest.raises(TreadmillError):
                await belt.set_speed(-1.0)
            assert sim.belt.target_kmh == 0.0

    asyncio.run(scenario())


def test_measured_acceleration_never_exceeds_the_limit() -> None:
    async def scenario() -> tuple[float, list[tuple[float, float]]]:
        sim = SimTreadmill(accel_mps2=10.0)  # the belt itself could go five times faster
        samples: list[tuple[float, float]] = []
        async with SafeTreadmill(sim, RAMP) as belt:
            await belt.start()

            async def sample() -> None:
                while True:
                    samples.append((time.monotonic(), await sim.read_speed()))
                    await asyncio.sleep(0.005)

            sampler = asyncio.create_task(sample())
            t0 = time.monotonic()
            await belt.set_speed(6.0)
            ramp_s = time.monotonic() - t0
            await belt.stop()
            sampler.cancel()
        # 0 -> 6 km/h at 2 m/s² is 0.83 s: the ramp is not trivially slow either
        assert 0.8 < ramp_s < 1.2
        return t0, samples

    t0, samples = asyncio.run(scenario())
    assert max(v for _, v in samples) == pytest.approx(6.0)
    # the belt never gets ahead of the line v = a·t from the moment the ramp was asked for ...
    rising = [(t, v) for t, v in samples if t >= t0 and v < 6.0 - 1e-9]
    assert all(v <= 2.0 * 3.6 * (t - t0) + 1e-9 for t, v in rising)
    # ... and over any quarter second (a few setpoint steps) it averages within the limit
    assert max_acceleration_mps2(samples, window_s=0.25) <= 2.0 * 1.1


def _timed_ramp(accel_mps2: float | None) -> tuple[float, list[tuple[float, float]]]:
    """0 -> 6 km/h under RAMP (2 m/s²) asking for ``accel_mps2``: the ramp's wall time and
    the belt's speed samples."""

    async def scenario() -> tuple[float, list[tuple[float, float]]]:
        sim = SimTreadmill(accel_mps2=10.0)
        samples: list[tuple[float, float]] = []
        async with SafeTreadmill(sim, RAMP) as belt:
            await belt.start()

            async def sample() -> None:
                while True:
                    samples.append((time.monotonic(), await sim.read_speed()))
                    await asyncio.sleep(0.005)

            sampler = asyncio.create_task(sample())
            t0 = time.monotonic()
            await belt.set_speed(6.0, accel_mps2=accel_mps2)
            ramp_s = time.monotonic() - t0
            sampler.cancel()
            await belt.stop()
        return ramp_s, samples

    return asyncio.run(scenario())


def test_a_gentler_acceleration_asked_for_is_followed() -> None:
    ramp_s, samples = _timed_ramp(0.5)  # a protocol's ramp, a quarter of the limit
    # 0 -> 6 km/h at 0.5 m/s² is 3.33 s (at the limit it would be 0.83 s)
    assert 3.2 < ramp_s < 4.0
    assert max_acceleration_mps2(samples, window_s=0.5) <= 0.5 * 1.15


def test_a_faster_acceleration_asked_for_is_held_to_the_limit() -> None:
    ramp_s, samples = _timed_ramp(20.0)
    assert 0.8 < ramp_s < 1.2
    assert max_acceleration_mps2(samples, window_s=0.25) <= 2.0 * 1.1


def test_an_acceleration_that_is_not_positive_is_refused_before_anything_is_sent() -> None:
    async def scenario() -> None:
        sim = SimTreadmill()
        async with SafeTreadmill(sim, RAMP) as belt:
            await belt.start()
            for bad in (0.0, -1.0, float("nan")):
                with pytest.raises(TreadmillError, match="acceleration"):
                    await belt.set_speed(4.0, accel_mps2=bad)
            assert sim.belt.target_kmh == 0.0

    asyncio.run(scenario())


def test_speed_is_rounded_to_the_device_resolution_and_reported() -> None:
    async def scenario() -> None:
        sim = SimTreadmill(accel_mps2=20.0, resolution_kmh=0.1 * KMH_PER_MPH)
        async with SafeTreadmill(sim, FAST) as belt:
            assert belt.quantise(4.0) == pytest.approx(4.023, abs=1e-3)
            assert belt.quantise(6.0) == pytest.approx(5.955, abs=1e-3)
            await belt.start()
            assert await belt.set_speed(4.0) == pytest.approx(4.023, abs=1e-3)
            assert belt.commanded_kmh == pytest.approx(4.023, abs=1e-3)

    asyncio.run(scenario())


def test_rounding_never_crosses_the_cap() -> None:
    sim = SimTreadmill(resolution_kmh=0.1 * KMH_PER_MPH)
    belt = SafeTreadmill(sim, SafetyLimits(max_kmh=4.0))
    # 4.0 km/h rounds to 4.023 on this device: above a 4.0 cap, so one step lower
    assert belt.check_speed(4.0) == pytest.approx(3.862, abs=1e-3)


def test_estop_latches_until_an_operator_reset() -> None:
    async def scenario() -> None:
        sim = SimTreadmill(accel_mps2=20.0)
        async with SafeTreadmill(sim, FAST) as belt:
            await belt.start()
            await belt.set_speed(4.0)
            sim.belt.trip(time.monotonic(), estop=True)
            await wait_for(lambda: belt.latched is not None, timeout_s=0.5)
            # the e-stop is released at the device, but the belt stays held
            sim.belt.reset(time.monotonic())
            with pytest.raises(BeltLatched):
                await belt.start()
            with pytest.raises(BeltLatched):
                await belt.set_speed(4.0)
            await asyncio.sleep(0.1)
            assert not sim.belt.running  # nothing restarted it
            await belt.reset()
            await belt.start()
            assert sim.belt.running

    asyncio.run(scenario())


def test_a_device_without_a_watchdog_is_refused() -> None:
    async def scenario() -> None:
        with pytest.raises(TreadmillError, match="watchdog"):
            await SafeTreadmill(SimTreadmill(watchdog_s=0)).connect()

    asyncio.run(scenario())


def test_heartbeat_keeps_the_device_watchdog_fed_while_idle_at_speed() -> None:
    async def scenario() -> None:
        sim = SimTreadmill(accel_mps2=20.0, watchdog_s=0.2)
        async with SafeTreadmill(sim, SafetyLimits(accel_mps2=5.0, ramp_tick_s=0.02)) as belt:
            await belt.start()
            await belt.set_speed(4.0)
            await asyncio.sleep(0.6)  # three watchdog periods with no command of ours
            assert sim.belt.running
            assert not sim.belt.watchdog_tripped

    asyncio.run(scenario())


def test_leaving_the_context_ramps_down_and_stops() -> None:
    async def scenario() -> None:
        sim = SimTreadmill(accel_mps2=20.0)
        async with SafeTreadmill(sim, FAST) as belt:
            await belt.start()
            await belt.set_speed(4.0)
        assert not sim.belt.running
        assert sim.belt.target_kmh == 0.0

    asyncio.run(scenario())


def test_a_heartbeat_too_slow_for_the_device_watchdog_is_refused() -> None:
    async def scenario() -> None:
        sim = SimTreadmill(watchdog_s=0.3)
        with pytest.raises(TreadmillError, match="a third"):
            await SafeTreadmill(sim, SafetyLimits(heartbeat_s=0.2)).connect()
        assert not sim._connected

    asyncio.run(scenario())


def test_a_device_that_silently_clamps_the_setpoint_is_stopped_and_held() -> None:
    async def scenario() -> None:
        sim = SimTreadmill(accel_mps2=20.0)
        sim.belt.max_kmh = 3.0  # like Woodway: "excessive values are reduced" without a fault
        async with SafeTreadmill(sim, RAMP) as belt:
            await belt.start()
            with pytest.raises(BeltLatched, match=r"setpoint reads 3\.000"):
                await belt.set_speed(4.0)
            assert not sim.belt.running

    asyncio.run(scenario())


# -- a belt that stopped under the subject never starts again by itself (issue 14) ------------


def test_a_stalled_process_holds_the_belt_and_refuses_to_move_it_again() -> None:
    """The event loop blocked longer than the device watchdog: the device stopped the belt;
    every later command is refused until an operator reset, and the reason says so."""

    async def scenario() -> None:
        sim = SimTreadmill(accel_mps2=20.0, watchdog_s=0.5)
        async with SafeTreadmill(sim, FAST) as belt:
            await belt.start()
            await belt.set_speed(4.0)
            await wait_for(lambda: sim.actual_kmh() > 3.9, timeout_s=2.0)
            time.sleep(0.8)  # the whole loop stalls: no heartbeat reaches the device
            status = await belt.status()  # reading is allowed, and notices the gap
            assert status.state is BeltState.STOPPED and sim.belt.watchdog_tripped
            stalled = re.search(r"stalled for ([0-9.]+) s", belt.latched or "")
            assert stalled and float(stalled.group(1)) >= 0.8, belt.latched
            assert "watchdog has stopped the belt" in belt.latched
            with pytest.raises(BeltLatched):
                await belt.start()
            with pytest.raises(BeltLatched):
                await belt.set_speed(4.0)
            await asyncio.sleep(0.2)
            assert not sim.belt.running  # coasting down at the drive's own deceleration
            await belt.reset()  # the operator
            assert belt.latched is None
            await belt.start()

    asyncio.run(scenario())


def test_a_stall_shorter_than_the_gap_limit_changes_nothing() -> None:
    async def scenario() -> None:
        sim = SimTreadmill(accel_mps2=20.0, watchdog_s=1.5)  # gap limit: the watchdog
        async with SafeTreadmill(sim, FAST) as belt:
            await belt.start()
            await belt.set_speed(2.0)
            time.sleep(0.9)  # longer than two heartbeat periods, shorter than the watchdog
            await belt.set_speed(3.0)
            assert belt.latched is None and not sim.belt.watchdog_tripped
            assert belt.max_heartbeat_gap_s == pytest.approx(1.5)

    asyncio.run(scenario())


def test_a_belt_stopped_behind_our_back_is_held_not_restarted() -> None:
    """Stopped at the console (or by the device's watchdog) while we drove it: start() and
    set_speed() refuse until an operator reset."""

    async def scenario() -> None:
        sim = SimTreadmill(accel_mps2=20.0)
        async with SafeTreadmill(sim, FAST) as belt:
            await belt.start()
            await belt.set_speed(3.0)
            sim.belt.stop(sim._now())  # not through SafeTreadmill
            await asyncio.sleep(0.15)  # a heartbeat or two read it back
            assert belt.latched is not None and "without a stop command" in belt.latched
            with pytest.raises(BeltLatched):
                await belt.start()
            assert not sim.belt.running

    asyncio.run(scenario())


def test_stopping_through_safe_treadmill_and_starting_again_is_allowed() -> None:
    async def scenario() -> None:
        sim = SimTreadmill(accel_mps2=20.0)
        async with SafeTreadmill(sim, FAST) as belt:
            await belt.start()
            await belt.set_speed(2.0)
            await belt.stop()
            await asyncio.sleep(0.15)
            assert belt.latched is None
            await belt.start()
            assert (await belt.status()).state is BeltState.RUNNING

    asyncio.run(scenario())


# -- a controller that reads "running" only while the belt moves (issue 14) -------------------


class MovingOnlySim(SimTreadmill):
    """A drive whose running bit is set only while the belt moves."""

    async def status(self) -> TreadmillStatus:
        status = await super().status()
        if status.state is BeltState.RUNNING and status.actual_kmh <= 0.05:
            return replace(status, state=BeltState.STOPPED)
        return status


def test_a_drive_that_reads_running_only_when_moving_cannot_start_by_default() -> None:
    async def scenario() -> None:
        sim = MovingOnlySim(accel_mps2=20.0)
        async with SafeTreadmill(sim, replace(FAST, start_timeout_s=0.3)) as belt:
            with pytest.raises(TreadmillError, match="still reads stopped"):
                await belt.start()

    asyncio.run(scenario())


def test_the_profile_choice_lets_such_a_drive_start_and_still_catches_an_unasked_stop() -> None:
    async def scenario() -> None:
        sim = MovingOnlySim(accel_mps2=20.0)
        sim.reports_running_at_rest = False
        async with SafeTreadmill(sim, FAST) as belt:
            await belt.start()
            await belt.set_speed(3.0)
            await wait_for(lambda: sim.actual_kmh() > 2.9, timeout_s=2.0)
            assert (await belt.status()).state is BeltState.RUNNING
            await asyncio.sleep(0.2)
            assert belt.latched is None
            sim.belt.stop(sim._now())  # stopped at the console, from speed
            await wait_for(lambda: belt.latched is not None, timeout_s=5.0)
            assert "without a stop command" in (belt.latched or "")
            with pytest.raises(BeltLatched):
                await belt.start()

    asyncio.run(scenario())


def test_reports_running_at_rest_comes_from_the_profile() -> None:
    from mocapbench.adapters.treadmill.registry import TreadmillProfile, open_treadmill

    plain = TreadmillProfile("sim", "sim")
    assert open_treadmill("sim", plain).reports_running_at_rest is True
    moving = TreadmillProfile("sim", "sim", settings={"reports_running_at_rest": False})
    assert open_treadmill("sim", moving).reports_running_at_rest is False
    wrong = TreadmillProfile("sim", "sim", settings={"reports_running_at_rest": "no"})
    with pytest.raises(TreadmillError, match="reports_running_at_rest"):
        open_treadmill("sim", wrong)


class _FailingStatus(SimTreadmill):
    """A belt whose read-back fails slowly once told to (a link that has just gone)."""

    failing = False

    async def status(self) -> TreadmillStatus:
        if self.failing:
            await asyncio.sleep(0.05)
            raise TreadmillError("sim: not connected")
        return await super().status()


def test_a_read_back_whose_caller_was_cancelled_fails_without_an_unretrieved_error() -> None:
    # the engine's poll is cancelled at the end of a session while the shared read is on the
    # wire; that read failing afterwards must not reach asyncio's "never retrieved" log
    unhandled: list[dict[str, object]] = []

    async def scenario() -> None:
        asyncio.get_running_loop().set_exception_handler(lambda _loop, ctx: unhandled.append(ctx))
        sim = _FailingStatus()
        async with SafeTreadmill(sim, FAST) as belt:
            sim.failing = True
            poll = asyncio.ensure_future(belt.status())
            await asyncio.sleep(0.01)
            poll.cancel()
            with pytest.raises(asyncio.CancelledError):
                await poll
            await asyncio.sleep(0.1)  # the shared read fails meanwhile
            sim.failing = False
            del poll
            gc.collect()
            await asyncio.sleep(0)

    asyncio.run(scenario())
    assert [c.get("message") for c in unhandled] == []
