"""The one error family a user can cause; the CLI turns these into a message, never a traceback."""

from __future__ import annotations


class MocapbenchError(Exception):
    """Base class for errors caused by input or configuration (not by a bug)."""


class DataModelError(MocapbenchError, ValueError):
    """Arrays that do not fit together as a Skeleton, Take or Frame."""


class DecodeError(MocapbenchError, ValueError):
    """Bytes from a wire or a file that do not decode as their format says; every vendor
    codec's error derives from it, so a caller can count a malformed datagram of any source."""
