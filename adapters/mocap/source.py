"""The MocapSource contract every vendor client fulfils, what consumers read of a stream
(:class:`FrameStream`), its stream health, and the registry.

Modelled on python-can: a small abstract base with template methods (``frame_batches`` and
``frames`` over the delivery the base owns), and named backends found through the
``mocapbench.sources`` entry points.
"""

from __future__ import annotations

import abc
import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass
from importlib.metadata import entry_points
from types import TracebackType
from typing import Any, ClassVar, Protocol, Self, runtime_checkable

from mocapbench.motion import Frame, MocapbenchError, Skeleton

logger = logging.getLogger(__name__)

Address = tuple[str, int]
#: ``tap(payload, source address, local address, time.time_ns())`` for every data datagram
DatagramTap = Callable[[bytes, Address, Address, int], None]


class SourceError(MocapbenchError):
    """A stream that cannot be opened or that stopped delivering."""


class TakeControlError(SourceError):
    """The vendor's software refused (or did not answer) a take command."""


@runtime_checkable
class TakeControl(Protocol):
    """The vendor's own recording of a stage, named, started and stopped by mocapbench.

    ``start_take(name)`` names the vendor's next recording ``name`` and starts it;
    ``stop_take()`` stops (and where the protocol asks for it, saves) the running one. Both
    raise :class:`TakeControlError` when the vendor refuses or does not answer. ``commands``
    describes what is sent, for the operator ("NatNet SetRecordTakeName/StartRecording").
    """

    commands: str

    async def start_take(self, name: str) -> None: ...

    async def stop_take(self) -> None: ...


@dataclass(frozen=True)
class HealthSnapshot:
    """Stream health at one moment (what an operator and the protocol engine look at).

    Counters are totals since the source was opened. ``dropped``: frame numbers that never
    reached the client (gaps in the server's numbering within one segment, whatever lost
    them); ``socket_overflows``: of those, datagrams the kernel discarded because the socket
    buffer was full (where the platform tells); ``queue_overflows``: frames the client
    received but discarded because the consumer fell behind. Both overflows are losses on
    this host (:attr:`host_lost`). ``out_of_order``: frames that arrived after a later one
    (put back in place within the reorder window); ``late``: of those, the ones too late for
    that, discarded (not dropped: they arrived). ``segments``: numberings seen (a restarted
    server starts a new one). ``rate_hz``: frame numbers per second of the source's own clock
    over the last ``RATE_WINDOW_S`` of arrivals (receive times only where the source sends no
    clock), so a backlog delivered at once does not move it, nor do dropped frames.
    """

    frames: int
    dropped: int
    duplicates: int
    out_of_order: int
    malformed: int
    rate_hz: float
    latency_s: float | None
    late: int = 0
    queue_overflows: int = 0
    socket_overflows: int = 0
    segments: int = 0
    #: the newest frame's number, source time and receive time (``time.monotonic_ns()``)
    last_frame_number: int | None = None
    last_source_time: float | None = None
    last_host_ns: int | None = None
    #: "source": ``rate_hz`` is per second of the source's clock; "host": of receive times
    rate_clock: str = "source"

    @property
    def host_lost(self) -> int:
        return self.queue_overflows + self.socket_overflows

    def session_rate_hz(self, time_scale: float = 1.0) -> float:
        return session_rate_hz(self.rate_hz, self.rate_clock, time_scale)

    @property
    def drop_fraction(self) -> float:
        """Frames the consumer did not get, of those the source numbered."""
        expected = self.frames + self.dropped
        return (self.dropped + self.queue_overflows) / expected if expected else 0.0

    def age_s(self, now_ns: int | None = None) -> float | None:
        """Wall seconds since the newest frame arrived (None: none yet)."""
        if self.last_host_ns is None:
            return None
        now = time.monotonic_ns() if now_ns is None else now_ns
        return max(0.0, (now - self.last_host_ns) * 1e-9)

    def since(self, earlier: HealthSnapshot) -> HealthWindow:
        """What the stream delivered between ``earlier`` and this snapshot."""
        same_segment = self.segments == earlier.segments
        rate, clock = 0.0, "source"
        if same_segment and earlier.last_frame_number is not None:
            numbers = (self.last_frame_number or 0) - earlier.last_frame_number
            rate = _rate(numbers, earlier.last_source_time, self.last_source_time)
            if not rate and earlier.last_host_ns is not None and self.last_host_ns is not None:
                rate, clock = _rate(numbers, earlier.last_host_ns, self.last_host_ns) * 1e9, "host"
        return HealthWindow(
            frames=self.frames - earlier.frames,
            dropped=self.dropped - earlier.dropped,
            queue_overflows=self.queue_overflows - earlier.queue_overflows,
            socket_overflows=self.socket_overflows - earlier.socket_overflows,
            restarted=not same_segment,
            rate_hz=rate,
            rate_clock=clock,
        )

    def as_dict(self) -> dict[str, Any]:
        """The JSON the API, the journal and the pre-flight list show (one computation)."""
        return {
            "frames": self.frames,
            "dropped": self.dropped,
            "drop_fraction": self.drop_fraction,
            "duplicates": self.duplicates,
            "out_of_order": self.out_of_order,
            "late": self.late,
            "queue_overflows": self.queue_overflows,
            "socket_overflows": self.socket_overflows,
            "malformed": self.malformed,
            "segments": self.segments,
            "rate_hz": self.rate_hz,
            "rate_clock": self.rate_clock,
            "latency_s": self.latency_s,
            "silent_s": self.age_s(),
        }


