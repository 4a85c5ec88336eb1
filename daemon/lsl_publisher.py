"""The frame bus publisher that also speaks Lab Streaming Layer (``--lsl``, ``bus.lsl``).

``mocapbench adapter`` and ``mocapbench serve`` publish every frame, skeleton and event
through one :class:`~mocapbench.adapters.mocap.zmq.FramePublisher`; this subclass sends each of them
on ZeroMQ as before and also to LSL: every source as a MoCap stream named after it (a new
outlet when its skeleton changes), every event as one marker (its JSON document) on the
stream ``mocapbench events``. LSL never holds up the bus: a failing push is logged once.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from typing import Any

from mocapbench.adapters.lsl.outlet import MarkerOutlet, MocapOutlet
from mocapbench.adapters.mocap.zmq import BusError, FramePublisher, encode_document, skeleton_id
from mocapbench.motion import Frame, Skeleton

logger = logging.getLogger(__name__)

EVENTS_STREAM = "mocapbench events"
#: where ``serve --lsl --publish off`` binds its (then unread) bus publisher
LSL_ONLY_ENDPOINT = "inproc://mocapbench-lsl-only"


class LslClock:
    """``time.monotonic_ns()`` readings as LSL times. The difference of the two clocks (zero on
    Linux, where both are CLOCK_MONOTONIC) is measured from the closest-bracketed of a few
    paired readings, so a preemption between two reads does not shift every stamp, and
    measured again every :attr:`refresh_s`."""

    def __init__(self, refresh_s: float = 10.0, tries: int = 5) -> None:
        self.refresh_s = refresh_s
        self.tries = tries
        self._offset_s = 0.0
        self._measured_ns: int | None = None

    def _measure(self) -> None:
        import pylsl

        best: tuple[int, float] | None = None
        for _ in range(self.tries):
            before = time.monotonic_ns()
            lsl = pylsl.local_clock()
            after = time.monotonic_ns()
            if best is None or after - before < best[0]:
                best = (after - before, lsl - (before + after) / 2e9)
        assert best is not None
        self._offset_s, self._measured_ns = best[1], time.monotonic_ns()

    def at(self, monotonic_ns: int | None = None) -> float:
        """The LSL time of ``monotonic_ns`` (now when None or 0: unknown)."""
        now = time.monotonic_ns()
        if self._measured_ns is None or now - self._measured_ns > self.refresh_s * 1e9:
            self._measure()
        return (monotonic_ns or now) / 1e9 + self._offset_s


class LslFramePublisher(FramePublisher):
    """A :class:`FramePublisher` whose frames, skeletons and events also go out on LSL."""

    def __init__(self, endpoint: str, **options: Any) -> None:
        self.markers = MarkerOutlet(EVENTS_STREAM)  # first: a missing liblsl binds no socket
        self.outlets: dict[str, MocapOutlet] = {}
        self.clock = LslClock()
        self._failed = False
        super().__init__(endpoint, **options)

    def send_skeleton(
        self,
        source: str,
        skeleton: Skeleton,
        *,
        rate_hz: float | None = None,
        info: Mapping[str, Any] | None = None,
    ) -> None:
        super().send_skeleton(source, skeleton, rate_hz=rate_hz, info=info)
        outlet = self.outlets.get(source)
        if outlet is not None and skeleton_id(outlet.skeleton) == skeleton_id(skeleton):
            return  # the same skeleton again
        if outlet is not None:
            outlet.close()
        model = str((info or {}).get("source_kind") or source)
        self._lsl(
            lambda: self.outlets.__setitem__(source, MocapOutlet(source, skeleton, rate_hz, model))
        )

    def send_frame(self, source: str, frame: Frame) -> None:
        super().send_frame(source, frame)
        outlet = self.outlets.get(source)
        if outlet is not None:
            self._lsl(lambda: outlet.push(frame, self.clock.at(frame.host_time_ns)))

    def send_event(self, event: dict[str, Any]) -> None:
        super().send_event(event)
        text = encode_document(event).decode()  # the bus's own JSON encoding (dates, numpy, enums)
        self._lsl(lambda: self.markers.push(text, self.clock.at()))

    def close(self) -> None:
        if self._closed:
            return
        for outlet in self.outlets.values():
            outlet.close()
        self.outlets.clear()
        self.markers.close()
        super().close()

    def _lsl(self, action: Any) -> None:
        try:
            action()
        except Exception as exc:  # liblsl raises RuntimeError and friends; the bus goes on
            if not self._failed:
                self._failed = True
                logger.error("LSL: %s (the frame bus and the session go on)", exc)


def bus_publisher(endpoint: str, hwm: int, lsl: bool) -> FramePublisher:
    """The publisher of ``adapter`` and ``serve``: with ``lsl``, one that also speaks LSL (on
    :data:`LSL_ONLY_ENDPOINT` when the bus itself is off)."""
    if not lsl:
        return FramePublisher(endpoint, hwm=hwm)
    try:
        return LslFramePublisher(endpoint or LSL_ONLY_ENDPOINT, hwm=hwm)
    except (ImportError, RuntimeError, OSError) as exc:  # pylsl without a loadable liblsl
        raise BusError(f"--lsl: Lab Streaming Layer is not available here ({exc})") from None
