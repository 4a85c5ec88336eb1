"""The session state machine: the allowed transitions are a table (bluesky's RunEngine is the
model); every transition is journaled with its reason and published to listeners.

::

    idle -> checking -> ready -> ramping -> settling -> recording -> ramping (next stage) ...
                 |                  \\          |           |
                 v (checks failed)   +----------+-----------+--> pausing -> paused -> ramping
                idle                                        |
                                                            +--> ramp_down -> scoring -> done
    ready, ramping, settling, recording -> waiting (the mocap stream was lost) -> ready (it came
    back before the operator confirmed) or ramping (it came back mid-stage: the stage again)
    any state that is not done/aborted -> aborted
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from types import MappingProxyType

from mocapbench.motion import MocapbenchError

logger = logging.getLogger(__name__)


class SessionState(enum.StrEnum):
    IDLE = "idle"
    CHECKING = "checking"
    READY = "ready"
    RAMPING = "ramping"
    SETTLING = "settling"
    RECORDING = "recording"
    #: the mocap stream was lost; the belt keeps its speed until the stream is back (or the
    #: limit ends the session)
    WAITING = "waiting"
    PAUSING = "pausing"
    PAUSED = "paused"
    RAMP_DOWN = "ramp_down"
    SCORING = "scoring"
    DONE = "done"
    ABORTED = "aborted"

    @property
    def is_terminal(self) -> bool:
        return self in (SessionState.DONE, SessionState.ABORTED)


S = SessionState
_FORWARD: dict[SessionState, set[SessionState]] = {
    S.IDLE: {S.CHECKING},
    S.CHECKING: {S.READY, S.IDLE},  # idle: a check failed
    S.READY: {S.RAMPING, S.WAITING},  # operator confirmed: the first stage
    S.RAMPING: {S.SETTLING, S.PAUSING, S.WAITING},
    S.SETTLING: {S.RECORDING, S.PAUSING, S.WAITING},
    S.RECORDING: {S.RAMPING, S.RAMP_DOWN, S.PAUSING, S.WAITING},  # ramping: the next stage
    # the stream is back: ready (no stage had begun) or the interrupted stage again
    S.WAITING: {S.READY, S.RAMPING},
    S.PAUSING: {S.PAUSED},
    S.PAUSED: {S.RAMPING},  # resume: the interrupted stage again
    S.RAMP_DOWN: {S.SCORING},
    S.SCORING: {S.DONE},
    S.DONE: set(),
    S.ABORTED: set(),
}

#: allowed targets of every state; ABORTED is reachable from every non-terminal state
TRANSITIONS: Mapping[SessionState, frozenset[SessionState]] = MappingProxyType(
    {
        state: frozenset(targets | ({S.ABORTED} if not state.is_terminal else set()))
        for state, targets in _FORWARD.items()
    }
)

#: where an operator's pause request is honoured
PAUSABLE = frozenset({S.RAMPING, S.SETTLING, S.RECORDING})


class TransitionRefused(MocapbenchError):
    """A transition (or an operator action) the table does not allow in the current state."""


@dataclass(frozen=True)
class Transition:
    source: SessionState
    target: SessionState
    reason: str
    at: datetime  # UTC
    stage: int | None


TransitionListener = Callable[[Transition], None]


class SessionStateMachine:
    """The current state, the journal of every transition, and listeners told of each one."""

    def __init__(self, initial: SessionState = SessionState.IDLE) -> None:
        self.state = initial
        self.journal: list[Transition] = []
        self._listeners: list[TransitionListener] = []

    def add_listener(self, listener: TransitionListener) -> None:
        self._listeners.append(listener)

    def can_go(self, target: SessionState) -> bool:
        return target in TRANSITIONS[self.state]

    def go(self, target: SessionState, reason: str, stage: int | None = None) -> Transition:
        """Move to ``target``; refused (nothing changes) when the table does not allow it."""
        if not self.can_go(target):
            allowed = ", ".join(sorted(t.value for t in TRANSITIONS[self.state])) or "none"
            raise TransitionRefused(
                f"{self.state.value} -> {target.value} is not allowed (from {self.state.value}: "
                f"{allowed})"
            )
        transition = Transition(self.state, target, reason, datetime.now(UTC), stage)
        self.state = target
        self.journal.append(transition)
        logger.info(
            "session: %s -> %s%s (%s)",
            transition.source.value,
            target.value,
            "" if stage is None else f" [stage {stage}]",
            reason,
        )
        for listener in list(self._listeners):
            try:
                listener(transition)
            except Exception:  # a broken display must not stop a belt from stopping
                logger.exception("session transition listener %r failed", listener)
        return transition