@dataclass(frozen=True)
class HealthWindow:
    """What a stream delivered over an interval (see :meth:`HealthSnapshot.since`)."""

    frames: int
    dropped: int
    queue_overflows: int
    socket_overflows: int
    restarted: bool
    rate_hz: float
    rate_clock: str = "source"

    @property
    def expected(self) -> int:
        return self.frames + self.dropped

    def session_rate_hz(self, time_scale: float = 1.0) -> float:
        return session_rate_hz(self.rate_hz, self.rate_clock, time_scale)

    @property
    def drop_fraction(self) -> float:
        """Frames the consumer did not get, of those the source numbered."""
        missing = self.dropped + self.queue_overflows
        return min(1.0, missing / self.expected) if self.expected > 0 else 0.0

    @property
    def host_lost_fraction(self) -> float:
        """Frames lost on this host (socket buffer or queue full), of those numbered."""
        lost = self.queue_overflows + self.socket_overflows
        return min(1.0, lost / self.expected) if self.expected > 0 else 0.0

    def describe_loss(self, seconds: float) -> str:
        """ "host overloaded: 12 % of frames dropped in 2 s" (or "stream dropping ..." when
        the frames were lost before they reached this host)."""
        share = f"{self.drop_fraction:.0%} of frames dropped in {seconds:.2g} s"
        missing = self.dropped + self.queue_overflows
        on_host = min(missing, self.queue_overflows + self.socket_overflows)
        if missing and on_host >= missing / 2:
            return (
                f"host overloaded: {share} ({on_host} of {missing} lost on this host: "
                "its receive buffer or queue overflowed)"
            )
        return (
            f"stream dropping frames: {share} (lost before they reached this host, or skipped "
            "by the server for a client that reads too slowly)"
        )


def session_rate_hz(rate_hz: float, clock: str, time_scale: float) -> float:
    """A stream rate in frames per session second: one measured on the source's own clock
    already is; one from receive times runs ``time_scale`` times faster (an emulator at K)."""
    return rate_hz if clock == "source" else rate_hz / time_scale


def _rate(numbers: int, start: float | None, stop: float | None) -> float:
    if start is None or stop is None or numbers <= 0 or not stop > start:
        return 0.0
    return numbers / (stop - start)


RATE_WINDOW_S = 2.0
#: frames that may arrive before a missing earlier one, which is then still put in place
REORDER_WINDOW = 8
#: wall seconds frames are held back waiting for a missing earlier one
REORDER_HOLD_S = 0.02
#: a frame number this far below the newest starts a new segment (a restarted server) ...
RESTART_JUMP = 100
#: ... as does any number not above the newest after this long without frames (wall ns)
RESTART_SILENCE_NS = 500_000_000
_RECENT_NUMBERS = 256  # frame numbers remembered to tell a duplicate from a late frame


