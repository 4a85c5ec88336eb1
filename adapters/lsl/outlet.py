"""LSL outlets: one MoCap stream per mocap source, one marker stream for session events.

A MoCap stream (type ``MoCap``, ``double64`` so frame numbers and metres pass exactly) has the
channel layout and metadata of :mod:`.channels`, the source's nominal rate, and a source id
``mocapbench:<host>:<name>`` so LabRecorder finds it again after a restart.

**Time stamps.** Each sample is stamped with the source's own timestamp mapped to the LSL
clock (``pylsl.local_clock()``): ``lsl = source_time + offset``, where ``offset`` is the
smallest ``arrival - source_time`` of the last :data:`CLOCK_WINDOW_S` seconds (arrival: when
the frame reached this host, on the LSL clock). The least-delayed frame of the window is the
best estimate of the clocks' offset (network and driver delays only add), so the stamps keep
the source's own spacing (no receive jitter), follow a drift between the two clocks within a
window, and start again when the source clock jumps by more than :data:`CLOCK_JUMP_S`. A
source without a clock (non-finite ``source_time``) is stamped with the arrival time. Under
``--time-scale K`` (emulators) the source clock runs K times faster than the host's, and the
stamps are in effect arrival times.
"""

from __future__ import annotations

import collections
import logging
import math
import socket

from mocapbench.motion import Frame, Skeleton

from .channels import frame_sample, mocap_channels

logger = logging.getLogger(__name__)

MOCAP_TYPE = "MoCap"
MARKER_TYPE = "Markers"
CLOCK_WINDOW_S = 10.0
CLOCK_JUMP_S = 1.0


def source_id(name: str) -> str:
    """The LSL source id of a mocapbench stream: the same after a restart on this host."""
    return f"mocapbench:{socket.gethostname()}:{name}"


class SourceClock:
    """Source timestamps to LSL time (see the module docstring)."""

    def __init__(self, window_s: float = CLOCK_WINDOW_S, jump_s: float = CLOCK_JUMP_S) -> None:
        self.window_s = window_s
        self.jump_s = jump_s
        #: (arrival, offset) with increasing offsets: the front is the window's minimum
        self._candidates: collections.deque[tuple[float, float]] = collections.deque()
        self.resets = 0

    def lsl_time(self, source_time: float, arrival: float) -> float:
        if not math.isfinite(source_time):
            return arrival
        offset = arrival - source_time
        window = self._candidates
        if window and abs(offset - window[0][1]) > self.jump_s:
            window.clear()  # the source clock jumped (a restart): a new mapping
            self.resets += 1
        while window and window[-1][1] >= offset:
            window.pop()
        window.append((arrival, offset))
        while window[0][0] < arrival - self.window_s:
            window.popleft()
        return source_time + window[0][1]


class MocapOutlet:
    """One source's frames as an LSL MoCap stream."""

    def __init__(
        self, name: str, skeleton: Skeleton, rate_hz: float | None, model: str = ""
    ) -> None:
        import pylsl

        self.name = name
        self.skeleton = skeleton
        channels = mocap_channels(skeleton)
        rate = float(rate_hz) if rate_hz and rate_hz > 0 else pylsl.IRREGULAR_RATE
        info = pylsl.StreamInfo(
            name, MOCAP_TYPE, len(channels), rate, pylsl.cf_double64, source_id(name)
        )
        desc = info.desc()
        node = desc.append_child("channels")
        for channel in channels:
            element = node.append_child("channel")
            element.append_child_value("label", channel.label)
            if channel.object:
                element.append_child_value("object", channel.object)
            element.append_child_value("type", channel.type)
            element.append_child_value("unit", channel.unit)
        hierarchy = desc.append_child("skeleton")
        for j, (joint, parent) in enumerate(zip(skeleton.names, skeleton.parents, strict=True)):
            segment = hierarchy.append_child("segment")
            segment.append_child_value("name", joint)
            segment.append_child_value("parent", "" if parent < 0 else skeleton.names[parent])
            segment.append_child_value(
                "offset", " ".join(repr(float(v)) for v in skeleton.offsets[j])
            )
        acquisition = desc.append_child("acquisition")
        acquisition.append_child_value("manufacturer", "mocapbench")
        acquisition.append_child_value("model", model or name)
        desc.append_child("setup").append_child_value("up", "Z")
        self._outlet = pylsl.StreamOutlet(info)
        self.clock = SourceClock()
        self.frames = 0

    def push(self, frame: Frame, arrival: float) -> None:
        """``frame`` (of this outlet's skeleton), which reached the host at LSL time
        ``arrival``."""
        stamp = self.clock.lsl_time(frame.source_time, arrival)
        self._outlet.push_sample(frame_sample(frame).tolist(), stamp)
        self.frames += 1

    def have_consumers(self) -> bool:
        return bool(self._outlet.have_consumers())

    def close(self) -> None:
        del self._outlet


class MarkerOutlet:
    """Session events as an LSL marker stream: one string sample per event (its JSON)."""

    def __init__(self, name: str) -> None:
        import pylsl

        info = pylsl.StreamInfo(
            name, MARKER_TYPE, 1, pylsl.IRREGULAR_RATE, pylsl.cf_string, source_id(name)
        )
        info.desc().append_child("acquisition").append_child_value("manufacturer", "mocapbench")
        self._outlet = pylsl.StreamOutlet(info)
        self.markers = 0

    def push(self, text: str, stamp: float) -> None:
        self._outlet.push_sample([text], stamp)
        self.markers += 1

    def have_consumers(self) -> bool:
        return bool(self._outlet.have_consumers())

    def close(self) -> None:
        del self._outlet
