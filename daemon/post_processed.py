"""Post-processed data: the vendor's exports of a session's stages, attached to the session.

The paper scores what a lab gets *after* the vendor's post-processing chain, exported in the
system's native skeleton. ``import_exports`` reads such files (BVH, or C3D with segment
rotations), checks that they carry the session's native skeleton, matches each to the stage it
records — by its take name ``<session>_<stage>`` (what take control named the vendor's
recording), else by time: the file is aligned to the session's live recording by content — and
scores them with the pipeline and parameters of the live scores. They are stored as recordings
of origin ``post-processed`` with the post-processing actions as given, and a score set of the
same origin beside the live one.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from mocapbench.adapters.capture.framefile import read_frame_file
from mocapbench.motion import MocapbenchError, Skeleton, Take
from mocapbench.motion.bvh import Units, UpAxis, read_bvh
from mocapbench.scoring.params import ScoringParameters
from mocapbench.scoring.pipeline import SystemScore

from .recording import file_sha256
from .runner import take_name
from .salvage import _frames_recording, _stage_ids, latest_parameters
from .session_scores import (
    RecordedStage,
    recorded_stages,
    score_recorded,
    store_session_scores,
    usable_stages,
)
from .storage import Database

logger = logging.getLogger(__name__)

POST_PROCESSED = "post-processed"
EXPORT_FORMATS = {".bvh": "bvh", ".c3d": "c3d"}
#: content alignment: frames compared at this rate (Hz)
ALIGN_RATE_HZ = 25.0
#: coarse minima refined (the gait repeats every stride: the best coarse one may be a repeat)
ALIGN_CANDIDATES = 6
#: a time match needs the aligned file within this RMS distance of the live poses (m) ...
ALIGN_MAX_RMS_M = 0.02
#: ... and this much closer than a typical wrong offset (the gait repeats every stride)
ALIGN_MAX_RATIO = 0.5
#: a file matches a stage when this share of its duration lies within the stage's recording
MIN_STAGE_SHARE = 0.5
TAKE_NAME = re.compile(r"^(?P<session>\d{6})_(?P<rest>.+)$")


class ImportProblem(MocapbenchError):
    """An export that cannot be attached to the session (the message says which and why)."""


class WrongSkeletonError(ImportProblem):
    """The file's skeleton is not the session's native skeleton (no retargeting)."""


class WrongSessionError(ImportProblem):
    """The file is named after another session's take."""


class OverlappingTakesError(ImportProblem):
    """Two files record the same stage, or one file spans two stages."""


class UnmatchableError(ImportProblem):
    """Neither the file's name nor its content says which stage it records."""


# -- the post-processing record --------------------------------------------------------------

_VALUE = re.compile(r"(?P<value>[-+]?\d+(?:\.\d+)?)\s*(?P<unit>[A-Za-z%]+)?")


def post_processing_record(texts: Sequence[str], software: str = "") -> dict[str, Any]:
    """The post-processing actions as a structured record: every comma-separated action of
    every ``--post-processing`` text, in order, with the numbers it names, e.g.
    ``"gap fill, Butterworth 6 Hz"`` -> ``[{"step": 1, "action": "gap fill", ...},
    {"step": 2, "action": "Butterworth", "parameters": {"Hz": 6.0}, ...}]``."""
    actions: list[dict[str, Any]] = []
    for text in texts:
        for part in text.split(","):
            part = " ".join(part.split())
            if not part:
                continue
            parameters: dict[str, float] = {}
            for found in _VALUE.finditer(part):
                unit = found.group("unit") or f"value{len(parameters) + 1}"
                parameters[unit] = float(found.group("value"))
            name = " ".join(_VALUE.sub(" ", part).split()) or part
            actions.append(
                {"step": len(actions) + 1, "action": name, "parameters": parameters, "text": part}
            )
    return {"actions": actions, "software": software}


# -- reading exports -------------------------------------------------------------------------


def read_export(
    path: Path, native: Skeleton, system: str, units: Units = "auto", up: UpAxis = "auto"
) -> Take:
    """A BVH or C3D export as a Take, checked against the session's native skeleton."""
    kind = EXPORT_FORMATS.get(path.suffix.lower())
    if kind is None:
        raise ImportProblem(
            f"{path}: only BVH and C3D exports can be imported (got {path.suffix or 'no suffix'!r})"
        )
    if not path.is_file():
        raise ImportProblem(f"{path}: no such file")
    if kind == "bvh":
        take = read_bvh(path, units=units, up=up, system=system)
        check_native_skeleton(path, take.skeleton, native)
        return take
    return read_c3d_take(path, native, system)