class StreamHealth:
    """Counts what a stream delivered, from source frame numbers, the source clock and
    receive times, and puts frames that arrive a little out of order back in place.

    Clients hand every decoded frame to :meth:`observe_frame` (True: deliver it) or, where
    datagrams can overtake each other (UDP), to :meth:`sequence`, which returns the frames to
    deliver, in frame-number order. A number far below the newest one, or one after
    :meth:`expect_restart` (a reconnect) that does not continue the old numbering, starts a
    new segment: a restarted server's numbering, never a flood of "late" frames.
    """

    def __init__(
        self,
        *,
        reorder_window: int = REORDER_WINDOW,
        reorder_hold_s: float = REORDER_HOLD_S,
        restart_jump: int = RESTART_JUMP,
    ) -> None:
        self.frames = 0
        self.dropped = 0
        self.duplicates = 0
        self.out_of_order = 0
        self.late = 0
        self.malformed = 0
        self.segments = 0
        self.queue_overflows = 0
        #: the receiving socket's own count of datagrams it discarded (Linux: the kernel's)
        self.socket_overflow_probe: Callable[[], int] | None = None
        self.reorder_window = reorder_window
        self.reorder_hold_ns = round(reorder_hold_s * 1e9)
        self.restart_jump = restart_jump
        self._last_frame: int | None = None
        self._last_host_ns = 0
        self._restart_expected = False
        self._recent: deque[int] = deque(maxlen=_RECENT_NUMBERS)
        self._recent_set: set[int] = set()
        self._missing: set[int] = set()  # recent numbers counted as dropped
        self._held: dict[int, Frame] = {}
        self._held_since_ns: int | None = None
        self._clock: deque[tuple[int, float | None, int]] = deque()  # number, source s, host ns
        self._latency_s: float | None = None

    # -- segments -----------------------------------------------------------------------------

    def expect_restart(self) -> None:
        """The connection was made again: a number that does not continue the old numbering
        starts a new segment instead of counting as late, duplicate or a gap."""
        self._restart_expected = True

    def _restarts_at(self, frame_number: int, host_time_ns: int) -> bool:
        last = self._last_frame
        if last is None:
            return False
        if self._restart_expected and not last < frame_number <= last + self.restart_jump:
            return True
        if frame_number <= last and host_time_ns - self._last_host_ns > RESTART_SILENCE_NS:
            return True  # no duplicate or reordered datagram comes this long after
        return frame_number < last - self.restart_jump

    def _start_segment(self, frame_number: int) -> None:
        previous = self._last_frame
        self.segments += 1
        self._last_frame = None
        self._recent.clear()
        self._recent_set.clear()
        self._missing.clear()
        self._clock.clear()
        if previous is not None:
            logger.info(
                "stream segment %d: frame numbers restarted at %d (were at %d)",
                self.segments,
                frame_number,
                previous,
            )

    # -- frames -------------------------------------------------------------------------------

    def observe_frame(
        self,
        frame_number: int,
        host_time_ns: int,
        latency_s: float | None = None,
        source_time: float | None = None,
    ) -> bool:
        """Count one frame in arrival order; False for a duplicate or a frame older than the
        newest (too late to deliver in order: counted as late, not as dropped)."""
        last = self._last_frame
        if last is None or self._restarts_at(frame_number, host_time_ns):
            self._start_segment(frame_number)
        elif frame_number in self._recent_set:
            self.duplicates += 1
            return False
        elif frame_number < last:
            self.out_of_order += 1
            self.late += 1
            if frame_number in self._missing:
                self._missing.discard(frame_number)
                self.dropped -= 1  # it did arrive: the stream did not lose it
            self._remember(frame_number)
            return False
        elif frame_number > last + 1:
            self.dropped += frame_number - last - 1
            self._missing.update(range(max(last + 1, frame_number - _RECENT_NUMBERS), frame_number))
        self._restart_expected = False
        self._accept(frame_number, host_time_ns, latency_s, source_time)
        return True

    def _remember(self, frame_number: int) -> None:
        if len(self._recent) == self._recent.maxlen:
            oldest = self._recent[0]
            self._recent_set.discard(oldest)
            if self._missing:
                self._missing = {n for n in self._missing if n > oldest}
        self._recent.append(frame_number)
        self._recent_set.add(frame_number)

    def _accept(
        self, frame_number: int, host_ns: int, latency_s: float | None, source_time: float | None
    ) -> None:
        self._last_frame = frame_number
        self._last_host_ns = host_ns
        self._remember(frame_number)
        self.frames += 1
        clock = self._clock
        clock.append((frame_number, source_time, host_ns))
        while len(clock) > 2 and host_ns - clock[0][2] > RATE_WINDOW_S * 1e9:
            clock.popleft()
        if latency_s is not None:
            # exponential average: robust to one late datagram, follows a real change
            prev = self._latency_s
            self._latency_s = latency_s if prev is None else prev + 0.05 * (latency_s - prev)

    def sequence(self, frame: Frame, latency_s: float | None = None) -> list[Frame]:
        """The frames to deliver now, in frame-number order: ``frame`` and any held ones.

        A frame after a gap is held until the missing frames arrive, ``reorder_window``
        frames are held, or ``reorder_hold_s`` passed (the owner then calls
        :meth:`release_held`); what is still missing then counts as dropped."""
        number = frame.frame_number
        last = self._last_frame
        restarts = self._restarts_at(number, frame.host_time_ns)
        if last is not None and number > last + 1 and not restarts:
            if number in self._held:
                self.duplicates += 1
                return []
            if self._held and number < max(self._held):
                self.out_of_order += 1  # it came after a later one
            self._held[number] = frame
            if self._held_since_ns is None:
                self._held_since_ns = frame.host_time_ns
            return self.release_held() if len(self._held) > self.reorder_window else []
        ready = self.release_held() if self._held and restarts else []
        if self.observe_frame(number, frame.host_time_ns, latency_s, frame.source_time):
            if self._held and number < max(self._held):
                self.out_of_order += 1  # it came after a later one and fills the gap
            ready.append(frame)
        return ready + self._release_consecutive()

    def _release_consecutive(self) -> list[Frame]:
        ready: list[Frame] = []
        while self._last_frame is not None and self._last_frame + 1 in self._held:
            frame = self._held.pop(self._last_frame + 1)
            self._accept(frame.frame_number, frame.host_time_ns, None, frame.source_time)
            ready.append(frame)
        if ready:  # what is still held waits from its own arrival
            held = self._held.values()
            self._held_since_ns = min((f.host_time_ns for f in held), default=None)
        return ready

    @property
    def holding(self) -> bool:
        """Frames are held back waiting for a missing earlier one."""
        return bool(self._held)

    @property
    def held_since_ns(self) -> int | None:
        """Receive time of the oldest frame held back (None: none is)."""
        return self._held_since_ns

    def hold_expired(self, now_ns: int) -> bool:
        since = self._held_since_ns
        return since is not None and now_ns - since >= self.reorder_hold_ns

    def release_held(self) -> list[Frame]:
        """Stop waiting: the held frames in order (what is still missing counts as dropped)."""
        ready: list[Frame] = []
        for number in sorted(self._held):
            frame = self._held.pop(number)
            if self.observe_frame(number, frame.host_time_ns, None, frame.source_time):
                ready.append(frame)
        self._held_since_ns = None
        return ready

    def observe_malformed(self) -> None:
        self.malformed += 1

    def observe_queue_overflow(self, frames: int = 1) -> None:
        """Frames this host received but could not hand on (the consumer's queue was full)."""
        self.queue_overflows += frames

    # -- judgement ----------------------------------------------------------------------------

    @property
    def rate_hz(self) -> float:
        """Frame numbers per source second over the recent window (per receive second where
        the source sends no clock); 0.0 while unknown."""
        return self._rate()[0]

    def _rate(self) -> tuple[float, str]:
        clock = self._clock
        if len(clock) < 2:
            return 0.0, "source"
        (n0, s0, h0), (n1, s1, h1) = clock[0], clock[-1]
        rate = _rate(n1 - n0, s0, s1)
        return (rate, "source") if rate else (_rate(n1 - n0, h0, h1) * 1e9, "host")

    def snapshot(self) -> HealthSnapshot:
        socket_overflows = 0
        probe = self.socket_overflow_probe
        if probe is not None:
            with contextlib.suppress(OSError):  # a diagnostic: the stream goes on without it
                socket_overflows = probe()
        number, source_s, host_ns = self._clock[-1] if self._clock else (None, None, None)
        rate, rate_clock = self._rate()
        return HealthSnapshot(
            frames=self.frames,
            dropped=self.dropped,
            duplicates=self.duplicates,
            out_of_order=self.out_of_order,
            malformed=self.malformed,
            rate_hz=rate,
            latency_s=self._latency_s,
            late=self.late,
            queue_overflows=self.queue_overflows,
            socket_overflows=socket_overflows,
            segments=self.segments,
            last_frame_number=number,
            last_source_time=source_s,
            last_host_ns=host_ns,
            rate_clock=rate_clock,
        )


