"""ART-Human body descriptions: which DTrack joint id is which joint of which Skeleton.

A description is a TOML file (``config/bodies/art_human.toml`` ships with mocapbench): one
``[[joints]]`` table per joint with ``id`` (as sent on ``6dj`` lines), ``name``, ``parent``
(omitted for the root) and ``offset`` (metres, parent frame).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

from mocapbench.config import config_path
from mocapbench.motion import MocapbenchError, Skeleton

DEFAULT_BODY = "art_human"


class BodyDescriptionError(MocapbenchError):
    """A body description that cannot be read or does not describe a joint tree."""


@dataclass(frozen=True)
class BodyDescription:
    """A skeleton and, per skeleton joint, the DTrack joint id that carries it."""

    name: str
    skeleton: Skeleton
    joint_ids: tuple[int, ...]

    def __post_init__(self) -> None:
        if len(self.joint_ids) != self.skeleton.n_joints:
            raise BodyDescriptionError("one DTrack joint id is needed per skeleton joint")
        if len(set(self.joint_ids)) != len(self.joint_ids):
            raise BodyDescriptionError(f"body {self.name!r}: duplicate DTrack joint ids")

    @classmethod
    def from_skeleton(cls, skeleton: Skeleton, name: str = "skeleton") -> BodyDescription:
        """Joint ids in skeleton order (0, 1, ...), as the emulator numbers them."""
        return cls(name, skeleton, tuple(range(skeleton.n_joints)))

    @cached_property
    def index_of_id(self) -> dict[int, int]:
        """Skeleton joint index of each DTrack joint id."""
        return {joint_id: index for index, joint_id in enumerate(self.joint_ids)}


def body_for_skeleton(skeleton: Skeleton) -> BodyDescription:
    """The shipped ART-Human ids when ``skeleton`` has its joints, else ids in joint order."""
    shipped = load_body()
    if shipped.skeleton.same_structure(skeleton):
        return BodyDescription(shipped.name, skeleton, shipped.joint_ids)
    return BodyDescription.from_skeleton(skeleton)


def body_path(name_or_path: str | Path) -> Path:
    """A shipped description by name (``art_human``) or a TOML file by path."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        return path
    return config_path(f"bodies/{name_or_path}.toml")


def load_body(name_or_path: str | Path = DEFAULT_BODY) -> BodyDescription:
    path = body_path(name_or_path)
    try:
        document = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise BodyDescriptionError(f"no body description {str(name_or_path)!r} ({path})") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise BodyDescriptionError(f"{path}: {exc}") from None
    rows = document.get("joints")
    if not isinstance(rows, list) or not rows:
        raise BodyDescriptionError(f"{path}: no [[joints]] tables")
    edges = []
    ids = []
    try:
        for row in rows:
            ids.append(int(row["id"]))
            edges.append((str(row["name"]), row.get("parent"), row.get("offset", [0.0, 0.0, 0.0])))
        skeleton = Skeleton.from_edges(edges)
    except KeyError as exc:
        raise BodyDescriptionError(f"{path}: a joint table has no {exc}") from None
    except (TypeError, ValueError) as exc:
        raise BodyDescriptionError(f"{path}: {exc}") from None
    return BodyDescription(str(document.get("name", path.stem)), skeleton, tuple(ids))
