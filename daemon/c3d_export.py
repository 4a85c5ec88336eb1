"""``mocapbench export ... -o out.c3d``: a session's recording, a frames file or a BVH as C3D.

The joint centres go out as points (with their segment poses in the ROTATION group, see
``motion.c3d``); the toe-offs, found by the scoring pipeline's event detector with the
session's scoring parameters, as ``Foot Off`` events of context ``Left``/``Right`` (the
Vicon Nexus names gait tools look for); every recorded stage attempt as a ``General`` event
at its start and its end. A session's toe-offs are those of its recorded stages (not of the
warm-up or the ramps between them); a file without stage marks gets the toe-offs of all of it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mocapbench.adapters.capture.framefile import FrameFileContent, is_frame_file, read_frame_file
from mocapbench.motion import MocapbenchError, Take
from mocapbench.motion.bvh import Units, UpAxis, read_bvh
from mocapbench.motion.c3d import C3DEvent, write_c3d
from mocapbench.scoring.gait import SIDES, cut_steps
from mocapbench.scoring.params import ScoringParameters

from .salvage import _frames_recording, latest_parameters
from .session_scores import recorded_stages
from .storage import Database

logger = logging.getLogger(__name__)

FOOT_OFF = "Foot Off"
#: a recording whose source frame numbers leave more than this share of a uniform clock empty
#: is refused rather than written as a file of mostly gaps
MAX_GAP_SHARE = 0.5


class ExportProblem(MocapbenchError):
    """A source that cannot be exported (the message says which and why)."""


@dataclass(frozen=True)
class C3DExport:
    """What was written: frames, joints, the events, and the parts without toe-offs (why)."""

    path: Path
    take: Take
    events: list[C3DEvent]
    not_detected: dict[str, str] = field(default_factory=dict)

    @property
    def toe_offs(self) -> int:
        return sum(e.label == FOOT_OFF for e in self.events)


def _toe_off_events(
    part: Take, first_frame: int, rate_hz: float, params: ScoringParameters, label: str
) -> tuple[list[C3DEvent], str | None]:
    """``Foot Off`` events of ``part`` on the clock of a file starting at ``first_frame``,
    or none and why not."""
    try:
        toe_offs = cut_steps(part, params).toe_offs
    except MocapbenchError as exc:
        logger.warning("%s: no toe-offs (%s)", label, exc)
        return [], str(exc)
    events = [
        C3DEvent(
            FOOT_OFF,
            "Left" if side == "left" else "Right",
            float(part.frame[index] - first_frame) / rate_hz,
            f"{side} toe-off ({params.event_method})",
        )
        for side in SIDES
        for index in toe_offs[side]
    ]
    return events, None


def recording_events(
    content: FrameFileContent, take: Take, params: ScoringParameters
) -> tuple[list[C3DEvent], dict[str, str]]:
    """Stage start/end and toe-off events of a frames file whose whole content is ``take``."""
    first, rate = int(take.frame[0]), take.rate_hz
    stages = recorded_stages(content)
    if not stages:
        events, why = _toe_off_events(take, first, rate, params, "recording")
        return events, {} if why is None else {"recording": why}
    events, not_detected = [], {}
    for stage in stages:
        part = stage.take
        name = stage.name if stage.attempt == 1 else f"{stage.name} (attempt {stage.attempt})"
        what = f"stage {stage.index} {stage.name} at {stage.speed_kmh:g} km/h"
        outcome = "completed" if stage.completed else "interrupted"
        for edge, frame in (("start", part.frame[0]), ("end", part.frame[-1])):
            time_s = float(frame - first) / rate
            events.append(C3DEvent(f"{name} {edge}", "General", time_s, f"{what}, {outcome}"))
        toe_offs, why = _toe_off_events(part, first, rate, params, name)
        events += toe_offs
        if why is not None:
            not_detected[name] = why
    return events, not_detected


def _check_clock(take: Take, source: str) -> None:
    steps = np.diff(take.frame)
    if steps.size and int(steps.min()) <= 0:
        raise ExportProblem(
            f"{source}: source frame numbers do not increase (the source restarted?); "
            "C3D needs one uniform clock"
        )
    span = int(take.frame[-1] - take.frame[0]) + 1
    if span > take.n_frames / (1.0 - MAX_GAP_SHARE):
        raise ExportProblem(
            f"{source}: {take.n_frames} frames spread over {span} source frame numbers; "
            "more gap than data to put on a uniform C3D clock"
        )


def _read_source(
    source: str, db: Database | None, units: Units, up: UpAxis
) -> tuple[Take, FrameFileContent | None, ScoringParameters]:
    if source.isdigit():
        if db is None:
            raise ExportProblem(f"session {source}: no database to read it from")
        detail = db.session_detail(int(source))
        path = Path(_frames_recording(detail)["path"])
        if not path.is_file():
            raise ExportProblem(f"session {source}: its frames recording {path} is missing")
        content = read_frame_file(path)
        return content.to_take(), content, latest_parameters(detail)
    path = Path(source)
    if not path.is_file():
        raise ExportProblem(f"{source}: no such file, and not a session id")
    if path.suffix.lower() == ".bvh":
        return read_bvh(path, units=units, up=up), None, ScoringParameters()
    with path.open("rb") as handle:
        head = handle.read(64)
    if not is_frame_file(head):
        raise ExportProblem(
            f"{source}: neither a BVH file nor a mocapbench frames recording (.mcf); C3D "
            "export reads those and stored sessions (by id)"
        )
    content = read_frame_file(path)
    return content.to_take(), content, ScoringParameters()


def export_c3d(
    source: str,
    output: Path,
    *,
    db: Database | None = None,
    units: Units = "auto",
    up: UpAxis = "auto",
    params: ScoringParameters | None = None,
) -> C3DExport:
    """Write ``source`` (a session id, a frames file or a BVH file) to ``output`` as C3D.
    ``params`` (default: the session's newest scoring parameters, else the defaults) choose
    the toe-off detector."""
    if output.suffix.lower() != ".c3d":
        raise ExportProblem(f"{output}: a C3D export must end in .c3d")
    take, content, found_params = _read_source(source, db, units, up)
    params = params or found_params
    _check_clock(take, source)
    if content is None:
        events, why = _toe_off_events(take, int(take.frame[0]), take.rate_hz, params, source)
        not_detected = {} if why is None else {source: why}
    else:
        events, not_detected = recording_events(content, take, params)
    write_c3d(output, take, events)
    logger.info("%s: %d frames, %d events -> %s", source, take.n_frames, len(events), output)
    return C3DExport(output, take, events, not_detected)