Batch = list[Frame]


class FrameQueue:
    """The hand-off from a receiving protocol to the consumer, in batches.

    Frames go in frame-number order through ``health`` (:meth:`StreamHealth.sequence`) into
    the batch being gathered; the batch goes to the consumer once the event loop has run what
    woke it (one datagram or a socket drained, one TCP read), so a consumer wakes once per
    batch, not once per frame. The queue is bounded in frames: when the consumer is slow the
    oldest frames are discarded and counted in ``health.queue_overflows``. Call from the event
    loop's thread.
    """

    def __init__(self, health: StreamHealth, maxsize: int) -> None:
        if maxsize < 1:
            raise ValueError(f"a frame queue holds at least one frame, not {maxsize}")
        self.health = health
        self.maxsize = maxsize
        self._batches: deque[Batch] = deque()
        self._waiting = 0  # frames in _batches and _gathering
        self._gathering: Batch = []
        self._flush_handle: asyncio.Handle | None = None
        self._ended = False
        self._waiter: asyncio.Future[None] | None = None
        self._release_timer: asyncio.TimerHandle | None = None

    @property
    def overflows(self) -> int:
        return self.health.queue_overflows

    def put(self, frame: Frame, latency_s: float | None = None) -> None:
        """A frame from a stream whose datagrams may overtake each other (UDP)."""
        health = self.health
        for ready in health.sequence(frame, latency_s):
            self._put(ready)
        if health.holding and self._release_timer is None:
            hold_s = health.reorder_hold_ns * 1e-9
            self._release_timer = asyncio.get_running_loop().call_later(hold_s, self._release)

    def put_in_order(self, frame: Frame) -> None:
        """A frame ``health`` already accepted (streams that cannot reorder: TCP)."""
        self._put(frame)

    def put_batch_in_order(self, batch: Sequence[Frame]) -> None:
        """Frames already accepted and in order (a batch handed on from another source)."""
        for frame in batch:
            self._put(frame)

    def end(self) -> None:
        """The stream ended: held and gathered frames go on, then the end."""
        if self._release_timer is not None:
            self._release_timer.cancel()
            self._release_timer = None
        for ready in self.health.release_held():
            self._put(ready)
        self._flush()
        self._ended = True
        self._wake()

    async def get_batch(self) -> Batch | None:
        """The next batch (at least one frame), or None once the stream ended and all was
        taken."""
        while not self._batches:
            if self._ended:
                return None
            self._waiter = asyncio.get_running_loop().create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        batch = self._batches.popleft()
        self._waiting -= len(batch)
        return batch

    def empty(self) -> bool:
        return self._waiting == 0

    def qsize(self) -> int:
        """Frames waiting for the consumer."""
        return self._waiting

    def _release(self) -> None:
        """The hold ran out: the missing frames count as dropped, the held ones go on (a hold
        that began after the timer was set waits its own time)."""
        self._release_timer = None
        health = self.health
        if not health.holding:
            return
        now = time.monotonic_ns()
        if not health.hold_expired(now):
            wait_ns = health.reorder_hold_ns - (now - (health.held_since_ns or now))
            self._release_timer = asyncio.get_running_loop().call_later(
                wait_ns * 1e-9, self._release
            )
            return
        for ready in health.release_held():
            self._put(ready)

    def _put(self, frame: Frame) -> None:
        if self._ended:
            return
        if self._waiting >= self.maxsize:  # the consumer is too slow: keep the newest frames
            self._discard_oldest()
        self._gathering.append(frame)
        self._waiting += 1
        if self._flush_handle is None:
            try:
                self._flush_handle = asyncio.get_running_loop().call_soon(self._flush)
            except RuntimeError:  # fed outside an event loop (a decoder driven by hand)
                self._flush()

    def _discard_oldest(self) -> None:
        oldest = self._batches[0] if self._batches else self._gathering
        del oldest[0]
        if not oldest and oldest is not self._gathering:
            self._batches.popleft()
        self._waiting -= 1
        self.health.observe_queue_overflow()

    def _flush(self) -> None:
        if self._flush_handle is not None:
            self._flush_handle.cancel()
            self._flush_handle = None
        if self._gathering:
            self._batches.append(self._gathering)
            self._gathering = []
            self._wake()

    def _wake(self) -> None:
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)


