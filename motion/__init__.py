"""The data model and file formats: Skeleton, Take, Frame, forward kinematics, BVH."""

from ._version import SOFTWARE_VERSION
from .errors import DataModelError, DecodeError, MocapbenchError
from .kinematics import end_site_positions, forward_kinematics, local_rotations
from .skeleton import Skeleton
from .take import Frame, Take, TakeMeta

__all__ = [
    "SOFTWARE_VERSION",
    "DataModelError",
    "DecodeError",
    "Frame",
    "MocapbenchError",
    "Skeleton",
    "Take",
    "TakeMeta",
    "end_site_positions",
    "forward_kinematics",
    "local_rotations",
]
