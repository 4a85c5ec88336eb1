"""Frames lost to host load are stream health, never "step detection failing" (issue 15).

The stall is real: the session's event loop is blocked (``time.sleep`` in a callback) again and
again while recording, as a host too loaded to run it would; the emulated server shares the
loop, falls behind and sends its backlog at once, and the client's receive buffer (made small,
as a busy host's fills) overflows in the kernel. Nothing here is mocked: the frames that go
missing are lost on a real loopback socket.
"""

from __future__ import annotations

import asyncio
import dataclasses
import socket
import time

from session_testing import SETTINGS, Session, confirm_when_ready, run, run_session

from mocapbench.protocol.engine import SessionEvent
from mocapbench.protocol.states import SessionState

STALL_S = 0.3  # wall seconds the loop is blocked ...
EVERY_S = 0.45  # ... this often: no 0.6 s stretch of session time (K=4) without a gap


def shrink_receive_buffer(session: Session) -> None:
    sock: socket.socket = session.engine.source._command.socket  # type: ignore[attr-defined]
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)


def stall_while_recording(session: Session, event: SessionEvent) -> None:
    confirm_when_ready(session, event)
    if event.kind != "transition" or event.data["target"] != SessionState.RECORDING.value:
        return
    shrink_receive_buffer(session)
    loop = asyncio.get_running_loop()

    def block() -> None:
        if session.engine.machine.state.is_terminal:
            return
        time.sleep(STALL_S)  # the host is busy elsewhere
        loop.call_later(EVERY_S - STALL_S, block)

    loop.call_soon(block)


def test_frames_lost_on_a_stalled_host_abort_as_host_overload_not_step_detection() -> None:
    """Before: drops were judged only in the checks, so this session ended done and was
    scored on whatever frames were left (or, where no step survived, aborted as "step
    detection failing")."""
    settings = dataclasses.replace(SETTINGS, max_step_gap_s=3.0, max_drop_fraction=0.05)
    session = run(
        run_session(
            settings=settings,
            script=stall_while_recording,
            timeout_s=60.0,
        )
    )
    outcome = session.outcome
    assert outcome is not None and outcome.state is SessionState.ABORTED
    assert outcome.reason.startswith("host overloaded: "), outcome.reason
    assert "% of frames dropped in " in outcome.reason
    assert "step detection" not in outcome.reason
    health = session.engine.source.health.snapshot()
    assert health.socket_overflows > 0 and health.dropped > 0


def test_a_backlog_delivered_during_the_checks_does_not_fail_the_rate_check() -> None:
    """Issue 15 item 2: the checks measured the rate on receive times, so frames held up by a
    busy host and delivered at once failed "frame rate 134.9 Hz is not within 5 %"."""

    def stall_in_checks(session: Session, event: SessionEvent) -> None:
        confirm_when_ready(session, event)
        if event.kind == "transition" and event.data["target"] == SessionState.CHECKING.value:
            # the host is busy as the checks begin: frames pile up, then arrive at once
            asyncio.get_running_loop().call_soon(time.sleep, 0.6)

    settings = dataclasses.replace(SETTINGS, rate_tolerance=0.05, check_duration_s=1.5)
    session = run(run_session(settings=settings, script=stall_in_checks, timeout_s=90.0))
    journal = session.engine.machine.journal
    checks = next(t for t in journal if t.source is SessionState.CHECKING)
    assert checks.target is SessionState.READY, checks.reason
