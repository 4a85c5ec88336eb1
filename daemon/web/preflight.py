"""The pre-flight check list of the guided session: what the operator sees before the belt moves.

Pure functions of the API's JSON (``GET /api/v1/sources`` and ``GET /api/v1/treadmill``), so the
same list is shown whether the page renders it or polls it. Every item is green (``ok`` True),
red (False) or not yet known (None), and a red item says what to do about it. The session
engine runs its own checks when the session starts (CHECKING); this list is the operator's
view before that, and the engine's verdict is shown beside it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from mocapbench.motion import MocapbenchError, Skeleton
from mocapbench.scoring.joints import JointsNotFound, find_gait_joints

#: a belt reading at most this fast stands still (the drive may report "stopped" while it coasts)
STILL_KMH = 0.05


@dataclass(frozen=True)
class CheckItem:
    key: str
    label: str
    ok: bool | None  # None: not known yet
    detail: str
    fix: str = ""  # what to do about a red item

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Limits:
    """The session's thresholds (``[session]`` of the lab profile)."""

    rate_tolerance: float = 0.05
    max_drop_fraction: float = 0.01
    stream_lost_s: float = 1.0
    #: a red coordinate check does not block ([session] coordinate_override; journaled)
    coordinate_override: bool = False


def skeleton_from_json(data: Mapping[str, Any]) -> Skeleton:
    """A Skeleton from the API's source summary (``joints`` and ``parents``; offsets left
    out) or a whole skeleton document."""
    names = data.get("names") or data.get("joints")
    if not names or len(data.get("parents") or ()) != len(names):
        raise MocapbenchError("the skeleton description has no joint names or parents")
    return Skeleton.from_dict({**data, "names": names})


def _num(value: Any) -> float | None:
    return float(value) if isinstance(value, int | float) else None


def source_items(source: Mapping[str, Any] | None, limits: Limits) -> list[CheckItem]:
    """Stream present, rate, drops, skeleton recognised, feet found: the stream health the
    API reports (the source's own computation, which the session engine's checks use too:
    rate on the source's clock, drops from its frame numbers)."""
    if source is None:
        reason = "the daemon has no mocap source configured"
        fix = "set [source] in the lab profile and restart mocapbench serve"
        return [
            CheckItem("stream", "Stream present", False, reason, fix),
            CheckItem("rate", "Frame rate", None, "no stream"),
            CheckItem("drops", "Dropped frames", None, "no stream"),
            CheckItem("skeleton", "Skeleton recognised", None, "no stream"),
            CheckItem("feet", "Feet found", None, "no skeleton"),
        ]
    name = str(source.get("name") or "source")
    health = source.get("health") or {}
    frames = int(health.get("frames") or 0)
    rate = _num(health.get("rate_hz")) or 0.0
    silent = _num(health.get("silent_s"))
    connected = bool(source.get("connected"))
    present = (
        connected and frames > 0 and rate > 0 and (silent is None or silent < limits.stream_lost_s)
    )
    if present:
        stream = CheckItem("stream", "Stream present", True, f"{name}: {frames} frames received")
    elif not connected:
        stream = CheckItem(
            "stream",
            "Stream present",
            False,
            f"{name}: not connected",
            "start streaming in the mocap software and check the network address in the lab "
            "profile ([source] options)",
        )
    else:
        quiet = f", silent for {silent:.1f} s" if silent is not None else ""
        stream = CheckItem(
            "stream",
            "Stream present",
            False,
            f"{name}: connected, {frames} frames{quiet}",
            "the mocap software is not sending: start its live stream (and check that the "
            "subject is inside the capture volume)",
        )
    items = [stream]

    nominal = _num(health.get("nominal_rate_hz")) or _num(source.get("rate_hz"))
    if not present:
        items.append(CheckItem("rate", "Frame rate", None, "no stream"))
    elif not nominal:
        items.append(
            CheckItem(
                "rate",
                "Frame rate",
                None,
                f"{rate:.1f} Hz (nominal rate unknown)",
                "set frame_rate_hz in [system] of the lab profile",
            )
        )
    else:
        off = abs(rate / nominal - 1.0)
        ok = off <= limits.rate_tolerance
        items.append(
            CheckItem(
                "rate",
                "Frame rate",
                ok,
                f"{rate:.1f} Hz of nominal {nominal:g} Hz ({off:.0%} off, "
                f"tolerance {limits.rate_tolerance:.0%})",
                ""
                if ok
                else "the stream is slower or faster than the system's rate: check the "
                "frame rate set in the mocap software and the network load",
            )
        )

    dropped = int(health.get("dropped") or 0)
    expected = frames + dropped
    fraction = _num(health.get("drop_fraction"))
    if fraction is None:
        fraction = dropped / expected if expected else 0.0
    if not present:
        items.append(CheckItem("drops", "Dropped frames", None, "no stream"))
    else:
        ok = fraction < limits.max_drop_fraction
        items.append(
            CheckItem(
                "drops",
                "Dropped frames",
                ok,
                f"{dropped} dropped ({fraction:.2%}, limit {limits.max_drop_fraction:.0%})",
                ""
                if ok
                else "frames are lost on the way: use a wired link, a dedicated network "
                "card, and check the mocap PC's load",
            )
        )

    skeleton_data = source.get("skeleton")
    if not skeleton_data:
        items.append(
            CheckItem(
                "skeleton",
                "Skeleton recognised",
                False,
                "no skeleton description from the source",
                "create (or calibrate) the subject's skeleton in the mocap software and stream it",
            )
        )
        items.append(CheckItem("feet", "Feet found", None, "no skeleton"))
        return items
    try:
        skeleton = skeleton_from_json(skeleton_data)
    except MocapbenchError as exc:
        items.append(
            CheckItem(
                "skeleton",
                "Skeleton recognised",
                False,
                str(exc),
                "the mocap software streams no usable skeleton description",
            )
        )
        items.append(CheckItem("feet", "Feet found", None, "no skeleton"))
        return items
    items.append(
        CheckItem(
            "skeleton",
            "Skeleton recognised",
            True,
            f"{skeleton.n_joints} joints, root {skeleton.names[0]}",
        )
    )
    try:
        gait = find_gait_joints(skeleton)
    except JointsNotFound as exc:
        items.append(
            CheckItem(
                "feet",
                "Feet found",
                False,
                str(exc),
                "the skeleton's joint names are not recognised: name the feet in the scoring "
                "parameters (joint overrides) or use the vendor's standard skeleton",
            )
        )
    else:
        names = gait.names(skeleton)
        feet = ", ".join(f"{side} {names[f'{side}_foot']}" for side in ("left", "right"))
        items.append(CheckItem("feet", "Feet found", True, feet))
    items.append(coordinates_item(source.get("coordinates"), limits))
    return items


