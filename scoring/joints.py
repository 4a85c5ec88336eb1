"""Find the pelvis, feet and toes of a skeleton by name, across the common naming conventions.

Names are split into words (separators and camelCase: ``LeftToeBase`` -> left, toe, base;
``Foot_L`` -> foot, l; ``LFoot`` -> l, foot; ``mixamorig:LeftFoot`` -> left, foot), then a side
(``left``/``l``, ``right``/``r``) and a body part are recognised. Covered: Vicon (``LFoot``,
``LToes``, ``Pelvis``), OptiTrack Motive (``Hip``, ``LFoot``, ``LToe``), Captury and CMU/Mixamo
(``Hips``, ``LeftFoot``, ``LeftToeBase``), SMPL (``L_Ankle`` is the foot, ``L_Foot`` the toe),
ART-Human style (``left_foot``), and the Bandai fixtures (``Hips``, ``Foot_L``, ``Toes_L``).
When a side has no toe joint, the End Site below its foot is used as the toe.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from mocapbench.motion import MocapbenchError, Skeleton

from .params import JointNames

_WORDS = re.compile(r"[A-Z]+(?=[A-Z][a-z])|[A-Z]?[a-z]+|[A-Z]+|\d+")
_LEFT, _RIGHT = {"left", "l", "lft"}, {"right", "r", "rt", "rgt"}
_TOE = {"toe", "toes", "toebase", "ball", "forefoot"}
_FOOT = {"foot", "ankle", "talus"}
_PELVIS = ("pelvis", "hips", "hip", "sacrum", "waist")


class JointsNotFound(MocapbenchError):
    """The skeleton lacks a joint the step detector needs."""


@dataclass(frozen=True)
class GaitJoints:
    """Indices of the joints used for gait events; a toe may be an end site (``toe_is_end``)."""

    pelvis: int
    foot: dict[str, int]
    toe: dict[str, int]
    toe_is_end: dict[str, bool]

    def names(self, skeleton: Skeleton) -> dict[str, str]:
        out = {"pelvis": skeleton.names[self.pelvis]}
        for side in ("left", "right"):
            out[f"{side}_foot"] = skeleton.names[self.foot[side]]
            toe = self.toe[side]
            out[f"{side}_toe"] = (
                f"End Site of {skeleton.names[skeleton.end_site_parents[toe]]}"
                if self.toe_is_end[side]
                else skeleton.names[toe]
            )
        return out


def name_words(name: str) -> list[str]:
    """``"mixamorig:LeftToeBase"`` -> ``["left", "toe", "base"]``."""
    return [w.lower() for w in _WORDS.findall(name.rsplit(":", 1)[-1])]


def _side(words: list[str]) -> str | None:
    if any(w in _LEFT for w in words):
        return "left"
    if any(w in _RIGHT for w in words):
        return "right"
    return None


def _part(words: list[str]) -> str | None:
    joined = "".join(words)
    if any(w in _TOE for w in words) or "toe" in joined:
        return "toe"
    if any(w in _FOOT for w in words):
        return "ankle" if "ankle" in words else "foot"
    return None


def find_gait_joints(skeleton: Skeleton, overrides: JointNames | None = None) -> GaitJoints:
    """Pelvis, feet and toes of ``skeleton``; ``overrides`` name any of them explicitly."""
    overrides = overrides or JointNames()
    candidates: dict[tuple[str, str], list[int]] = {}
    for j, name in enumerate(skeleton.names):
        words = name_words(name)
        side, part = _side(words), _part(words)
        if side and part:
            candidates.setdefault((side, part), []).append(j)

    def pick(side: str, part: str) -> int | None:
        found = candidates.get((side, part), [])
        return min(found, key=lambda j: len(skeleton.names[j])) if found else None

    foot: dict[str, int] = {}
    toe: dict[str, int] = {}
    toe_is_end: dict[str, bool] = {}
    for side in ("left", "right"):
        ankle, plain_foot, toe_joint = pick(side, "ankle"), pick(side, "foot"), pick(side, "toe")
        if ankle is not None and plain_foot is not None and toe_joint is None:
            toe_joint, plain_foot = plain_foot, ankle  # SMPL: Ankle is the foot, Foot the toe
        foot_joint = plain_foot if plain_foot is not None else ankle
        override_foot = getattr(overrides, f"{side}_foot")
        override_toe = getattr(overrides, f"{side}_toe")
        foot_joint = _named(skeleton, override_foot) if override_foot else foot_joint
        toe_joint = _named(skeleton, override_toe) if override_toe else toe_joint
        if foot_joint is None:
            raise JointsNotFound(_missing(skeleton, f"a {side} foot or ankle joint"))
        if toe_joint is None:
            ends = [e for e, p in enumerate(skeleton.end_site_parents) if p == foot_joint]
            if not ends:
                raise JointsNotFound(_missing(skeleton, f"a {side} toe joint (or an End Site)"))
            toe[side], toe_is_end[side] = ends[0], True
        else:
            toe[side], toe_is_end[side] = toe_joint, False
        foot[side] = foot_joint
    pelvis = _named(skeleton, overrides.pelvis) if overrides.pelvis else _find_pelvis(skeleton)
    return GaitJoints(pelvis, foot, toe, toe_is_end)


def _named(skeleton: Skeleton, name: str) -> int:
    try:
        return skeleton.index(name)
    except KeyError as exc:
        raise JointsNotFound(str(exc.args[0])) from None


def _find_pelvis(skeleton: Skeleton) -> int:
    for wanted in _PELVIS:
        for j, name in enumerate(skeleton.names):
            if wanted in name_words(name) and _side(name_words(name)) is None:
                return j
    return 0  # the root joint stands in for the pelvis


def _missing(skeleton: Skeleton, what: str) -> str:
    return (
        f"no {what} found by name; joints are: {', '.join(skeleton.names)}. "
        "Name them with --joint (e.g. --joint left_foot=MyLeftAnkle)."
    )
