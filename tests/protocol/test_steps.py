"""The live step counter against the offline scorer, frame by frame on the same takes."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import replace
from functools import cache

import numpy as np
import pytest
from fixture_paths import BANDAI, bandai_files, require_fixtures
from step_agreement import Agreement, agreement

from mocapbench.motion import Take, TakeMeta
from mocapbench.motion.bvh import read_bvh
from mocapbench.motion.degrade import degradation_profile
from mocapbench.motion.skeletons import skeleton_template
from mocapbench.motion.walker import BeltSchedule, stream_frames, synthesize
from mocapbench.protocol.steps import LiveStepCounter, StepCounterError
from mocapbench.scoring.gait import cut_steps
from mocapbench.scoring.params import ScoringParameters

MAX_DELAY_S = 0.5
# optitrack with its occlusions left unfilled (NaN in the take) and 1 % of frames lost
HOLEY = degradation_profile("optitrack").with_changes(
    name="holey", gap_fill="none", occlusion_rate_hz=0.05, drop_rate=0.01
)


@cache
def walk(profile: str, rate_hz: float, seed: int = 3) -> Take:
    """4 km/h then 6 km/h with the ramp between (both speeds in one take)."""
    chosen = HOLEY if profile == "holey" else profile
    return synthesize(
        BeltSchedule.of((4.0, 30), (6.0, 30)), rate_hz=rate_hz, profile=chosen, seed=seed
    )


def check(result: Agreement, least_judged: int) -> None:
    assert len(result.judged) >= least_judged
    assert result.recall >= 0.98, (result.matched, len(result.judged))
    assert result.precision >= 0.98, (result.live_matched, len(result.live_judged))
    assert max(result.delays) <= MAX_DELAY_S
    assert min(result.delays) > 0


@pytest.mark.parametrize(
    ("profile", "rate_hz"),
    [
        ("ideal", 100.0),
        ("art", 250.0),
        ("vicon", 150.0),
        ("optitrack", 120.0),
        ("captury", 100.0),
        ("captury", 250.0),
        ("holey", 200.0),
    ],
)
def test_live_steps_match_offline_steps_on_synthetic_takes(profile: str, rate_hz: float) -> None:
    result = agreement(walk(profile, rate_hz))
    check(result, least_judged=25 if profile == "holey" else 55)
    if profile in ("ideal", "art", "captury"):  # no unfilled gaps: every step is usable
        assert result.matched == len(result.judged)


@pytest.mark.parametrize(
    ("profile", "rate_hz", "speed"), [("captury", 100.0, 6.0), ("optitrack", 250.0, 4.0)]
)
def test_live_steps_match_offline_on_a_live_stream(
    profile: str, rate_hz: float, speed: float
) -> None:
    """Frames as an emulated server sends them (occlusions hold the last value, causal
    filtering), recorded into a take and scored offline."""
    frames = list(
        itertools.islice(
            stream_frames(speed, rate_hz=rate_hz, profile=profile, seed=5), int(30 * rate_hz)
        )
    )
    take = Take.from_frames(skeleton_template("optitrack"), frames, TakeMeta(rate_hz=rate_hz))
    check(agreement(take), least_judged=45)


def test_the_oconnor_method_is_honoured() -> None:
    take = walk("vicon", 150.0)
    params = ScoringParameters(event_method="oconnor")
    result = agreement(take, params)
    check(result, least_judged=55)
    zeni = agreement(take)
    live = {(t.side, t.frame_number) for t in result.counter.toe_offs}
    assert live != {(t.side, t.frame_number) for t in zeni.counter.toe_offs}
    offline = {
        (side, int(take.frame[f])) for side, fs in result.offline.toe_offs.items() for f in fs
    }
    assert len(live - offline) <= 3  # the start-up and the end apart, the same events


@cache
def bandai() -> tuple[Take, ...]:
    require_fixtures(BANDAI / "dataset-2")
    return tuple(read_bvh(p) for p in bandai_files("dataset-2"))


@pytest.mark.fixtures
@pytest.mark.parametrize("method", ["zeni", "oconnor"])
def test_live_steps_match_offline_steps_on_real_walking(method: str) -> None:
    """24 real overground walks (30 Hz BVH): the live counter finds the offline steps."""
    judged = matched = live = live_matched = 0
    for take in bandai():
        result = agreement(take, ScoringParameters(event_method=method))
        assert max(result.delays) <= MAX_DELAY_S
        judged += len(result.judged)
        matched += result.matched
        live += len(result.live_judged)
        live_matched += result.live_matched
    assert judged >= 250
    assert matched / judged >= 0.98, (matched, judged)
    assert live_matched / live >= 0.98, (live_matched, live)


def test_steps_alternate_and_the_side_is_the_closing_toe_off() -> None:
    counter = agreement(walk("ideal", 100.0)).counter
    side_at = {t.frame_number: t.side for t in counter.toe_offs}
    for step in counter.steps:
        assert side_at[step.stop_frame] == step.side
        assert side_at[step.start_frame] != step.side
        assert step.detected_s - step.stop_s <= MAX_DELAY_S
    assert all(a.stop_frame == b.start_frame for a, b in itertools.pairwise(counter.steps))
    assert all(a.side != b.side for a, b in itertools.pairwise(counter.steps))
    assert (
        abs(
            sum(s.side == "left" for s in counter.steps)
            - sum(s.side == "right" for s in counter.steps)
        )
        <= 1
    )


def test_push_returns_each_step_once_when_it_completes() -> None:
    take = walk("ideal", 100.0)
    counter = LiveStepCounter(take.skeleton, take.rate_hz)
    returned = []
    for frame in take.frames():
        for step in counter.push(frame):
            assert step.detected_s == frame.source_time
            returned.append(step)
    assert returned == counter.steps and len(returned) > 50


def random_sizes(seed: int, most: int) -> Iterator[int]:
    rng = np.random.default_rng(seed)
    while True:
        yield int(rng.integers(1, most + 1))


@pytest.mark.parametrize(("profile", "rate_hz"), [("holey", 200.0), ("art", 250.0)])
def test_batches_find_the_offline_steps_at_the_frames_that_complete_them(
    profile: str, rate_hz: float
) -> None:
    """Batches of 1-80 frames, as a loaded host hands them out: the steps agree with the
    offline scorer within the delay bound, and each is returned with the index of the frame
    whose arrival completed it."""
    take = walk(profile, rate_hz)
    check(
        agreement(take, batches=random_sizes(7, 80)),
        least_judged=25 if profile == "holey" else 55,
    )
    counter = LiveStepCounter(take.skeleton, take.rate_hz)
    frames = list(take.frames())
    returned = []
    done = 0
    for size in itertools.islice(random_sizes(11, 80), len(frames)):
        batch = frames[done : done + size]
        done += size
        for index, step in counter.push_batch(batch):
            assert step.detected_s == batch[index].source_time
            assert step.stop_s <= batch[index].source_time
            returned.append(step)
    assert returned == counter.steps and len(returned) >= 25


def test_duplicates_and_a_restart_inside_one_batch() -> None:
    take = walk("ideal", 100.0)
    frames = list(take.frames())[:1500]
    doubled = [f for frame in frames for f in (frame, frame)]
    counter = LiveStepCounter(take.skeleton, take.rate_hz)
    for k in range(0, len(doubled), 64):
        counter.push_batch(doubled[k : k + 64])
    offline = cut_steps(take)
    late = take.time[0] + 1.5  # after the start-up
    expected = {
        (s.side, int(take.frame[s.start]), int(take.frame[s.stop]))
        for s in offline.steps
        if take.time[s.start] >= late and s.stop < 1500 - 60
    }
    found = {(s.side, s.start_frame, s.stop_frame) for s in counter.steps}
    assert expected and expected <= found
    steps = len(counter.steps)
    restarted = [replace(f, frame_number=f.frame_number - 1500) for f in frames[:140]]
    assert counter.push_batch(frames[1400:1500] + restarted) == []
    assert len(counter.steps) == steps


def test_an_unfilled_occlusion_rejects_the_step_with_the_offline_reason() -> None:
    take = walk("ideal", 100.0)
    offline = cut_steps(take)
    victim = offline.steps[30]
    rotation = take.rotation.copy()
    rotation[victim.start + 10, 5] = np.nan  # one joint, one frame
    holed = replace(take, rotation=rotation)
    result = agreement(holed)
    offline_reasons = {(r.start, r.reason) for r in result.offline.rejected}
    assert (victim.start, "missing samples (unfilled occlusion) inside the step") in offline_reasons
    live = [r for r in result.counter.rejected if r.step.start_frame == victim.start]
    assert [r.reason for r in live] == ["missing samples (unfilled occlusion) inside the step"]


def test_a_gap_in_the_stream_restarts_the_count_and_no_step_spans_it() -> None:
    take = walk("ideal", 100.0)
    frames = list(take.frames())
    gap = slice(2000, 2200)  # two seconds lost
    kept = frames[: gap.start] + frames[gap.stop :]
    counter = LiveStepCounter(take.skeleton, take.rate_hz)
    for frame in kept:
        counter.push(frame)
    lost = (frames[gap.start].frame_number, frames[gap.stop].frame_number)
    assert not [s for s in counter.steps if s.start_frame < lost[1] and s.stop_frame > lost[0]]
    after = [s for s in counter.steps if s.start_frame >= lost[1]]
    assert len(after) >= 20  # counting went on after the start-up


def test_duplicates_are_ignored_and_a_restarted_stream_resets() -> None:
    take = walk("ideal", 100.0)
    counter = LiveStepCounter(take.skeleton, take.rate_hz)
    frames = list(take.frames())[:1500]
    for frame in frames:
        counter.push(frame)
        counter.push(frame)
    once = LiveStepCounter(take.skeleton, take.rate_hz)
    for frame in frames:
        once.push(frame)
    assert counter.steps == once.steps and counter.steps
    steps = len(counter.steps)
    restarted = [replace(f, frame_number=f.frame_number - 1500) for f in frames[:140]]
    for frame in restarted:  # numbers go back: a new stream, nothing pairs across
        assert counter.push(frame) == []
    assert len(counter.steps) == steps


def test_reset_forgets_the_pending_toe_off_but_keeps_the_log() -> None:
    take = walk("ideal", 100.0)
    counter = LiveStepCounter(take.skeleton, take.rate_hz)
    frames = list(take.frames())
    for frame in frames[:1000]:
        counter.push(frame)
    before = list(counter.steps)
    counter.reset()
    for frame in frames[1000:1400]:
        counter.push(frame)
    assert counter.steps[: len(before)] == before
    assert all(s.start_frame >= 1000 for s in counter.steps[len(before) :])


def test_settings_that_cannot_keep_the_delay_bound_are_refused() -> None:
    skeleton = skeleton_template("optitrack")
    with pytest.raises(StepCounterError, match="max_delay_s"):
        LiveStepCounter(skeleton, 100.0, max_delay_s=0.1)
    with pytest.raises(StepCounterError, match="window_s"):
        LiveStepCounter(skeleton, 100.0, window_s=1.0)
    with pytest.raises(StepCounterError, match="rate"):
        LiveStepCounter(skeleton, 0.0)


def test_a_longer_delay_budget_is_honoured() -> None:
    take = walk("optitrack", 120.0)
    counter = LiveStepCounter(take.skeleton, take.rate_hz, max_delay_s=1.0)
    for frame in take.frames():
        counter.push(frame)
    delays = [t.detected_s - t.time_s for t in counter.toe_offs]
    assert 0.9 < max(delays) <= 1.0
    assert len(counter.steps) >= 55
