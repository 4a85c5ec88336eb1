"""``--param key=value`` overrides of the scoring parameters, typed by the dataclass fields."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

from mocapbench.motion import MocapbenchError
from mocapbench.scoring.params import JointNames, ScoringParameters

_DEFAULTS = ScoringParameters()
#: the fields ``ScoringParameters.paper()`` sets (``method=paper`` applies them all)
PAPER_PRESET_FIELDS = ("method", "features", "entropy_reading", "canonical_frames")
_CHOICES = {
    "event_method": ("zeni", "oconnor"),
    "entropy_reading": ("pooled-joint-mm", "per-dimension", "fixed-width-mm", "paper-concatenated"),
    "features": ("rotations", "positions"),
    "method": ("ours", "paper"),
}


def _convert(key: str, text: str, default: Any) -> Any:
    if text.lower() in ("none", "null") and key in ("canonical_frames",):
        return None
    if isinstance(default, bool):
        if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
            raise MocapbenchError(f"--param {key}: expected true or false, not {text!r}")
        return text.lower() in ("true", "1", "yes")
    if isinstance(default, tuple):
        return tuple(float(v) for v in text.split(","))
    if isinstance(default, int) or default is None:
        return int(text)
    if isinstance(default, float):
        return float(text)
    return text


def parse_overrides(
    items: Sequence[str], base: ScoringParameters | None = None
) -> ScoringParameters:
    """``["lowpass_hz=8", "joints.left_foot=LAnkle"]`` -> parameters (``base`` elsewhere, the
    defaults unless given). The one parser of ``--param`` for score, compare and rescore."""
    base = base or _DEFAULTS
    changes: dict[str, Any] = {}
    joints: dict[str, str] = dataclasses.asdict(base.joints)
    fields = {f.name for f in dataclasses.fields(ScoringParameters)}
    joint_fields = {f.name for f in dataclasses.fields(JointNames)}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise MocapbenchError(f"--param {item!r}: expected KEY=VALUE")
        if key.startswith("joints."):
            name = key.removeprefix("joints.")
            if name not in joint_fields:
                raise MocapbenchError(
                    f"--param {key}: gait joints are {', '.join(sorted(joint_fields))}"
                )
            joints[name] = text
            continue
        if key not in fields or key == "joints":
            raise MocapbenchError(
                f"--param {key}: unknown scoring parameter; known: {', '.join(sorted(fields))}"
            )
        if key in _CHOICES and text not in _CHOICES[key]:
            raise MocapbenchError(f"--param {key}: choose one of {', '.join(_CHOICES[key])}")
        try:
            changes[key] = _convert(key, text, getattr(_DEFAULTS, key))
        except ValueError:
            raise MocapbenchError(f"--param {key}: {text!r} is not a valid value") from None
    changes["joints"] = JointNames(**joints)
    if changes.get("method") == "paper":  # the preset, then whatever else was asked for
        preset = ScoringParameters.paper()
        changes = {k: getattr(preset, k) for k in PAPER_PRESET_FIELDS} | changes
    try:
        return dataclasses.replace(base, **changes)
    except (TypeError, ValueError) as exc:
        raise MocapbenchError(f"--param: {exc}") from None


def parameters_from_dict(data: dict[str, Any]) -> ScoringParameters:
    """``ScoringParameters.as_dict()`` read back (e.g. from a stored score set)."""
    fields = {f.name for f in dataclasses.fields(ScoringParameters)}
    unknown = set(data) - fields
    if unknown:
        raise MocapbenchError(
            f"stored scoring parameters name unknown fields: {', '.join(sorted(unknown))} "
            "(written by a newer mocapbench?)"
        )
    values = dict(data)
    if isinstance(values.get("joints"), dict):
        values["joints"] = JointNames(**values["joints"])
    if isinstance(values.get("variance_thresholds"), list):
        values["variance_thresholds"] = tuple(values["variance_thresholds"])
    return ScoringParameters(**values)
