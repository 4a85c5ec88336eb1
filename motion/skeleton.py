"""Skeleton: joint names, parents (root first, parents before children) and rest offsets."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import DataModelError

#: a body's two sides, as steps, joints and scores name them
Side = Literal["left", "right"]
SIDES: tuple[Side, Side] = ("left", "right")

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Skeleton:
    """A joint hierarchy in the canonical frame (metres, right-handed, Z up).

    ``parents[j]`` is the index of the parent of joint ``j`` (``-1`` for the root, which is
    joint 0); every parent comes before its children, so a single forward pass visits parents
    first. ``offsets[j]`` is the rest translation of joint ``j`` in its parent's frame.
    ``end_sites`` are BVH-style leaf points (e.g. the tip of the toes): an index of the joint
    they hang from and an offset in that joint's frame; they carry no channels.
    """

    names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: FloatArray
    end_site_parents: tuple[int, ...] = ()
    end_site_offsets: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))

    def __post_init__(self) -> None:
        offsets = np.asarray(self.offsets, dtype=np.float64)
        end_offsets = np.asarray(self.end_site_offsets, dtype=np.float64).reshape(-1, 3)
        object.__setattr__(self, "offsets", offsets)
        object.__setattr__(self, "end_site_offsets", end_offsets)
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "parents", tuple(int(p) for p in self.parents))
        object.__setattr__(self, "end_site_parents", tuple(int(p) for p in self.end_site_parents))
        self._validate()
        offsets.setflags(write=False)
        end_offsets.setflags(write=False)

    def _validate(self) -> None:
        n = len(self.names)
        if n == 0:
            raise DataModelError("a skeleton needs at least one joint")
        if len(self.parents) != n:
            raise DataModelError(f"{n} joint names but {len(self.parents)} parent indices")
        if self.offsets.shape != (n, 3):
            raise DataModelError(f"offsets must have shape ({n}, 3), got {self.offsets.shape}")
        if self.parents[0] != -1:
            raise DataModelError("joint 0 must be the root (parent -1)")
        for j, p in enumerate(self.parents[1:], start=1):
            if not 0 <= p < j:
                raise DataModelError(
                    f"joint {self.names[j]!r} has parent index {p}; parents must come first"
                )
        seen: set[str] = set()
        for name in self.names:
            if name in seen:
                raise DataModelError(f"duplicate joint name {name!r}")
            seen.add(name)
        if len(self.end_site_parents) != len(self.end_site_offsets):
            raise DataModelError("end_site_parents and end_site_offsets differ in length")
        if any(not 0 <= p < n for p in self.end_site_parents):
            raise DataModelError("an end site hangs from a joint that does not exist")

    @classmethod
    def from_edges(
        cls,
        joints: Sequence[tuple[str, str | None, ArrayLike]],
    ) -> Skeleton:
        """Build from ``(name, parent_name or None, offset)`` rows, parents listed first."""
        index: dict[str, int] = {}
        names: list[str] = []
        parents: list[int] = []
        offsets: list[FloatArray] = []
        for name, parent, offset in joints:
            if parent is not None and parent not in index:
                raise DataModelError(f"parent {parent!r} of {name!r} is not defined before it")
            index[name] = len(names)
            names.append(name)
            parents.append(-1 if parent is None else index[parent])
            offsets.append(np.asarray(offset, dtype=np.float64))
        return cls(tuple(names), tuple(parents), np.array(offsets).reshape(-1, 3))

    @property
    def n_joints(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        """Index of the joint called ``name`` (KeyError with the known names otherwise)."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no joint {name!r}; joints are {', '.join(self.names)}") from None

    def children(self, joint: int) -> list[int]:
        return [j for j, p in enumerate(self.parents) if p == joint]

    def chain(self, joint: int) -> list[int]:
        """Indices from the root down to ``joint`` (inclusive)."""
        path = [joint]
        while self.parents[path[-1]] >= 0:
            path.append(self.parents[path[-1]])
        return path[::-1]

    def to_dict(self) -> dict[str, Any]:
        """The skeleton as JSON-ready lists (floats survive JSON exactly: repr round-trips);
        the one serialised form (frames files, the frame bus, the API)."""
        return {
            "names": list(self.names),
            "parents": list(self.parents),
            "offsets": self.offsets.tolist(),
            "end_site_parents": list(self.end_site_parents),
            "end_site_offsets": self.end_site_offsets.tolist(),
        }

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> Skeleton:
        """The inverse of :meth:`to_dict`; offsets and end sites may be left out (zeros,
        none). A document without names and matching parents is a DataModelError."""
        try:
            names = tuple(str(n) for n in doc.get("names") or ())
            parents = tuple(int(p) for p in doc.get("parents") or ())
            end_parents = tuple(int(p) for p in doc.get("end_site_parents") or ())
            offsets = doc.get("offsets")
            end_offsets = doc.get("end_site_offsets")
            return cls(
                names=names,
                parents=parents,
                offsets=np.asarray(
                    np.zeros((len(names), 3)) if offsets is None else offsets, dtype=np.float64
                ).reshape(-1, 3),
                end_site_parents=end_parents,
                end_site_offsets=np.asarray(
                    np.zeros((len(end_parents), 3)) if end_offsets is None else end_offsets,
                    dtype=np.float64,
                ).reshape(-1, 3),
            )
        except (TypeError, ValueError, AttributeError) as exc:
            if isinstance(exc, DataModelError):
                raise
            raise DataModelError(f"not a skeleton document: {exc}") from None

    def same_structure(self, other: Skeleton) -> bool:
        """Same joint names in the same order with the same parents (offsets may differ)."""
        return self.names == other.names and self.parents == other.parents

    def scaled(self, factor: float) -> Skeleton:
        return Skeleton(
            self.names,
            self.parents,
            self.offsets * factor,
            self.end_site_parents,
            self.end_site_offsets * factor,
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Skeleton):
            return NotImplemented
        return (
            self.same_structure(other)
            and self.end_site_parents == other.end_site_parents
            and np.array_equal(self.offsets, other.offsets)
            and np.array_equal(self.end_site_offsets, other.end_site_offsets)
        )

    def __hash__(self) -> int:
        return hash((self.names, self.parents))
