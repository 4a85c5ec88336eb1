"""The ``vicon-sdk`` source: Vicon DataStream through Vicon's own ``vicon_dssdk`` package.

An optional backend for labs that prefer Vicon's client. ``vicon_dssdk`` is not on PyPI: it
ships with the Vicon DataStream SDK download (on Windows
``pip install "C:\\Program Files\\Vicon\\DataStream SDK\\Win64\\Python\\vicon_dssdk"``). It is
imported only when a ``vicon-sdk`` source is opened, so its absence breaks nothing else; opening
one without it raises a one-line SourceError saying how to install it.

The Frames are those of the pure-Python ``vicon`` source: global segment poses of one subject,
millimetres to metres, the SDK's default axis mapping (Z up, as ours) left alone, scalar-last
quaternions as the SDK returns them, occluded segments invalid and NaN, the skeleton from the
segment tree (parents first, children in the server's order) with static translations as
offsets. The SDK's calls block, so they run in a worker thread.

Not run here: the SDK cannot be obtained on this build machine, so this module is checked
only for its absence path and its pure skeleton builder (README, "Vicon DataStream").
"""

from __future__ import annotations

import asyncio
import importlib
import logging
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from mocapbench.adapters.mocap.source import MocapSource, SourceError
from mocapbench.motion import Frame, Skeleton

logger = logging.getLogger(__name__)

DEFAULT_PORT = 801
MM_PER_M = 1000.0
INSTALL_HINT = (
    "the vicon-sdk source needs Vicon's vicon_dssdk Python package, which is not on PyPI: "
    "install it from the Vicon DataStream SDK download (pip install "
    '"<DataStream SDK>/Python/vicon_dssdk"), or use the pure-Python "vicon" source'
)
STREAM_MODES = {
    "server-push": "EServerPush",
    "client-pull": "EClientPull",
    "client-pull-prefetch": "EClientPullPreFetch",
}


def load_sdk() -> Any:
    """The ``vicon_dssdk.ViconDataStream`` module; SourceError (how to install) when absent."""
    try:
        return importlib.import_module("vicon_dssdk.ViconDataStream")
    except ImportError:
        raise SourceError(INSTALL_HINT) from None


def sdk_skeleton(segments: Sequence[tuple[str, str, Sequence[float]]]) -> Skeleton:
    """A Skeleton from ``(name, parent name or "", static translation in mm)`` rows in the
    server's order: depth-first from the one root, children in the order listed (as the
    ``vicon`` source orders a subject's segments)."""
    names = [name for name, _, _ in segments]
    known = set(names)
    roots = [name for name, parent, _ in segments if parent not in known]
    if len(roots) != 1:
        raise SourceError(f"expected one root segment, found {len(roots)}: {', '.join(roots)}")
    children: dict[str, list[str]] = {}
    offsets = {
        name: np.asarray(offset, dtype=np.float64) / MM_PER_M for name, _, offset in segments
    }
    parent_of = {name: parent for name, parent, _ in segments}
    for name, parent, _ in segments:
        children.setdefault(parent, []).append(name)
    order: list[str] = []
    stack = [roots[0]]
    while stack and len(order) <= len(segments):
        name = stack.pop()
        order.append(name)
        stack.extend(reversed(children.get(name, [])))
    if len(order) != len(segments):
        raise SourceError("the segment tree has cycles or duplicate names")
    return Skeleton.from_edges(
        [(name, None if j == 0 else parent_of[name], offsets[name]) for j, name in enumerate(order)]
    )


