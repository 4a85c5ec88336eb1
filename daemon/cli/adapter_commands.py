"""``mocapbench adapter SOURCE --publish tcp://...``: one mocap source on this machine,
published on the ZeroMQ frame bus for a daemon elsewhere (``zmq://HOST:PORT/NAME``)."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import inspect
import logging
import signal
import socket
import time
import tomllib
import types
import typing
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from mocapbench.daemon.cli import app, current_settings, err_console, state
from mocapbench.daemon.settings import load_settings
from mocapbench.motion import MocapbenchError

if TYPE_CHECKING:
    from collections.abc import Callable

    from mocapbench.adapters.mocap.source import MocapSource
    from mocapbench.adapters.mocap.zmq import FramePublisher
    from mocapbench.motion import Skeleton

logger = logging.getLogger(__name__)


@app.command("adapter")
def adapter(
    source: Annotated[str, typer.Argument(help="Registered mocap source (dtrack, natnet, ...).")],
    option: Annotated[
        list[str] | None,
        typer.Option("--option", "-o", metavar="KEY=VALUE", help="A source option; repeatable."),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option("--config", help="Lab profile (TOML): \\[sources.SOURCE], \\[bus]."),
    ] = None,
    publish: Annotated[
        str | None,
        typer.Option("--publish", help="ZeroMQ endpoint to bind (default: bus.publish)."),
    ] = None,
    name: Annotated[
        str | None, typer.Option("--name", help="Name on the bus (default: SOURCE).")
    ] = None,
    hwm: Annotated[
        int | None, typer.Option("--hwm", min=1, help="Send high-water mark (messages).")
    ] = None,
    status_every: Annotated[
        float | None, typer.Option("--status-every", help="Seconds between status messages.")
    ] = None,
    lsl: Annotated[
        bool,
        typer.Option("--lsl", help="Also publish the source and its events as LSL streams."),
    ] = False,
) -> None:
    """Run one mocap source here and publish its frames and stream health until Ctrl-C."""
    from mocapbench.adapters.mocap.source import SourceError, open_source, source_factory
    from mocapbench.adapters.mocap.zmq import check_source_name
    from mocapbench.daemon.lsl_publisher import bus_publisher

    if config is not None:
        state.settings = load_settings(config)
    settings = current_settings()
    bus_name = check_source_name(name or source)
    options = dict(settings.sources.get(source, {}))
    options.update(parse_options(source_factory(source), option or []))
    interval = status_every if status_every is not None else settings.bus.status_every_s
    if interval <= 0:
        raise MocapbenchError("--status-every must be positive")
    publisher = bus_publisher(
        publish or settings.bus.publish, hwm or settings.bus.hwm, lsl or settings.bus.lsl
    )
    try:
        try:
            mocap = open_source(source, **options)
        except TypeError as exc:  # a factory refusing an option the signature check let by
            raise SourceError(f"source {source!r}: {exc}") from None

        def announce() -> None:
            err_console.print(
                f"publishing {source} as {bus_name!r} on {publisher.endpoint} "
                f"(frames.{bus_name}); Ctrl-C to stop",
                highlight=False,
            )

        runner = AdapterRunner(
            mocap, publisher, bus_name, source_kind=source, status_every_s=interval
        )
        runner.on_streaming = announce
        try:
            asyncio.run(runner.run_until_signal())
        except KeyboardInterrupt:
            pass
        except OSError as exc:
            raise SourceError(f"source {source!r} cannot start: {exc}") from None
        err_console.print(f"stopped after {runner.frames} frames ({runner.reason})")
    finally:
        publisher.close()


class AdapterRunner:
    """Publishes every frame of ``source`` under ``name`` and its health every few seconds."""

    def __init__(
        self,
        source: MocapSource,
        publisher: FramePublisher,
        name: str,
        *,
        source_kind: str,
        status_every_s: float = 1.0,
    ) -> None:
        self.source = source
        self.publisher = publisher
        self.name = name
        self.source_kind = source_kind
        self.status_every_s = status_every_s
        self.frames = 0
        self.reason = "not started"
        self._started = time.monotonic()
        self._state = "connecting"
        self.on_streaming: Callable[[], None] | None = None  # called once connected

    async def run_until_signal(self) -> None:
        task = asyncio.current_task()
        assert task is not None
        loop = asyncio.get_running_loop()
        with contextlib.suppress(NotImplementedError):  # SIGTERM ends cleanly too
            loop.add_signal_handler(signal.SIGTERM, task.cancel)
        with contextlib.suppress(asyncio.CancelledError):  # SIGTERM; run() published the end
            await self.run()

    async def run(self) -> None:
        status_task: asyncio.Task[None] | None = None
        try:
            async with self.source as mocap:
                self._state = "streaming"
                if self.on_streaming is not None:
                    self.on_streaming()
                self.reason = "the source ended"
                published = None
                if mocap.skeleton is not None:  # known at connect: a subscriber can start now
                    published = await self._publish_skeleton(mocap)
                status_task = asyncio.create_task(self._status_loop())
                async for frame in mocap.frames():
                    if mocap.skeleton is not published:  # first known, or changed
                        published = await self._publish_skeleton(mocap)
                    await self.publisher.publish_frame(self.name, frame)
                    self.frames += 1
        except asyncio.CancelledError:
            self.reason = "the adapter was stopped"
            raise
        except Exception as exc:
            self.reason = f"the source failed: {exc}"
            raise
        finally:
            if status_task is not None:
                status_task.cancel()
            self._state = "ended"
            if self.frames or status_task is not None:
                await self.publisher.publish_status(self.name, self.status())
                await self.publisher.publish_event(
                    {"kind": "source_ended", "source": self.name, "reason": self.reason}
                )

    async def _publish_skeleton(self, mocap: MocapSource) -> Skeleton:
        if mocap.skeleton is None:
            raise MocapbenchError(f"the {self.source_kind} source gave no skeleton description")
        await self.publisher.publish_skeleton(
            self.name,
            mocap.skeleton,
            rate_hz=getattr(mocap, "rate_hz", None),
            info={"source_kind": self.source_kind, "host": socket.gethostname()},
        )
        return mocap.skeleton

    def status(self) -> dict[str, Any]:
        snapshot = self.source.health.snapshot()
        health = dataclasses.asdict(snapshot) | {"drop_fraction": snapshot.drop_fraction}
        return {
            "state": self._state,
            "source_kind": self.source_kind,
            "host": socket.gethostname(),
            "frames_published": self.frames,
            "uptime_s": time.monotonic() - self._started,
            "rate_hz": getattr(self.source, "rate_hz", None),
            "health": health,
        }

    async def _status_loop(self) -> None:
        while True:
            await self.publisher.publish_status(self.name, self.status())
            await asyncio.sleep(self.status_every_s)


def parse_options(factory: Callable[..., Any], pairs: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` strings as keyword arguments of ``factory``, typed by its annotations
    (a ``str`` parameter keeps the text; others read it as a TOML value: 3, 2.5, true)."""
    try:
        signature = inspect.signature(factory)
        target = factory.__init__ if isinstance(factory, type) else factory  # type: ignore[misc]
        hints = typing.get_type_hints(target)
    except (TypeError, ValueError, NameError):
        signature, hints = None, {}
    params = {} if signature is None else dict(signature.parameters)
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    accepted = sorted(
        n for n, p in params.items() if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)
    )
    options: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key:
            raise MocapbenchError(f"--option {pair!r}: expected KEY=VALUE")
        if signature is not None and key not in params and not takes_any:
            raise MocapbenchError(
                f"--option {key}: not an option of this source; it takes {', '.join(accepted)}"
            )
        options[key] = _typed(text, hints.get(key))
    return options


def _typed(text: str, hint: Any) -> Any:
    kinds = set(typing.get_args(hint)) if _is_union(hint) else {hint}
    if str in kinds:
        return text
    if Path in kinds:
        return Path(text)
    try:
        value = tomllib.loads(f"value = {text}")["value"]
    except tomllib.TOMLDecodeError:
        if hint is None:  # unannotated: the text as it is
            return text
        raise MocapbenchError(f"--option value {text!r}: expected {_hint_text(hint)}") from None
    if isinstance(value, int) and not isinstance(value, bool) and float in kinds:
        return float(value)
    classes = tuple(k for k in kinds if isinstance(k, type))
    if hint is not None and classes and not isinstance(value, classes):
        raise MocapbenchError(f"--option value {text!r}: expected {_hint_text(hint)}")
    return value


def _hint_text(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint)


def _is_union(hint: Any) -> bool:
    return typing.get_origin(hint) in (typing.Union, types.UnionType)