def _check_names(path: Path, names: Sequence[str], native: Skeleton) -> None:
    ours, theirs = set(native.names), set(names)
    missing, extra = sorted(ours - theirs), sorted(theirs - ours)
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"missing {', '.join(missing[:6])}{' ...' if len(missing) > 6 else ''}")
        if extra:
            parts.append(f"not in it {', '.join(extra[:6])}{' ...' if len(extra) > 6 else ''}")
        raise WrongSkeletonError(
            f"{path}: not the session's native skeleton ({native.n_joints} joints, root "
            f"{native.names[0]!r}): {'; '.join(parts)}. Export in the skeleton the system "
            "streamed live; mocapbench does not retarget"
        )


def check_native_skeleton(path: Path, skeleton: Skeleton, native: Skeleton) -> None:
    """Same joints, same hierarchy (by name) as the live stream's skeleton: the paper scores
    every system in its native skeleton, so an export in another one is refused."""
    _check_names(path, skeleton.names, native)

    def parent_names(s: Skeleton) -> dict[str, str | None]:
        pairs = zip(s.names, s.parents, strict=True)
        return {n: (s.names[p] if p >= 0 else None) for n, p in pairs}

    mine, other = parent_names(native), parent_names(skeleton)
    moved = sorted(n for n in mine if mine[n] != other[n])
    if moved:
        raise WrongSkeletonError(
            f"{path}: the joints of the session's native skeleton, but another hierarchy "
            f"({', '.join(f'{n} under {other[n]}, not {mine[n]}' for n in moved[:3])})"
        )


def read_c3d_take(path: Path, native: Skeleton, system: str) -> Take:
    """A C3D export with a ROTATION group (4x4 global segment transforms per frame, labelled
    with the segment names) as a Take of the native skeleton. C3D has no joint hierarchy: the
    native skeleton's is used, so the labels must name its segments. A C3D of markers only is
    refused: mocapbench does not solve a skeleton from markers."""
    try:
        import ezc3d
    except ImportError:  # pragma: no cover - a runtime dependency
        raise ImportProblem("reading C3D needs ezc3d (pip install ezc3d)") from None
    from scipy.spatial.transform import Rotation

    from mocapbench.motion.kinematics import local_rotations
    from mocapbench.motion.take import TakeMeta

    try:
        c3d = ezc3d.c3d(str(path))
    except Exception as exc:  # ezc3d raises plain RuntimeErrors for unreadable files
        raise ImportProblem(f"{path}: not a readable C3D file ({exc})") from None
    group = c3d["parameters"].get("ROTATION")
    rotations = np.asarray(c3d["data"].get("rotations", np.zeros((4, 4, 0, 0))))
    if group is None or rotations.ndim != 4 or rotations.shape[2] == 0:
        markers = int(c3d["header"]["points"]["size"])
        raise ImportProblem(
            f"{path}: this C3D carries {markers} marker trajectories but no skeleton rotations "
            "(no ROTATION group): the scorer needs the native skeleton's joint rotations. "
            "Export BVH, or C3D with segment rotations; mocapbench does not fit a skeleton "
            "to markers"
        )
    labels = [str(label).strip() for label in group["LABELS"]["value"]]
    _check_names(path, labels, native)
    order = [labels.index(name) for name in native.names]
    matrices = np.moveaxis(rotations[:, :, order, :], (2, 3), (1, 0))  # (T, J, 4, 4)
    if not np.isfinite(matrices[..., :3, :]).all():
        bad = int((~np.isfinite(matrices[..., 0, 0])).any(axis=1).sum())
        raise ImportProblem(
            f"{path}: {bad} frame(s) with missing segment poses; gap-fill before exporting"
        )
    units = str((c3d["parameters"]["POINT"].get("UNITS", {}).get("value") or ["mm"])[0]).strip()
    scale = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}.get(units.lower())
    if scale is None:
        raise ImportProblem(f"{path}: unknown POINT:UNITS {units!r} (expected mm, cm or m)")
    n_frames, n_joints = matrices.shape[:2]
    rate = float(c3d["header"]["rotations"]["frame_rate"] or c3d["header"]["points"]["frame_rate"])
    if not rate > 0:
        raise ImportProblem(f"{path}: no frame rate in the header")
    position = matrices[..., :3, 3] * scale
    orientation = Rotation.from_matrix(matrices[..., :3, :3].reshape(-1, 3, 3)).as_quat()
    orientation = orientation.reshape(n_frames, n_joints, 4)
    first = int(c3d["header"]["rotations"]["first_frame"])
    return Take(
        skeleton=native,
        time=np.arange(n_frames) / rate,
        frame=first + np.arange(n_frames, dtype=np.int64),
        root_position=position[:, 0].copy(),
        rotation=local_rotations(native, orientation),
        valid=np.ones((n_frames, n_joints), dtype=bool),
        meta=TakeMeta(system=system, source=str(path), rate_hz=rate, units=units, up="z"),
        position=position,
        orientation=orientation,
    )


