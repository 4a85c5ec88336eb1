"""Skeleton templates shaped like the native skeletons of the systems the walker imitates.

Every template is built in the canonical frame (metres, Z up) in a rest pose that is standing
upright facing +X with the arms hanging at the sides and every local rotation the identity, so a
bone's rest offset is also its direction in the world at rest. The walker relies on that: it
derives segment lengths from the offsets and orients each segment so its rest offset points where
the motion wants the bone to be.

Joint names follow the vendors' own naming (see README "Synthetic walker" for the sources and
what is unverified). ``gait_joints`` tells a consumer which joint is the pelvis, foot and toe of
each side without guessing from names.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from .errors import MocapbenchError
from .skeleton import Skeleton


class WalkerError(MocapbenchError, ValueError):
    """A walker request that cannot be met (unknown template or profile, bad schedule)."""


@dataclass(frozen=True)
class SideRoles:
    """The joints of one side, by what they are."""

    clavicle: str
    upper_arm: str
    forearm: str
    hand: str
    thigh: str
    shank: str
    foot: str
    toe: str


@dataclass(frozen=True)
class SkeletonRoles:
    """Which joint of a template plays which part in the gait model."""

    pelvis: str
    spine: tuple[str, ...]  # pelvis upwards, the last one carries the neck and clavicles
    neck: tuple[str, ...]  # may be empty (the head then sits on the last spine joint)
    head: str
    left: SideRoles
    right: SideRoles
    ground: str | None = None  # a floor-level root above the pelvis (Bandai's joint_Root)

    def side(self, name: str) -> SideRoles:
        return self.left if name == "left" else self.right


@dataclass(frozen=True)
class Template:
    """A named skeleton with its roles and the standing height of its root."""

    name: str
    skeleton: Skeleton
    roles: SkeletonRoles
    description: str


@dataclass(frozen=True)
class _Proportions:
    """Segment lengths (metres) of a standing adult; defaults are for about 1.75 m."""

    ankle_height: float = 0.08
    shank: float = 0.43
    thigh: float = 0.43
    hip_drop: float = 0.06  # pelvis joint above the hip joint centres
    hip_half_width: float = 0.09
    toe_forward: float = 0.13
    toe_down: float = 0.055
    toe_tip: tuple[float, float, float] = (0.055, 0.0, -0.012)
    spine: float = 0.44  # pelvis joint to the base of the neck
    neck: float = 0.10
    head_top: float = 0.18
    clavicle_lateral: float = 0.03
    shoulder_lateral: float = 0.15
    shoulder_drop: float = 0.02
    upper_arm: float = 0.29
    forearm: float = 0.25
    hand: float = 0.08

    def scaled(self, factor: float) -> _Proportions:
        lengths = {
            f.name: getattr(self, f.name) * factor for f in fields(self) if f.name != "toe_tip"
        }
        tip = (self.toe_tip[0] * factor, self.toe_tip[1] * factor, self.toe_tip[2] * factor)
        return replace(self, toe_tip=tip, **lengths)

    @property
    def pelvis_height(self) -> float:
        return self.ankle_height + self.shank + self.thigh + self.hip_drop


def _side_names(pattern: dict[str, str], side: str) -> SideRoles:
    return SideRoles(**{role: name.format(side=side) for role, name in pattern.items()})


def _build(
    roles: SkeletonRoles,
    body: _Proportions,
    *,
    order: str = "spine-arms-legs",
    end_effector_joints: dict[str, str] | None = None,
) -> Skeleton:
    """Rows of (name, parent, offset) in the canonical rest pose, then a Skeleton.

    ``end_effector_joints`` maps "head"/"left_hand"/... to names of real joints that stand for
    the tips (The Captury streams them as joints); otherwise the tips are BVH End Sites.
    """
    ee = end_effector_joints or {}
    rows: list[tuple[str, str | None, tuple[float, float, float]]] = []
    ends: list[tuple[str, tuple[float, float, float]]] = []
    if roles.ground is not None:
        rows.append((roles.ground, None, (0.0, 0.0, 0.0)))
        rows.append((roles.pelvis, roles.ground, (0.0, 0.0, body.pelvis_height)))
    else:
        rows.append((roles.pelvis, None, (0.0, 0.0, body.pelvis_height)))

    def tip(key: str, parent: str, offset: tuple[float, float, float]) -> None:
        if key in ee:
            rows.append((ee[key], parent, offset))
        else:
            ends.append((parent, offset))

    def trunk() -> None:
        # heights above the pelvis joint: spine joints evenly up to the neck base, then the neck
        n_spine, n_neck = len(roles.spine), len(roles.neck)
        heights = [body.spine * (i + 1) / (n_spine + 1) for i in range(n_spine)]
        heights += [body.spine + body.neck * k / n_neck for k in range(n_neck)]
        heights.append(body.spine + body.neck)
        parent, below = roles.pelvis, 0.0
        for name, height in zip((*roles.spine, *roles.neck, roles.head), heights, strict=True):
            rows.append((name, parent, (0.0, 0.0, height - below)))
            parent, below = name, height
        tip("head", roles.head, (0.0, 0.0, body.head_top))

    def arm(side: SideRoles, sign: float, key: str) -> None:
        top = roles.spine[-1]
        reach = body.spine / (len(roles.spine) + 1)  # from the top spine joint to the neck base
        rows.append((side.clavicle, top, (0.0, sign * body.clavicle_lateral, reach)))
        rows.append(
            (
                side.upper_arm,
                side.clavicle,
                (0.0, sign * body.shoulder_lateral, -body.shoulder_drop),
            )
        )
        rows.append((side.forearm, side.upper_arm, (0.0, 0.0, -body.upper_arm)))
        rows.append((side.hand, side.forearm, (0.0, 0.0, -body.forearm)))
        tip(f"{key}_hand", side.hand, (0.0, 0.0, -body.hand))

    def leg(side: SideRoles, sign: float, key: str, with_toe: bool = True) -> None:
        rows.append((side.thigh, roles.pelvis, (0.0, sign * body.hip_half_width, -body.hip_drop)))
        rows.append((side.shank, side.thigh, (0.0, 0.0, -body.thigh)))
        rows.append((side.foot, side.shank, (0.0, 0.0, -body.shank)))
        if with_toe:
            toe(side, key)

    def toe(side: SideRoles, key: str) -> None:
        rows.append((side.toe, side.foot, (body.toe_forward, 0.0, -body.toe_down)))
        tip(f"{key}_foot", side.toe, body.toe_tip)

    trunk()
    arm(roles.left, 1.0, "left")
    arm(roles.right, -1.0, "right")
    if order == "toes-last":  # OptiTrack Motive lists both toes after both legs
        leg(roles.left, 1.0, "left", with_toe=False)
        leg(roles.right, -1.0, "right", with_toe=False)
        toe(roles.left, "left")
        toe(roles.right, "right")
    else:
        leg(roles.left, 1.0, "left")
        leg(roles.right, -1.0, "right")
    skeleton = Skeleton.from_edges(rows)
    index = {n: i for i, n in enumerate(skeleton.names)}
    return Skeleton(
        skeleton.names,
        skeleton.parents,
        skeleton.offsets,
        tuple(index[p] for p, _ in ends),
        np.array([o for _, o in ends], dtype=np.float64).reshape(-1, 3),
    )


# -- the templates -------------------------------------------------------------------------

_VICON_SIDE = {
    "clavicle": "{side}Shoulder",
    "upper_arm": "{side}Arm",
    "forearm": "{side}ForeArm",
    "hand": "{side}Hand",
    "thigh": "{side}UpLeg",
    "shank": "{side}Leg",
    "foot": "{side}Foot",
    "toe": "{side}ToeBase",
}


def _vicon() -> Template:
    roles = SkeletonRoles(
        pelvis="Hips",
        spine=("Spine", "Spine1", "Spine2", "Spine3"),
        neck=("Neck", "Neck1"),
        head="Head",
        left=_side_names(_VICON_SIDE, "Left"),
        right=_side_names(_VICON_SIDE, "Right"),
    )
    body = _Proportions().scaled(1.78 / 1.75)
    return Template(
        "vicon",
        _build(roles, body),
        roles,
        "Vicon Shogun/Blade-style 24-joint skeleton (Hips, Spine..Spine3, LeftUpLeg, LeftToeBase)",
    )


def _optitrack() -> Template:
    side = {
        "clavicle": "{side}Shoulder",
        "upper_arm": "{side}UArm",
        "forearm": "{side}FArm",
        "hand": "{side}Hand",
        "thigh": "{side}Thigh",
        "shank": "{side}Shin",
        "foot": "{side}Foot",
        "toe": "{side}Toe",
    }
    roles = SkeletonRoles(
        pelvis="Hip",
        spine=("Ab", "Chest"),
        neck=("Neck",),
        head="Head",
        left=_side_names(side, "L"),
        right=_side_names(side, "R"),
    )
    return Template(
        "optitrack",
        _build(roles, _Proportions(), order="toes-last"),
        roles,
        "OptiTrack Motive 21-bone skeleton (Hip, Ab, Chest, LThigh, LShin, LFoot, LToe)",
    )


def _art() -> Template:
    side = {
        "clavicle": "shoulder_{side}",
        "upper_arm": "upper_arm_{side}",
        "forearm": "lower_arm_{side}",
        "hand": "hand_{side}",
        "thigh": "upper_leg_{side}",
        "shank": "lower_leg_{side}",
        "foot": "foot_{side}",
        "toe": "toe_{side}",
    }
    roles = SkeletonRoles(
        pelvis="pelvis",
        spine=("torso_lower", "torso_upper"),
        neck=(),
        head="head",
        left=_side_names(side, "left"),
        right=_side_names(side, "right"),
    )
    body = _Proportions().scaled(1.80 / 1.75)
    return Template(
        "art",
        _build(roles, body),
        roles,
        "A.R.T. ART-Human-style 20-joint model (6dj joint ids 0..19; names descriptive)",
    )


def _captury() -> Template:
    roles = SkeletonRoles(
        pelvis="Hips",
        spine=("Spine", "Spine1", "Spine2", "Spine3", "Spine4"),
        neck=("Neck",),
        head="Head",
        left=_side_names(_VICON_SIDE, "Left"),
        right=_side_names(_VICON_SIDE, "Right"),
    )
    body = _Proportions().scaled(1.72 / 1.75)
    ee = {
        "head": "HeadEE",
        "left_hand": "LeftHandEE",
        "right_hand": "RightHandEE",
        "left_foot": "LeftFootEE",
        "right_foot": "RightFootEE",
    }
    return Template(
        "captury",
        _build(roles, body, end_effector_joints=ee),
        roles,
        "The Captury 29-joint skeleton (Hips, Spine..Spine4, HeadEE, LeftToeBase, LeftFootEE)",
    )


def _bandai() -> Template:
    side = {
        "clavicle": "Shoulder_{side}",
        "upper_arm": "UpperArm_{side}",
        "forearm": "LowerArm_{side}",
        "hand": "Hand_{side}",
        "thigh": "UpperLeg_{side}",
        "shank": "LowerLeg_{side}",
        "foot": "Foot_{side}",
        "toe": "Toes_{side}",
    }
    roles = SkeletonRoles(
        pelvis="Hips",
        spine=("Spine", "Chest"),
        neck=("Neck",),
        head="Head",
        left=_side_names(side, "L"),
        right=_side_names(side, "R"),
        ground="joint_Root",
    )
    # Segment lengths of the Bandai Namco fixture skeleton (dataset-2 walk files, cm -> m);
    # its End Sites have zero offsets, so the tips coincide with their joints.
    ankle_height = 0.9331 - 0.0219 - 0.3908 - 0.4099
    toe_down = ankle_height - 0.030
    body = _Proportions(
        ankle_height=ankle_height,
        shank=0.4099,
        thigh=0.3908,
        hip_drop=0.0219,
        hip_half_width=0.0647,
        toe_forward=float(np.sqrt(0.1175**2 - toe_down**2)),
        toe_down=toe_down,
        toe_tip=(0.0, 0.0, 0.0),
        spine=0.1574 + 0.0898 + 0.1638,
        neck=0.0646,
        head_top=0.0,
        clavicle_lateral=0.0498,
        shoulder_lateral=0.0535,
        shoulder_drop=0.0,
        upper_arm=0.2433,
        forearm=0.2229,
        hand=0.0,
    )
    return Template(
        "bandai",
        _build_bandai(roles, body),
        roles,
        "Bandai Namco Research Motion Dataset 22-joint skeleton (joint_Root, Hips, Toes_L)",
    )


def _build_bandai(roles: SkeletonRoles, body: _Proportions) -> Skeleton:
    """The fixture's own spacing of the spine (Spine 15.7, Chest 9.0, Neck 16.4, Head 6.5 cm)."""
    generic = _build(roles, body)
    offsets = np.array(generic.offsets)
    spine_rows = {"Spine": 0.1574, "Chest": 0.0898, "Neck": 0.1638, "Head": 0.0646}
    for name, length in spine_rows.items():
        offsets[generic.index(name)] = (0.0, 0.0, length)
    for side in (roles.left, roles.right):
        j = generic.index(side.clavicle)
        offsets[j, 2] = 0.1299  # the fixture's shoulders sit 13 cm above the chest joint
    return Skeleton(
        generic.names,
        generic.parents,
        offsets,
        generic.end_site_parents,
        generic.end_site_offsets,
    )


