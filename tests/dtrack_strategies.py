"""Hypothesis strategies for whole DTrack frames (every line type the codec knows)."""

from __future__ import annotations

from dataclasses import replace

from hypothesis import strategies as st

from mocapbench.adapters.mocap.dtrack.codec import (
    Body6D,
    DTrackFrame,
    Finger,
    Flystick,
    Hand,
    Human,
    HumanJoint,
    InertialBody,
    Marker,
    MeasurementTool,
    Timestamp2,
)

ids = st.integers(0, 500)
counts = st.integers(0, 300)
numbers = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
qualities = st.one_of(st.just(-1.0), st.floats(0, 1))
vec3 = st.tuples(numbers, numbers, numbers)
matrix9 = st.tuples(*[st.floats(-1, 1)] * 9)


def small(strategy: st.SearchStrategy) -> st.SearchStrategy:
    return st.none() | st.lists(strategy, max_size=3).map(tuple)


bodies = st.builds(Body6D, ids, qualities, vec3, matrix9, st.none() | vec3)
flysticks = st.integers(0, 70).flatmap(
    lambda n_buttons: st.builds(
        Flystick,
        ids,
        qualities,
        st.just(n_buttons),
        vec3,
        matrix9,
        st.lists(
            st.integers(0, 2**32 - 1),
            min_size=(n_buttons + 31) // 32,
            max_size=(n_buttons + 31) // 32,
        ).map(tuple),
        st.lists(st.floats(-1, 1), max_size=3).map(tuple),
    )
)
tools = st.builds(MeasurementTool, ids, qualities, st.integers(0, 15), vec3, matrix9)
joints = st.builds(HumanJoint, ids, qualities, vec3, vec3, matrix9)
humans = st.builds(Human, ids, st.lists(joints, max_size=4).map(tuple))
inertial = st.builds(InertialBody, ids, st.integers(0, 3), numbers, vec3, matrix9)
markers = st.builds(Marker, ids, qualities, vec3)
fingers = st.builds(Finger, vec3, matrix9, *[numbers] * 6)
hands = st.builds(
    Hand, ids, qualities, st.integers(0, 1), vec3, matrix9, st.lists(fingers, max_size=5).map(tuple)
)


def _consistent(frame: DTrackFrame) -> DTrackFrame:
    """A calibrated count sent on a 6df2/6dj line exists only when that line does."""
    return replace(
        frame,
        flysticks_calibrated=frame.flysticks_calibrated if frame.flysticks is not None else 0,
        humans_calibrated=frame.humans_calibrated if frame.humans is not None else 0,
    )


frames = st.builds(
    DTrackFrame,
    frame_counter=st.none() | st.integers(0, 2**32 - 1),
    timestamp=st.none() | st.floats(0, 86400),
    timestamp2=st.none()
    | st.builds(Timestamp2, st.integers(0, 2**32), st.integers(0, 999_999), st.integers(0, 10**6)),
    bodies_calibrated=st.none() | counts,
    bodies=small(bodies),
    flysticks_calibrated=counts,
    flysticks=small(flysticks),
    tools=small(tools),
    hands_calibrated=st.none() | counts,
    hands=small(hands),
    humans_calibrated=counts,
    humans=small(humans),
    inertial=small(inertial),
    markers=small(markers),
).map(_consistent)
