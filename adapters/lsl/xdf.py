"""Reading the MoCap streams of an XDF recording (what LabRecorder writes) as Takes.

pyxdf parses the file; its clock synchronisation applies the file's clock offsets (each
stream's ``ClockOffset`` chunks: the recorder's measurements of the sender's clock against its
own, with clock resets handled) so every stream's time stamps are on the recorder's clock.
Time stamps are not de-jittered: pyxdf's de-jitter fits one line over sample indices, which
would pull every frame after a dropped one off its time; a sender's own time stamps (ours are
the source's clock) need no fit. The channel layout is read as ``channels`` says: the
XDF MoCap convention, with mocapbench's own extensions (frame numbers, joint hierarchy) used
where present. A stream without a hierarchy gets a flat one: its first object is the root and
every other hangs from it (global poses are kept as measured, so nothing is lost).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mocapbench.motion import MocapbenchError, Skeleton, Take, TakeMeta, local_rotations

from .channels import Poses, read_layout, sample_poses

logger = logging.getLogger(__name__)

MOCAP_TYPE = "mocap"


class XdfError(MocapbenchError):
    """An XDF file that cannot be read, or that holds no usable MoCap stream."""


@dataclass(frozen=True)
class XdfStream:
    """One MoCap stream of an XDF file: its name, LSL source id and its take."""

    name: str
    source_id: str
    take: Take


def _text(node: Any, *path: str) -> str:
    """The text at ``path`` below a pyxdf XML node (dicts of lists), or ''."""
    for key in path:
        if not isinstance(node, Mapping) or not node.get(key):
            return ""
        node = node[key][0]
    return "" if node is None else str(node).strip()


def _children(node: Any, *path: str) -> list[Any]:
    for key in path[:-1]:
        if not isinstance(node, Mapping) or not node.get(key):
            return []
        node = node[key][0]
    if not isinstance(node, Mapping):
        return []
    return [c for c in node.get(path[-1]) or [] if isinstance(c, Mapping)]


def _channels(info: Mapping[str, Any]) -> list[dict[str, str]]:
    keys = ("label", "type", "unit", "object", "marker")
    return [{k: _text(c, k) for k in keys} for c in _children(info, "desc", "channels", "channel")]


def _skeleton(info: Mapping[str, Any], names: Sequence[str]) -> Skeleton:
    """The hierarchy in ``desc/skeleton`` when it names exactly the stream's joints, else flat."""
    segments = _children(info, "desc", "skeleton", "segment")
    rows = {_text(s, "name"): s for s in segments}
    if segments and set(rows) == set(names):
        try:
            return Skeleton.from_edges(
                [
                    (
                        _text(s, "name"),
                        _text(s, "parent") or None,
                        [float(v) for v in (_text(s, "offset") or "0 0 0").split()],
                    )
                    for s in segments
                ]
            )
        except (MocapbenchError, ValueError) as exc:
            logger.warning("desc/skeleton is not a usable hierarchy (%s): a flat one is used", exc)
    parents = (-1,) + (0,) * (len(names) - 1)
    return Skeleton(tuple(names), parents, np.zeros((len(names), 3)))


def _take(path: Path, stream: Mapping[str, Any], system: str | None) -> Take:
    info = stream["info"]
    name = _text(info, "name") or f"stream {info.get('stream_id')}"
    layout = read_layout(_channels(info))
    samples = np.asarray(stream["time_series"], dtype=np.float64)
    times = np.asarray(stream["time_stamps"], dtype=np.float64)
    poses: Poses = sample_poses(layout, samples)
    if len(times) > 1 and np.any(np.diff(times) <= 0):
        raise XdfError(f"{path}: stream {name!r}: time stamps do not increase")
    skeleton = _skeleton(info, [j.name for j in layout.joints])
    order = [[j.name for j in layout.joints].index(n) for n in skeleton.names]
    position, orientation = poses.position[:, order], poses.orientation[:, order]
    frame = poses.frame if poses.frame is not None else np.arange(len(times), dtype=np.int64)
    rate = float(_text(info, "nominal_srate") or 0.0)
    return Take(
        skeleton=skeleton,
        time=times,
        frame=frame,
        root_position=position[:, 0].copy(),
        rotation=local_rotations(skeleton, orientation),
        valid=poses.valid[:, order],
        meta=TakeMeta(
            system=system or _text(info, "desc", "acquisition", "model") or name,
            source=f"{path}#{name}",
            rate_hz=rate if rate > 0 else 0.0,
            units="m",
            up="z",
            extra={"xdf_stream": name, "lsl_source_id": _text(info, "source_id")},
        ),
        position=position,
        orientation=orientation,
    )


def read_xdf_mocap(path: Path, system: str | None = None) -> list[XdfStream]:
    """Every MoCap stream of the XDF file at ``path`` with samples, as a take on the
    recorder's clock (see the module docstring)."""
    import pyxdf

    if not path.is_file():
        raise XdfError(f"{path}: no such file")
    try:
        streams, _ = pyxdf.load_xdf(
            str(path), synchronize_clocks=True, dejitter_timestamps=False, verbose=False
        )
    except Exception as exc:  # pyxdf raises what its parser meets (struct, XML, EOF errors)
        raise XdfError(f"{path}: not a readable XDF file ({type(exc).__name__}: {exc})") from None
    found = []
    for stream in streams:
        info = stream["info"]
        if _text(info, "type").lower() != MOCAP_TYPE:
            continue
        name = _text(info, "name")
        if len(stream["time_stamps"]) == 0:
            logger.warning("%s: MoCap stream %r has no samples: skipped", path, name)
            continue
        try:
            take = _take(path, stream, system)
        except MocapbenchError as exc:
            raise XdfError(f"{path}: MoCap stream {name!r}: {exc}") from None
        found.append(XdfStream(name, _text(info, "source_id"), take))
    if not found:
        listing = ", ".join(
            f"{_text(s['info'], 'name')} ({_text(s['info'], 'type') or 'no type'})" for s in streams
        )
        raise XdfError(
            f"{path}: no MoCap stream with samples (stream type 'MoCap'); it holds "
            f"{listing or 'no streams'}"
        )
    return found
