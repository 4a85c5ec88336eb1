"""Reports and comparisons from stored score sets: each session's chosen score set (the newest
of its origin, or one named by id) is rendered from the result document stored with it, so the
recording is not needed again. Scoring the recording again happens only when asked to verify
the stored set, or for a set stored before documents were (and then the report says so).
"""

from __future__ import annotations

import logging
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mocapbench.motion import MocapbenchError
from mocapbench.scoring.pipeline import compare_measures

from .results import (
    POST_PROCESSED,
    json_ready,
    live_and_post_processed,
    score_set_document,
    side_by_side,
    stored_agreement,
)
from .score_overrides import parameters_from_dict
from .storage import Database
from .timing import session_timing

logger = logging.getLogger(__name__)

ORIGINS = ("live", POST_PROCESSED)
PREDATES_DOCUMENTS = "scored again from the recording: this score set predates stored documents"


@dataclass(frozen=True)
class ReportedScore:
    """One session's scores as a report shows them."""

    session_id: int
    label: str  # the system's name, told apart when two sessions share it
    score_set: dict[str, Any]  # the chosen set, as ``session_detail`` lists it
    document: dict[str, Any]  # a one-system score document (``score_set_document``)
    source: str  # one sentence: where the numbers come from

    @property
    def system(self) -> dict[str, Any]:
        return dict(next(iter(self.document["systems"].values())))


def choose_score_set(
    detail: dict[str, Any], origin: str, wanted: Collection[int] = ()
) -> dict[str, Any]:
    """The session's set among ``wanted`` ids, else its newest of ``origin``."""
    sets = detail.get("score_sets") or []
    named = [s for s in sets if int(s["id"]) in wanted]
    if named:
        return dict(named[-1])
    live, post = live_and_post_processed(sets)
    chosen = live if origin == "live" else post
    if chosen is None:
        raise MocapbenchError(
            f"session {detail['id']} has no {origin} score set to report"
            + (" (mocapbench rescore)" if origin == "live" else " (mocapbench import)")
        )
    return dict(chosen)


def _scored_again(db: Database, detail: dict[str, Any], score_set: dict[str, Any]) -> Any:
    """The set's recording (live, or its imported exports) scored with the set's parameters."""
    from .post_processed import score_post_processed
    from .salvage import score_session

    scorer = score_post_processed if score_set["origin"] == POST_PROCESSED else score_session
    params = parameters_from_dict(dict(score_set.get("parameters") or {}))
    _, _, pooled, _ = scorer(db, int(detail["id"]), params)
    return pooled


def reported_score(
    db: Database,
    detail: dict[str, Any],
    *,
    origin: str = "live",
    score_sets: Collection[int] = (),
    verify: bool = False,
) -> ReportedScore:
    """The session's chosen score set from its stored document; scored again from the
    recording with ``verify`` (then ``source`` says whether that reproduces the stored set)
    or when the set has no document (then ``source`` says so)."""
    if origin not in ORIGINS:
        raise MocapbenchError(f"origin must be live or post-processed, not {origin!r}")
    score_set = choose_score_set(detail, origin, score_sets)
    what = f"stored score set {score_set['id']} ({score_set['origin']})"
    stored = None if verify else db.score_document(int(score_set["id"]))
    if stored is not None:
        document, source = stored, f"read from {what}"
    else:
        try:
            pooled = _scored_again(db, detail, score_set)
        except MocapbenchError as exc:
            why = "to verify it" if verify else "as it predates stored documents"
            raise MocapbenchError(
                f"session {detail['id']}: {what} cannot be scored again {why}: {exc}"
            ) from None
        document = score_set_document(pooled)
        source = stored_agreement(score_set, pooled) if verify else PREDATES_DOCUMENTS
        logger.info("session %s: %s", detail["id"], source)
    return ReportedScore(int(detail["id"]), str(detail["system"]), score_set, document, source)