class ViconSdkSource(MocapSource):
    """``ViconSdkSource("192.168.1.10")``: as :class:`ViconSource`, through ``vicon_dssdk``.

    ``host`` may be ``"HOST:PORT"``; ``subject`` picks the subject (default: the first);
    ``mode`` is ``server-push`` (default), ``client-pull`` or ``client-pull-prefetch``;
    ``buffer_size`` is the SDK's frame buffer (1: lowest latency).
    """

    name = "vicon-sdk"

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        subject: str | None = None,
        mode: str = "server-push",
        buffer_size: int = 1,
        connect_timeout_s: float = 5.0,
    ) -> None:
        super().__init__()
        if mode not in STREAM_MODES:
            raise SourceError(f"unknown stream mode {mode!r}; use one of {', '.join(STREAM_MODES)}")
        self._sdk = load_sdk()  # fails here, at opening, when the SDK is not installed
        if host.count(":") == 1:
            host, _, port_text = host.partition(":")
            try:
                port = int(port_text)
            except ValueError:
                raise SourceError(f"{host}:{port_text}: the port must be a number") from None
        self.host, self.port = host, port
        self.subject_name = subject
        self.mode = mode
        self.buffer_size = buffer_size
        self.connect_timeout_s = connect_timeout_s
        self.rate_hz: float | None = None
        self._client: Any = None
        self._segments: tuple[str, ...] = ()
        self._closing = False

    @property
    def _where(self) -> str:
        return f"{self.host}:{self.port}"

    async def _connect(self) -> None:
        self._closing = False
        await asyncio.to_thread(self._connect_blocking)

    def _connect_blocking(self) -> None:
        sdk = self._sdk
        client = sdk.Client()
        try:
            client.Connect(self._where)
            client.EnableSegmentData()
            client.SetStreamMode(getattr(sdk.Client.StreamMode, STREAM_MODES[self.mode]))
            if self.buffer_size > 0:
                client.SetBufferSize(self.buffer_size)
        except sdk.DataStreamException as exc:
            raise SourceError(
                f"Vicon DataStream SDK: cannot connect to {self._where}: {exc}"
            ) from None
        self._client = client
        deadline = time.monotonic() + self.connect_timeout_s
        while self.skeleton is None:
            if time.monotonic() > deadline:
                raise SourceError(
                    f"Vicon DataStream SDK: no subject description from {self._where} within "
                    f"{self.connect_timeout_s:g} s"
                )
            try:
                client.GetFrame()
            except sdk.DataStreamException:
                time.sleep(0.01)
                continue
            self._describe(client)
        logger.info("Vicon SDK: connected to %s, subject %s", self._where, self.subject_name)

    def _describe(self, client: Any) -> None:
        subjects = list(client.GetSubjectNames())
        if not subjects or (self.subject_name is not None and self.subject_name not in subjects):
            return
        subject = self.subject_name or subjects[0]
        rows = [
            (
                segment,
                client.GetSegmentParentName(subject, segment) or "",
                client.GetSegmentStaticTranslation(subject, segment)[0],
            )
            for segment in client.GetSegmentNames(subject)
        ]
        skeleton = sdk_skeleton(rows)
        rate = float(client.GetFrameRate())
        self.rate_hz = rate if math.isfinite(rate) and rate > 0 else None
        self.subject_name = subject
        self._segments = skeleton.names
        self.skeleton = skeleton

    async def _close(self) -> None:
        self._closing = True
        client, self._client = self._client, None
        if client is not None:
            try:
                await asyncio.to_thread(client.Disconnect)
            except Exception as exc:  # the SDK's own error type; closing must not fail
                logger.debug("Vicon SDK: disconnect: %s", exc)

    async def _next_batch(self) -> list[Frame] | None:
        """The SDK is asked for each frame (GetFrame in a thread): one frame per batch."""
        while not self._closing and self._client is not None:
            frame = await asyncio.to_thread(self._read_frame)
            if frame is None:
                continue
            if self.health.observe_frame(frame.frame_number, frame.host_time_ns, self._latency):
                return [frame]
        return None

    _latency: float | None = None

    def _read_frame(self) -> Frame | None:
        client, sdk = self._client, self._sdk
        if client is None:
            return None
        try:
            client.GetFrame()
            host_time_ns = time.monotonic_ns()
            number = int(client.GetFrameNumber())
            self._latency = float(client.GetLatencyTotal())
            subject = self.subject_name
            n = len(self._segments)
            position = np.full((n, 3), np.nan)
            orientation = np.full((n, 4), np.nan)
            valid = np.zeros(n, dtype=bool)
            for j, segment in enumerate(self._segments):
                translation, occluded = client.GetSegmentGlobalTranslation(subject, segment)
                quaternion, rotation_occluded = client.GetSegmentGlobalRotationQuaternion(
                    subject, segment
                )
                if occluded or rotation_occluded:
                    continue
                position[j] = np.asarray(translation, dtype=np.float64) / MM_PER_M
                orientation[j] = quaternion  # (x, y, z, w), as ours
                valid[j] = True
        except sdk.DataStreamException as exc:
            if not self._closing:
                self.health.observe_malformed()
                logger.warning("Vicon SDK: %s", exc)
                time.sleep(0.01)
            return None
        # GetFrameNumber is m_FrameID + 1; the frame's time is m_FrameID periods, as the
        # pure-Python source has it
        source_time = (number - 1) / self.rate_hz if self.rate_hz else 0.0
        return Frame(number, source_time, host_time_ns, position, orientation, valid)
