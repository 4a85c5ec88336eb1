"""The whole diagnosis of a source (``mocapbench doctor``, ``GET /api/v1/sources/diagnosis``):
the network steps of adapters/netcheck, then on the frames it received the feet the step
detector needs and the coordinate and anatomy checks the session's pre-flight runs."""

from __future__ import annotations

import os
from typing import Any

from mocapbench.adapters.netcheck.doctor import Diagnosis, diagnose
from mocapbench.adapters.netcheck.model import Step, not_checked
from mocapbench.motion import MocapbenchError
from mocapbench.protocol.sanity import check_coordinates
from mocapbench.scoring.joints import JointsNotFound, find_gait_joints

from .settings import Settings
from .web.preflight import Limits, source_items


async def run_diagnosis(
    source: str,
    options: dict[str, Any],
    *,
    timeout_s: float = 2.0,
    stream_s: float = 3.0,
    rate_tolerance: float = 0.05,
    sanity: bool = True,
) -> Diagnosis:
    diagnosis = await diagnose(
        source, options, timeout_s=timeout_s, stream_s=stream_s, rate_tolerance=rate_tolerance
    )
    skeleton = diagnosis.skeleton
    if skeleton is None or not diagnosis.frames:
        diagnosis.steps.append(not_checked("feet", "Feet found", "no skeleton and frames"))
        return diagnosis
    try:
        joints = find_gait_joints(skeleton)
    except JointsNotFound as exc:
        diagnosis.steps.append(
            Step("feet", "Feet found", False, str(exc), "name the feet with --joint")
        )
        return diagnosis
    names = joints.names(skeleton)
    diagnosis.steps.append(
        Step("feet", "Feet found", True, f"{names['left_foot']}, {names['right_foot']}")
    )
    if sanity:
        for item in check_coordinates(skeleton, diagnosis.frames):
            diagnosis.steps.append(Step(item.key, item.label, item.ok, item.detail, item.fix))
    return diagnosis


async def station_diagnosis(
    settings: Settings, sources: list[dict[str, Any]], *, timeout_s: float = 1.5
) -> dict[str, Any]:
    """The diagnosis beside a running station (``GET /api/v1/sources/diagnosis``): the network
    steps without taking the station's data (passive), then its own stream, as the
    pre-flight list judges it (stream present, rate, drops, skeleton, feet)."""
    name = settings.source.name
    options = {**settings.sources.get(name, {}), **settings.source.options}
    station_pids = frozenset({os.getpid(), os.getppid()})  # the API may be the station's child
    sender = sources[0].get("sender") if sources else None
    try:
        network = await diagnose(
            name,
            options,
            timeout_s=timeout_s,
            passive=True,
            own_pids=station_pids,
            seen_sender=sender,
        )
        steps = network.steps
    except MocapbenchError as exc:
        steps = [Step("source", "Source options", False, str(exc), "correct [source] options")]
    session = settings.session
    limits = Limits(session.rate_tolerance, session.max_drop_fraction, session.stream_lost_s)
    live = source_items(sources[0] if sources else None, limits)
    steps += [Step(i.key, i.label, i.ok, i.detail, i.fix) for i in live]
    return {
        "source": name,
        "ok": all(step.ok is True for step in steps),
        "steps": [step.as_dict() for step in steps],
    }