def _with_labels(scores: Sequence[ReportedScore]) -> list[ReportedScore]:
    seen: set[str] = set()
    out = []
    for score in scores:
        label = score.label
        if label in seen:  # two sessions of one system: both shown, told apart
            label = f"{label} (session {score.session_id})"
        seen.add(label)
        out.append(
            ReportedScore(score.session_id, label, score.score_set, score.document, score.source)
        )
    return out


def _floats(values: Any) -> Any:
    """Stored JSON values back to numbers: None (not finite) to NaN, lists to arrays."""
    if isinstance(values, dict):
        return {k: _floats(v) for k, v in values.items()}
    if isinstance(values, list):
        return np.array([np.nan if v is None else v for v in values], dtype=float)
    return np.nan if values is None else values


def comparison_document(scores: Sequence[ReportedScore]) -> dict[str, Any]:
    """One document of the sessions' scores (as ``score_document`` gives for systems scored
    together), with ranking, selectivity and superiority when there are several."""
    scores = _with_labels(scores)
    first = scores[0].document
    systems = {s.label: s.system for s in scores}
    document: dict[str, Any] = {
        "software": first["software"],
        "parameters": first["parameters"],
        "inputs": [entry for s in scores for entry in s.document["inputs"]],
        "systems": {
            label: {k: v for k, v in system.items() if k != "replicates"}
            for label, system in systems.items()
        },
    }
    if len(scores) > 1:
        _check_comparable(scores)
        comparison = compare_measures(
            {label: _floats(system["measures"]) for label, system in systems.items()},
            {label: _floats(system.get("replicates") or {}) for label, system in systems.items()},
            float(first["parameters"]["bootstrap_level"]),
        )
        document["ranking"] = comparison.ranking
        document["selectivity"] = comparison.selectivity
        document["selectivity_paper"] = comparison.selectivity_paper
        document["superiority"] = comparison.superiority
    document["score_sets"] = {s.label: s.score_set["id"] for s in scores}
    document["score_sources"] = {s.label: s.source for s in scores}
    return dict(json_ready(document))


def _check_comparable(scores: Sequence[ReportedScore]) -> None:
    """Systems are compared under one set of parameters, or the comparison says nothing."""
    first = scores[0].document["parameters"]
    for score in scores[1:]:
        if score.document["parameters"] != first:
            raise MocapbenchError(
                f"score set {score.score_set['id']} (session {score.session_id}) was scored "
                f"with other parameters than score set {scores[0].score_set['id']}: "
                "pick sets scored alike (--score-set) or rescore one"
            )


def report_document(
    db: Database,
    session_ids: Sequence[int],
    *,
    origin: str = "live",
    score_sets: Collection[int] = (),
    verify: bool = False,
) -> dict[str, Any]:
    """The report (or comparison) document of the sessions from their stored score sets; a
    ``score_sets`` id that belongs to none of the sessions is an error."""
    details = [db.session_detail(session_id) for session_id in session_ids]
    known = {int(s["id"]) for d in details for s in d.get("score_sets") or []}
    unknown = sorted(set(score_sets) - known)
    if unknown:
        raise MocapbenchError(
            f"score set(s) {', '.join(map(str, unknown))} belong to none of sessions "
            + ", ".join(map(str, session_ids))
        )
    scores = [
        reported_score(db, d, origin=origin, score_sets=score_sets, verify=verify) for d in details
    ]
    document = comparison_document(scores)
    document["origin"] = origin
    pairs = {}
    for score, detail in zip(_with_labels(scores), details, strict=True):
        rows = side_by_side(detail["score_sets"])
        if rows:
            pairs[f"{score.label}, session {score.session_id}"] = rows
    document["live_vs_post_processed"] = pairs
    # Table 1 (measured): the timing of each session's frames recording, as its row stored it
    document["timing"] = {
        score.label: session_timing(detail)
        for score, detail in zip(_with_labels(scores), details, strict=True)
    }
    return document
