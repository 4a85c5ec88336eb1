"""The MocapSource contract every vendor client fulfils, its stream health, and the registry.

Modelled on python-can: a small abstract base with template methods (``frames`` over
``_next_frame``), and named backends found through the ``mocapbench.sources`` entry points.
"""

from __future__ import annotations

import abc
import logging
import time
from collections.abc import AsyncIterator, Callable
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
    """Stream health at one moment (what an operator and the protocol engine look at)."""

    frames: int
    dropped: int
    duplicates: int
    out_of_order: int
    malformed: int
    rate_hz: float
    latency_s: float | None

    @property
    def drop_fraction(self) -> float:
        expected = self.frames + self.dropped
        return self.dropped / expected if expected else 0.0


class StreamHealth:
    """Counts what a stream delivered, from source frame numbers and host receive times."""

    def __init__(self, rate_window: int = 240) -> None:
        self.frames = 0
        self.dropped = 0
        self.duplicates = 0
        self.out_of_order = 0
        self.malformed = 0
        self._last_frame: int | None = None
        self._rate_window = rate_window
        self._recent_host_ns: list[int] = []
        self._latency_s: float | None = None

    def observe_frame(
        self, frame_number: int, host_time_ns: int, latency_s: float | None = None
    ) -> bool:
        """Record one frame; returns False for a duplicate or out-of-order frame (drop it)."""
        last = self._last_frame
        if last is not None and frame_number == last:
            self.duplicates += 1
            return False
        if last is not None and frame_number < last:
            self.out_of_order += 1
            return False
        if last is not None and frame_number > last + 1:
            self.dropped += frame_number - last - 1
        self._last_frame = frame_number
        self.frames += 1
        self._recent_host_ns.append(host_time_ns)
        if len(self._recent_host_ns) > self._rate_window:
            del self._recent_host_ns[0]
        if latency_s is not None:
            # exponential average: robust to one late datagram, follows a real change
            prev = self._latency_s
            self._latency_s = latency_s if prev is None else prev + 0.05 * (latency_s - prev)
        return True

    def observe_malformed(self) -> None:
        self.malformed += 1

    @property
    def rate_hz(self) -> float:
        stamps = self._recent_host_ns
        if len(stamps) < 2 or stamps[-1] <= stamps[0]:
            return 0.0
        return (len(stamps) - 1) / ((stamps[-1] - stamps[0]) * 1e-9)

    def snapshot(self) -> HealthSnapshot:
        return HealthSnapshot(
            frames=self.frames,
            dropped=self.dropped,
            duplicates=self.duplicates,
            out_of_order=self.out_of_order,
            malformed=self.malformed,
            rate_hz=self.rate_hz,
            latency_s=self._latency_s,
        )


class MocapSource(abc.ABC):
    """A live skeleton stream: ``async with source: async for frame in source.frames(): ...``.

    Subclasses implement ``_connect``, ``_close`` and ``_next_frame``; they set
    ``self.skeleton`` once the vendor's description is known and feed ``self.health``.

    ``rate_hz`` is the nominal frame rate (from the server's description or the client's
    option; None while unknown). ``datagram_tap``, when set on a UDP-receiving source, is
    called as ``tap(payload, source address, local address, time.time_ns())`` with every data
    datagram received, before it is decoded (malformed ones too): the raw recorder's hook.
    An exception in the tap is logged and counted in ``tap_errors``; the stream goes on.
    """

    name: ClassVar[str] = "abstract"
    rate_hz: float | None = None
    datagram_tap: DatagramTap | None = None
    #: why a source without take control has none (shown to the operator)
    no_take_control: ClassVar[str] = "this source offers no control of the vendor's recording"

    def __init__(self) -> None:
        self.skeleton: Skeleton | None = None
        self.health = StreamHealth()
        self.tap_errors = 0

    @property
    def take_control(self) -> TakeControl | None:
        """Control of the vendor's own recording, where the protocol offers it (else None,
        and :attr:`no_take_control` says why)."""
        return None

    def tap_datagram(self, data: bytes, source: tuple[Any, ...], local: tuple[Any, ...]) -> None:
        """Hand one received data datagram to :attr:`datagram_tap` (if set), never raising."""
        tap = self.datagram_tap
        if tap is None:
            return
        try:
            tap(
                data,
                (str(source[0]), int(source[1])),
                (str(local[0]), int(local[1])),
                time.time_ns(),
            )
        except Exception:
            self.tap_errors += 1
            if self.tap_errors == 1:
                logger.exception("%s: datagram tap failed; counting further failures", self.name)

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

    async def frames(self) -> AsyncIterator[Frame]:
        """Frames in arrival order, duplicates and out-of-order frames dropped and counted."""
        while True:
            frame = await self._next_frame()
            if frame is None:
                return
            yield frame

    @abc.abstractmethod
    async def _connect(self) -> None: ...

    @abc.abstractmethod
    async def _close(self) -> None: ...

    @abc.abstractmethod
    async def _next_frame(self) -> Frame | None:
        """The next frame, or None when the stream ended for good."""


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