_BUILDERS = {
    "vicon": _vicon,
    "art": _art,
    "optitrack": _optitrack,
    "captury": _captury,
    "bandai": _bandai,
}
_CACHE: dict[str, Template] = {}


def template(name: str) -> Template:
    """The template called ``name`` (see :func:`skeleton_names`)."""
    key = name.lower()
    if key not in _BUILDERS:
        raise WalkerError(f"unknown skeleton {name!r}; choose one of {', '.join(_BUILDERS)}")
    if key not in _CACHE:
        _CACHE[key] = _BUILDERS[key]()
    return _CACHE[key]


def skeleton_template(name: str) -> Skeleton:
    """The skeleton of template ``name``: "vicon", "art", "optitrack", "captury" or "bandai"."""
    return template(name).skeleton


def skeleton_names() -> list[str]:
    return list(_BUILDERS)


def template_for(skeleton: Skeleton) -> Template:
    """The template whose joint names and parents ``skeleton`` has (its offsets may differ)."""
    for name in _BUILDERS:
        candidate = template(name)
        if candidate.skeleton.same_structure(skeleton):
            return candidate
    raise WalkerError(
        "the walker animates only skeletons shaped like one of its templates "
        f"({', '.join(_BUILDERS)}): same joint names and parents, upright rest pose"
    )


def gait_joints(skeleton: str | Skeleton) -> dict[str, str]:
    """Names of the joints a gait-event detector needs: pelvis, and per side foot and toe."""
    roles = template(skeleton).roles if isinstance(skeleton, str) else template_for(skeleton).roles
    return {
        "pelvis": roles.pelvis,
        "left_foot": roles.left.foot,
        "left_toe": roles.left.toe,
        "right_foot": roles.right.foot,
        "right_toe": roles.right.toe,
    }