class FrameStream(Protocol):
    """What a consumer reads of a live stream: the session engine, the recorder, the hub.

    Every :class:`MocapSource` is one; so is a view that reads another stream (the daemon's
    hub hands each session one) without being a vendor client. Only ``datagram_tap`` and
    ``on_note`` are the consumer's to set.
    """

    datagram_tap: DatagramTap | None
    on_note: Callable[[str], None] | None

    @property
    def name(self) -> str: ...

    @property
    def skeleton(self) -> Skeleton | None: ...

    @property
    def health(self) -> StreamHealth: ...

    @property
    def rate_hz(self) -> float | None: ...

    @property
    def take_control(self) -> TakeControl | None: ...

    @property
    def no_take_control(self) -> str: ...

    async def __aenter__(self) -> Self: ...

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...

    def frame_batches(self) -> AsyncIterator[Batch]: ...

    def frames(self) -> AsyncIterator[Frame]: ...


class StreamTemplate(abc.ABC):
    """The consuming side every :class:`FrameStream` implementation shares: ``async with``
    over ``_connect``/``_close``, and ``frame_batches``/``frames`` over ``_next_batch``."""

    async def __aenter__(self) -> Self:
        await self._connect()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self._close()

    async def frame_batches(self) -> AsyncIterator[Batch]:
        """Frames in frame-number order, in batches of what arrived together (never empty);
        duplicates and frames too late to put in place dropped and counted."""
        while (batch := await self._next_batch()) is not None:
            yield batch

    async def frames(self) -> AsyncIterator[Frame]:
        """The frames of :meth:`frame_batches`, one by one."""
        async for batch in self.frame_batches():
            for frame in batch:
                yield frame

    @abc.abstractmethod
    async def _next_batch(self) -> Batch | None:
        """The next batch, or None when the stream ended for good."""

    @abc.abstractmethod
    async def _connect(self) -> None: ...

    @abc.abstractmethod
    async def _close(self) -> None: ...


