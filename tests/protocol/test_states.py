"""The transition table, walked completely: every allowed move succeeds, every other is refused."""

from __future__ import annotations

import pytest

from mocapbench.protocol.states import (
    TRANSITIONS,
    SessionState,
    SessionStateMachine,
    Transition,
    TransitionRefused,
)

S = SessionState
ALL_PAIRS = [(source, target) for source in S for target in S]


def test_the_table_covers_every_state_and_aborted_is_reachable_from_every_live_state() -> None:
    assert set(TRANSITIONS) == set(S)
    for state in S:
        if state in (S.DONE, S.ABORTED):
            assert TRANSITIONS[state] == frozenset()
        else:
            assert S.ABORTED in TRANSITIONS[state]
    assert TRANSITIONS[S.CHECKING] == {S.READY, S.IDLE, S.ABORTED}
    assert TRANSITIONS[S.PAUSED] == {S.RAMPING, S.ABORTED}
    assert TRANSITIONS[S.RECORDING] == {S.RAMPING, S.RAMP_DOWN, S.PAUSING, S.WAITING, S.ABORTED}
    # a lost stream waits; it leads back only to ready or to the stage again (ramping)
    assert TRANSITIONS[S.WAITING] == {S.READY, S.RAMPING, S.ABORTED}
    assert {s for s in S if S.WAITING in TRANSITIONS[s]} == {
        S.READY,
        S.RAMPING,
        S.SETTLING,
        S.RECORDING,
    }


@pytest.mark.parametrize(("source", "target"), ALL_PAIRS, ids=[f"{a}-{b}" for a, b in ALL_PAIRS])
def test_every_pair_of_states_is_allowed_exactly_when_the_table_says(
    source: SessionState, target: SessionState
) -> None:
    machine = SessionStateMachine(initial=source)
    seen: list[Transition] = []
    machine.add_listener(seen.append)
    if target in TRANSITIONS[source]:
        transition = machine.go(target, "walk the table", stage=1)
        assert machine.state is target
        assert (transition.source, transition.target, transition.stage) == (source, target, 1)
        assert transition.at.tzinfo is not None and transition.at.utcoffset().total_seconds() == 0
        assert machine.journal == [transition] == seen
    else:
        with pytest.raises(TransitionRefused, match=f"{source.value} -> {target.value}"):
            machine.go(target, "not allowed")
        assert machine.state is source
        assert machine.journal == [] == seen


def test_a_whole_session_with_a_pause_is_a_path_through_the_table() -> None:
    machine = SessionStateMachine()
    path = [
        (S.CHECKING, None),
        (S.IDLE, None),  # a check failed
        (S.CHECKING, None),
        (S.READY, None),
        (S.RAMPING, 0),
        (S.SETTLING, 0),
        (S.RECORDING, 0),
        (S.PAUSING, 0),
        (S.PAUSED, 0),
        (S.RAMPING, 0),  # resume repeats the stage
        (S.SETTLING, 0),
        (S.RECORDING, 0),
        (S.RAMPING, 1),
        (S.SETTLING, 1),
        (S.RECORDING, 1),
        (S.RAMP_DOWN, None),
        (S.SCORING, None),
        (S.DONE, None),
    ]
    for target, stage in path:
        machine.go(target, f"to {target}", stage)
    assert [t.target for t in machine.journal] == [t for t, _ in path]
    assert [t.reason for t in machine.journal][-1] == "to done"
    with pytest.raises(TransitionRefused):
        machine.go(S.ABORTED, "too late")


def test_a_failing_listener_does_not_stop_the_transition_or_the_other_listeners() -> None:
    machine = SessionStateMachine()
    seen: list[Transition] = []

    def broken(_t: Transition) -> None:
        raise RuntimeError("display crashed")

    machine.add_listener(broken)
    machine.add_listener(seen.append)
    machine.go(S.CHECKING, "start")
    assert machine.state is S.CHECKING and len(seen) == 1