def coordinates_item(checks: Sequence[Mapping[str, Any]] | None, limits: Limits) -> CheckItem:
    """One item for the coordinate and anatomy checks (protocol/sanity.py) of the newest
    frames: the first red one with its fix, the others counted."""
    key, label = "coordinates", "Axes, units and anatomy"
    if checks is None:
        return CheckItem(key, label, None, "judged on the first seconds of frames")
    red = [c for c in checks if c.get("ok") is False]
    if not red:
        names = ", ".join(str(c.get("label", "")).lower() for c in checks)
        return CheckItem(key, label, True, names)
    first = red[0]
    more = f" (and {len(red) - 1} more)" if len(red) > 1 else ""
    detail = f"{first.get('label')}: {first.get('detail')}{more}"
    if limits.coordinate_override:
        return CheckItem(key, label, None, f"overridden by [session] coordinate_override: {detail}")
    return CheckItem(key, label, False, detail, str(first.get("fix") or ""))


def treadmill_items(treadmill: Mapping[str, Any] | None) -> list[CheckItem]:
    """Treadmill connected, and its belt stopped."""
    if treadmill is None:
        return [
            CheckItem(
                "treadmill",
                "Treadmill connected",
                False,
                "the daemon has no treadmill",
                "set [treadmill] in the lab profile and restart mocapbench serve",
            ),
            CheckItem("belt", "Belt stopped", None, "no treadmill"),
        ]
    driver = str(treadmill.get("driver") or "treadmill")
    state = str(treadmill.get("state") or "unknown")
    actual = _num(treadmill.get("actual_kmh"))
    if state in ("unknown", "disconnected", "") or treadmill.get("connected") is False:
        return [
            CheckItem(
                "treadmill",
                "Treadmill connected",
                False,
                f"{driver}: no answer ({state})",
                "switch the belt controller on and check its cable and the [treadmill] "
                "connection of the lab profile",
            ),
            CheckItem("belt", "Belt stopped", None, "treadmill not connected"),
        ]
    items = [CheckItem("treadmill", "Treadmill connected", True, f"{driver}: {state}")]
    speed = f", {actual:.2f} km/h" if actual is not None else ""
    if state == "stopped" and actual is not None and abs(actual) > STILL_KMH:
        items.append(
            CheckItem(
                "belt",
                "Belt stopped",
                False,
                f"stopped, but the belt still moves{speed}",
                "wait until the belt stands still",
            )
        )
    elif state == "stopped":
        items.append(CheckItem("belt", "Belt stopped", True, f"stopped{speed}"))
    elif state in ("fault", "estop"):
        items.append(
            CheckItem(
                "belt",
                "Belt stopped",
                False,
                f"the belt is held: {state}{speed}",
                "clear the fault or release the emergency stop on the treadmill, then reset it "
                "at the controller",
            )
        )
    else:
        items.append(
            CheckItem(
                "belt",
                "Belt stopped",
                False,
                f"the belt is {state}{speed}",
                "stop the belt (Stop button or the treadmill's own control) before a session",
            )
        )
    return items


def preflight(
    sources: Sequence[Mapping[str, Any]],
    treadmill: Mapping[str, Any] | None,
    limits: Limits | None = None,
) -> list[CheckItem]:
    """The whole check list: the first source's items, then the treadmill's."""
    limits = limits or Limits()
    source = sources[0] if sources else None
    return [*source_items(source, limits), *treadmill_items(treadmill)]


def all_green(items: Sequence[CheckItem]) -> bool:
    return all(item.ok is True for item in items)