class MocapSource(StreamTemplate):
    """A live skeleton stream: ``async with source: async for batch in source.frame_batches()``
    (or ``async for frame in source.frames()``, the same stream frame by frame).

    The base owns the delivery: a vendor client implements ``_connect`` and ``_close``, sets
    ``self.skeleton`` once the vendor's description is known, decodes what it receives and
    hands each Frame to :meth:`deliver` (datagrams that may overtake each other) or
    :meth:`deliver_in_order` (a TCP stream), counts what its codec refuses with
    :meth:`count_malformed` and calls :meth:`end_stream` when the stream ends. The base
    sequences and counts frames in ``self.health``, batches them per wake-up of the event loop
    and keeps the newest ``queue_size`` frames when the consumer is slow. A source that is
    asked for each frame (a pull protocol) overrides :meth:`_next_batch` instead.

    ``rate_hz`` is the nominal frame rate (from the server's description or the client's
    option; None while unknown). ``datagram_tap``, when set on a UDP-receiving source, is
    called as ``tap(payload, source address, local address, time.time_ns())`` with every data
    datagram received, before it is decoded (malformed ones too): the raw recorder's hook.
    An exception in the tap is logged and counted in ``tap_errors``; the stream goes on.
    """

    name: ClassVar[str] = "abstract"
    #: how log lines name the vendor
    label: ClassVar[str] = "mocap source"
    rate_hz: float | None = None
    datagram_tap: DatagramTap | None = None
    #: told what the client learnt on its own that an operator should know (it reconnected,
    #: the server answers another protocol version); a session journals it
    on_note: Callable[[str], None] | None = None
    #: why a source without take control has none (shown to the operator)
    no_take_control: ClassVar[str] = "this source offers no control of the vendor's recording"

    def __init__(self, *, queue_size: int = 4096, health: StreamHealth | None = None) -> None:
        self.skeleton: Skeleton | None = None
        self.health = health if health is not None else StreamHealth()
        self.tap_errors = 0
        self._delivery = FrameQueue(self.health, queue_size)
        self._warned_malformed = False

    @property
    def take_control(self) -> TakeControl | None:
        """Control of the vendor's own recording, where the protocol offers it (else None,
        and :attr:`no_take_control` says why)."""
        return None

    @property
    def queue_overflows(self) -> int:
        """Frames discarded because the consumer fell behind (also in ``health``)."""
        return self.health.queue_overflows

    def tap_datagram(self, data: bytes, source: tuple[Any, ...], local: tuple[Any, ...]) -> None:
        """Hand one received data datagram to :attr:`datagram_tap` (if set), never raising."""
        tap = self.datagram_tap
        if tap is None:
            return
        try:
            tap(data, source[:2], local[:2], time.time_ns())
        except Exception:
            self.tap_errors += 1
            if self.tap_errors == 1:
                logger.exception("%s: datagram tap failed; counting further failures", self.name)

    # -- delivery (for the vendor clients) ----------------------------------------------------

    def deliver(self, frame: Frame, latency_s: float | None = None) -> None:
        """Hand ``frame`` on in frame-number order (datagrams that overtook each other are put
        back in place); duplicates and frames too late for that are counted and dropped."""
        self._delivery.put(frame, latency_s)

    def deliver_in_order(self, frame: Frame, latency_s: float | None = None) -> bool:
        """Hand on ``frame`` of a stream that cannot reorder (TCP): counted in ``health``,
        dropped there (False) when it repeats or goes back."""
        if not self.health.observe_frame(
            frame.frame_number, frame.host_time_ns, latency_s, frame.source_time
        ):
            return False
        self._delivery.put_in_order(frame)
        return True

    def note(self, text: str) -> None:
        """Log ``text`` and tell :attr:`on_note` (never raising)."""
        logger.warning("%s", text)
        hook = self.on_note
        if hook is None:
            return
        try:
            hook(text)
        except Exception:
            logger.exception("%s: note listener failed", self.name)

    def count_malformed(self, exc: Exception) -> None:
        """What the codec refused: counted, and logged once (a bad sender would flood)."""
        self.health.observe_malformed()
        if not self._warned_malformed:
            self._warned_malformed = True
            logger.warning("%s: malformed data skipped (%s); counting the rest", self.label, exc)

    def end_stream(self) -> None:
        """The stream ended for good: what was received is still delivered, then the end."""
        self._delivery.end()

    # -- consuming ----------------------------------------------------------------------------

    async def _next_batch(self) -> Batch | None:
        return await self._delivery.get_batch()