# -- matching files to stages ----------------------------------------------------------------


@dataclass(frozen=True)
class StageMatch:
    path: Path
    format: str
    stage: RecordedStage
    take: Take
    by: str  # "name" | "time"
    offset_s: float | None = None  # time match: session time of the file's first frame
    rms_m: float | None = None


def _posture(take: Take, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Session times and joint positions relative to the root, flattened: (T,), (T, C)."""
    positions = take.global_positions()
    index = [take.skeleton.index(n) for n in names]
    relative = positions[:, index] - positions[:, :1]
    return take.time, relative.reshape(take.n_frames, -1)


def _resample(time: np.ndarray, values: np.ndarray, at: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(at, time, values[:, c]) for c in range(values.shape[1])], axis=1)


def align(live: Take, export: Take) -> tuple[float, float, float]:
    """Where ``export`` lies in ``live`` by content: (session time of its first frame, RMS
    joint distance there (m), that over the median RMS of all offsets: small when the match
    stands out from the repeats of the gait). A coarse search at :data:`ALIGN_RATE_HZ` over
    every offset, refined to a millisecond around the best few minima."""
    from scipy.signal import fftconvolve

    names = live.skeleton.names
    live_t, live_x = _posture(live, names)
    export_t, export_x = _posture(export, names)
    export_t = export_t - export_t[0]
    step = 1.0 / ALIGN_RATE_HZ
    grid = np.arange(live_t[0], live_t[-1], step)
    a = _resample(live_t, live_x, grid)
    b = _resample(export_t, export_x, np.arange(0.0, export_t[-1], step))
    n, joints = len(b), a.shape[1] // 3
    if n < 2 or n > len(a):
        return float("nan"), float("inf"), float("inf")
    # squared distance at every offset: sum a² over the window - 2 a·b + sum b²
    window = np.convolve((a * a).sum(axis=1), np.ones(n), mode="valid")
    cross = sum(fftconvolve(a[:, c], b[::-1, c], mode="valid") for c in range(a.shape[1]))
    ssd = np.maximum(window - 2 * np.asarray(cross) + float((b * b).sum()), 0.0)
    coarse = np.sqrt(ssd / (n * joints))
    # the coarse grid can miss the true offset by half a grid step, enough for a repeat of the
    # gait one stride away to look better there: refine the best few minima, not just the best
    fine_best, fine_rms = float(grid[int(np.argmin(coarse))]), float("inf")
    for start in grid[_lowest_minima(coarse, ALIGN_CANDIDATES)]:
        offset, rms = _refine(live_t, live_x, export_t, export_x, float(start), step, joints)
        if rms < fine_rms:
            fine_best, fine_rms = offset, rms
    if len(coarse) < 2 * ALIGN_RATE_HZ:  # (nearly) as long as the recording: no repeats
        return fine_best, fine_rms, 0.0
    median = float(np.median(coarse))
    return fine_best, fine_rms, fine_rms / median if median else 0.0


def _lowest_minima(values: np.ndarray, keep: int) -> np.ndarray:
    """Indices of the ``keep`` lowest local minima of ``values`` (ends included)."""
    padded = np.concatenate(([np.inf], values, [np.inf]))
    minima = np.flatnonzero((values <= padded[:-2]) & (values <= padded[2:]))
    return minima[np.argsort(values[minima], kind="stable")[:keep]]


def _refine(
    live_t: np.ndarray,
    live_x: np.ndarray,
    export_t: np.ndarray,
    export_x: np.ndarray,
    start: float,
    step: float,
    joints: int,
) -> tuple[float, float]:
    """The offset within ``step`` of ``start`` with the lowest RMS: 5 ms, then 1 ms steps."""

    def rms_at(offset: float) -> float:
        at = export_t + offset
        inside = (at >= live_t[0]) & (at <= live_t[-1])
        if inside.sum() < 2:
            return float("inf")
        diff = _resample(live_t, live_x, at[inside]) - export_x[inside]
        return float(np.sqrt((diff**2).sum() / (inside.sum() * joints)))

    coarse_best = min(start + np.arange(-step, step + 1e-9, 0.005), key=rms_at)
    best = float(min(coarse_best + np.arange(-0.005, 0.0055, 0.001), key=rms_at))
    return best, rms_at(best)


def _stage_span(stage: RecordedStage) -> tuple[float, float]:
    return float(stage.take.time[0]), float(stage.take.time[-1])


def match_export(
    session_id: int,
    path: Path,
    take: Take,
    stages: Sequence[RecordedStage],
    names: dict[str, RecordedStage],
    live: Callable[[], Take],
) -> StageMatch:
    """The stage ``path`` records: by take name, else by aligning it to the live recording."""
    kind = EXPORT_FORMATS[path.suffix.lower()]
    stem = path.stem.removesuffix(".qtm")
    if stem in names:
        return StageMatch(path, kind, names[stem], take, "name")
    named = TAKE_NAME.match(stem)
    if named and int(named.group("session")) != session_id:
        raise WrongSessionError(
            f"{path}: named for session {int(named.group('session'))} (take {stem!r}), "
            f"not session {session_id}"
        )
    expected = ", ".join(sorted(names)) or "none"
    offset, rms, ratio = align(live(), take)
    if not (rms <= ALIGN_MAX_RMS_M and ratio <= ALIGN_MAX_RATIO):
        raise UnmatchableError(
            f"{path}: neither named after a take of session {session_id} ({expected}) nor "
            f"found in its live recording (best alignment {100 * rms:.1f} cm RMS off); "
            "is it from this session?"
        )
    duration = float(take.time[-1] - take.time[0])
    shares = {}
    for stage in stages:
        start, stop = _stage_span(stage)
        overlap = min(stop, offset + duration) - max(start, offset)
        shares[stage.index] = max(overlap, 0.0) / duration if duration > 0 else 0.0
    covered = [s for s in stages if shares[s.index] > 0.1]
    if len(covered) > 1:
        raise OverlappingTakesError(
            f"{path}: spans stages {' and '.join(s.name for s in covered)} "
            f"({offset:.1f} s to {offset + duration:.1f} s of the session): export each stage "
            "as a take of its own"
        )
    if not covered or shares[covered[0].index] < MIN_STAGE_SHARE:
        raise UnmatchableError(
            f"{path}: found at {offset:.1f} s to {offset + duration:.1f} s of the session, "
            "outside every recorded stage"
        )
    return StageMatch(path, kind, covered[0], take, "time", offset, rms)


@dataclass(frozen=True)
class ImportResult:
    session_id: int
    matches: list[StageMatch]
    recording_ids: list[int]
    score_set: int
    score: SystemScore
    per_stage: dict[int, SystemScore | str]
    post_processing: dict[str, Any]


def import_exports(
    db: Database,
    session_id: int,
    paths: Sequence[Path],
    *,
    post_processing: Sequence[str] = (),
    software: str = "",
    units: Units = "auto",
    up: UpAxis = "auto",
    params: ScoringParameters | None = None,
) -> ImportResult:
    """Attach vendor exports to session ``session_id`` (see the module docstring). Nothing is
    stored unless every file is read, checked and matched."""
    if not paths:
        raise ImportProblem("give at least one exported file")
    detail = db.session_detail(session_id)
    frames_path = Path(_frames_recording(detail)["path"])
    content = read_frame_file(frames_path)
    native = content.skeleton
    system = str(content.meta.get("system") or detail.get("system") or "system")
    stages = usable_stages(recorded_stages(content), include_cut=detail.get("state") != "done")
    if not stages:
        raise ImportProblem(f"session {session_id}: no recorded stage to attach exports to")
    rows = {(int(s["index"]), int(s["attempt"])): s for s in detail["stages"]}
    names: dict[str, RecordedStage] = {}
    for stage in stages:
        row = rows.get((stage.index, stage.attempt), {})
        names[take_name(session_id, stage.name, stage.attempt)] = stage
        if row.get("vendor_take"):
            names[str(row["vendor_take"])] = stage
    cache: list[Take] = []

    def live() -> Take:  # the whole live recording, read only when a file needs it
        if not cache:
            cache.append(content.to_take())
        return cache[0]

    matches: list[StageMatch] = []
    for path in paths:
        take = read_export(Path(path), native, system, units, up)
        matches.append(match_export(session_id, Path(path), take, stages, names, live))
    seen: dict[int, StageMatch] = {}
    for match in matches:
        other = seen.get(match.stage.index)
        if other is not None:
            raise OverlappingTakesError(
                f"{other.path} and {match.path} both record stage {match.stage.name}: "
                "import one export per stage"
            )
        seen[match.stage.index] = match
    matches.sort(key=lambda m: m.stage.index)
    params = params or latest_parameters(detail)
    scored = [_scored_stage(m) for m in matches]
    pooled, per_stage = score_recorded(system, scored, params)
    record = post_processing_record(post_processing, software)
    ids = _stage_ids(detail)
    recording_ids = []
    for match in matches:
        stage_id = ids.get((match.stage.index, match.stage.attempt))
        row = db.add_recording(
            session_id,
            path=str(Path(match.path).resolve()),
            format=match.format,
            stage_id=stage_id,
            origin=POST_PROCESSED,
            post_processing={
                **record,
                "matched_by": match.by,
                "stage": match.stage.name,
                "offset_s": match.offset_s,
                "alignment_rms_m": match.rms_m,
            },
        )
        db.finish_recording(
            row,
            sha256=file_sha256(Path(match.path)),
            bytes=Path(match.path).stat().st_size,
            frames=match.take.n_frames,
            health={},
        )
        recording_ids.append(row)
    set_id = store_session_scores(db, session_id, (pooled, per_stage), scored, ids, POST_PROCESSED)
    logger.info("session %d: %d export(s) imported, score set %d", session_id, len(matches), set_id)
    return ImportResult(session_id, matches, recording_ids, set_id, pooled, per_stage, record)


def _scored_stage(match: StageMatch) -> RecordedStage:
    """The export as the stage's take, with the stage's belt speed as the live take has it."""
    take = match.take
    speed = match.stage.speed_kmh
    extra = {**take.meta.extra, "belt_speed_kmh": np.full(take.n_frames, speed)}
    take = replace(take, meta=replace(take.meta, extra=extra))
    return replace(match.stage, take=take, completed=True)


def score_post_processed(
    db: Database, session_id: int, params: ScoringParameters
) -> tuple[dict[str, Any], list[RecordedStage], SystemScore, dict[int, SystemScore | str]]:
    """The session's imported exports scored again (the newest one per stage; nothing stored),
    as ``salvage.score_session`` does for the live recording."""
    detail = db.session_detail(session_id)
    imported = [r for r in detail["recordings"] if r.get("origin") == POST_PROCESSED]
    if not imported:
        raise ImportProblem(
            f"session {session_id}: no post-processed data imported (mocapbench import)"
        )
    content = read_frame_file(Path(_frames_recording(detail)["path"]))
    system = str(content.meta.get("system") or detail.get("system") or "system")
    usable = usable_stages(recorded_stages(content), include_cut=detail["state"] != "done")
    stages = {stage.index: stage for stage in usable}
    by_id = {int(s["id"]): s for s in detail["stages"]}
    newest: dict[int, dict[str, Any]] = {}
    for recording in imported:  # oldest first: a later import of a stage wins
        stage_row = by_id.get(int(recording["stage_id"] or -1))
        if stage_row is not None and int(stage_row["index"]) in stages:
            newest[int(stage_row["index"])] = recording
    scored = []
    for index in sorted(newest):
        path = Path(newest[index]["path"])
        take = read_export(path, content.skeleton, system)
        match = StageMatch(path, str(newest[index]["format"]), stages[index], take, "import")
        scored.append(_scored_stage(match))
    pooled, per_stage = score_recorded(system, scored, params)
    return detail, scored, pooled, per_stage
