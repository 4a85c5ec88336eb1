"""Take (one subject over time, as arrays) and Frame (one instant from a live stream)."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ._version import SOFTWARE_VERSION
from .errors import DataModelError
from .kinematics import forward_kinematics, local_rotations
from .skeleton import Skeleton

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class TakeMeta:
    """Where a take came from. ``units``/``up`` are those of the source before conversion."""

    system: str = "unknown"
    source: str = ""
    rate_hz: float = 0.0
    units: str = "m"
    up: str = "z"
    software_version: str = SOFTWARE_VERSION
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Frame:
    """One instant of one subject as a live stream delivers it (global poses, canonical frame).

    ``host_time_ns`` is ``time.monotonic_ns()`` when the datagram arrived; ``source_time`` is
    the source's own timestamp in seconds. Occluded segments have ``valid`` False.
    """

    frame_number: int
    source_time: float
    host_time_ns: int
    position: FloatArray  # (J, 3)
    orientation: FloatArray  # (J, 4) scalar-last
    valid: BoolArray  # (J,)


@dataclass(frozen=True, eq=False)
class Take:
    """One subject over time, in metres, seconds and radians, canonical right-handed Z-up.

    ``frame`` keeps the source frame numbers: a gap is a dropped frame, never filled here.
    ``position``/``orientation`` are the measured global poses when the source sends them
    (live streams); otherwise they are derived by forward kinematics on demand.
    ``local_translation`` animates non-root joint offsets where the source has such channels.
    """

    skeleton: Skeleton
    time: FloatArray  # (T,)
    frame: IntArray  # (T,)
    root_position: FloatArray  # (T, 3)
    rotation: FloatArray  # (T, J, 4) local, scalar-last
    valid: BoolArray  # (T, J)
    meta: TakeMeta = field(default_factory=TakeMeta)
    position: FloatArray | None = None  # (T, J, 3) measured global positions
    orientation: FloatArray | None = None  # (T, J, 4) measured global rotations
    local_translation: FloatArray | None = None  # (T, J, 3)
    host_time_ns: IntArray | None = None  # (T,) receive times of live frames

    def __post_init__(self) -> None:
        n_frames, n_joints = len(self.time), self.skeleton.n_joints
        expected = {
            "frame": (n_frames,),
            "root_position": (n_frames, 3),
            "rotation": (n_frames, n_joints, 4),
            "valid": (n_frames, n_joints),
            "position": (n_frames, n_joints, 3),
            "orientation": (n_frames, n_joints, 4),
            "local_translation": (n_frames, n_joints, 3),
            "host_time_ns": (n_frames,),
        }
        for name, shape in expected.items():
            value = getattr(self, name)
            if value is not None and np.shape(value) != shape:
                raise DataModelError(f"Take.{name} must have shape {shape}, got {np.shape(value)}")
        if n_frames > 1 and np.any(np.diff(self.time) <= 0):
            raise DataModelError("Take.time must be strictly increasing")

    # -- sizes -----------------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        return len(self.time)

    @property
    def rate_hz(self) -> float:
        """The nominal rate from the metadata, else the median frame interval."""
        if self.meta.rate_hz > 0:
            return self.meta.rate_hz
        if self.n_frames < 2:
            return 0.0
        return float(1.0 / np.median(np.diff(self.time)))

    @property
    def dropped_frames(self) -> int:
        """Frames missing from the source numbering (gaps in ``frame``)."""
        if self.n_frames < 2:
            return 0
        gaps = np.diff(self.frame) - 1
        return int(gaps[gaps > 0].sum())

    # -- global poses ----------------------------------------------------------------------
    def global_poses(self) -> tuple[FloatArray, FloatArray]:
        """Global positions ``(T, J, 3)`` and rotations ``(T, J, 4)``: measured or by FK.

        Computed once per take (the take is frozen; callers must not modify the arrays)."""
        cached = self.__dict__.get("_global_poses")
        if cached is not None:
            return cached
        if self.position is not None and self.orientation is not None:
            poses = (self.position, self.orientation)
        else:
            positions, orientations = forward_kinematics(
                self.skeleton, self.root_position, self.rotation, self.local_translation
            )
            poses = (
                positions if self.position is None else self.position,
                orientations if self.orientation is None else self.orientation,
            )
        self.__dict__["_global_poses"] = poses  # frozen dataclass: a cache, not a field
        return poses

    def global_positions(self) -> FloatArray:
        return self.global_poses()[0]

    # -- conversions -----------------------------------------------------------------------
    @classmethod
    def from_frames(
        cls, skeleton: Skeleton, frames: Iterable[Frame], meta: TakeMeta | None = None
    ) -> Take:
        """A Take holding every value of ``frames`` (measured global poses are kept as sent)."""
        rows = list(frames)
        if not rows:
            raise DataModelError("no frames to build a take from")
        position = np.stack([f.position for f in rows]).astype(np.float64)
        orientation = np.stack([f.orientation for f in rows]).astype(np.float64)
        return cls(
            skeleton=skeleton,
            time=np.array([f.source_time for f in rows], dtype=np.float64),
            frame=np.array([f.frame_number for f in rows], dtype=np.int64),
            root_position=position[:, 0].copy(),
            rotation=local_rotations(skeleton, orientation),
            valid=np.stack([f.valid for f in rows]).astype(bool),
            meta=meta or TakeMeta(),
            position=position,
            orientation=orientation,
            host_time_ns=np.array([f.host_time_ns for f in rows], dtype=np.int64),
        )

    def frames(self) -> Iterator[Frame]:
        """The take as live Frames (global poses; host times where the take has them)."""
        positions, orientations = self.global_poses()
        for t in range(self.n_frames):
            yield Frame(
                frame_number=int(self.frame[t]),
                source_time=float(self.time[t]),
                host_time_ns=0 if self.host_time_ns is None else int(self.host_time_ns[t]),
                position=positions[t],
                orientation=orientations[t],
                valid=self.valid[t],
            )

    def slice(self, start: int, stop: int) -> Take:
        """Frames ``start:stop`` as a new take sharing the skeleton and metadata."""

        def cut(a: Any) -> Any:
            return None if a is None else a[start:stop]

        return replace(
            self,
            time=self.time[start:stop],
            frame=self.frame[start:stop],
            root_position=self.root_position[start:stop],
            rotation=self.rotation[start:stop],
            valid=self.valid[start:stop],
            position=cut(self.position),
            orientation=cut(self.orientation),
            local_translation=cut(self.local_translation),
            host_time_ns=cut(self.host_time_ns),
        )