SOURCE_ENTRY_POINTS = "mocapbench.sources"
_registry: dict[str, Callable[..., MocapSource]] = {}


def register_source(name: str, factory: Callable[..., MocapSource]) -> None:
    _registry[name] = factory


def source_names() -> list[str]:
    names = set(_registry)
    names.update(ep.name for ep in entry_points(group=SOURCE_ENTRY_POINTS))
    return sorted(names)


def source_factory(name: str) -> Callable[..., MocapSource]:
    """The factory (usually the class) registered as ``name``; SourceError when unknown."""
    if name not in _registry:
        for ep in entry_points(group=SOURCE_ENTRY_POINTS, name=name):
            register_source(name, ep.load())
    try:
        return _registry[name]
    except KeyError:
        known = ", ".join(source_names()) or "none"
        raise SourceError(f"unknown mocap source {name!r}; known sources: {known}") from None


def open_source(name: str, **options: Any) -> MocapSource:
    """A source by registry name (``natnet``, ``dtrack``, ...), configured with ``options``.

    ``name`` may also be a URL whose scheme names a source with a ``from_url`` constructor,
    e.g. ``zmq://HOST:PORT/SOURCE`` (a source published on the ZeroMQ frame bus).
    """
    scheme, sep, _ = name.partition("://")
    if sep:
        factory = source_factory(scheme)
        from_url = getattr(factory, "from_url", None)
        if from_url is None:
            raise SourceError(f"{name!r}: the {scheme!r} source cannot be given as a URL")
        source: MocapSource = from_url(name, **options)
        return source
    return source_factory(name)(**options)
