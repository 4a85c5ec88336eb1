"""The one error family a user can cause; the CLI turns these into a message, never a traceback."""

from __future__ import annotations


class MocapbenchError(Exception):
    """Base class for errors caused by input or configuration (not by a bug)."""


class DataModelError(MocapbenchError, ValueError):
    """Arrays that do not fit together as a Skeleton, Take or Frame."""
