"""The one JSON coercer: any value the project hands to JSON as plain JSON types — decoded
protocol objects (``mocapbench decode``), API and bus documents, recording metadata.

Dataclasses become dicts, numpy arrays lists (structured arrays: a dict per record), sets
sorted lists, bytes their length, datetimes ISO 8601 text, paths text, enums their value, NaN
and infinities null (JSON has none); anything else its ``str``."""

from __future__ import annotations

import dataclasses
import datetime as dt
import enum
import math
from pathlib import Path
from typing import Any

import numpy as np


def to_jsonable(value: Any) -> Any:
    """``value`` as nested dicts, lists, str, int, float, bool and None."""
    return _convert(value, strict=False)


def json_default(value: Any) -> Any:
    """``json.dumps(..., default=json_default)`` for documents with a format (bus messages,
    recording metadata): the same conversions, but a value of no known kind is a
    ``TypeError``, not its text, so a wrong value never goes out unnoticed."""
    return _convert(value, strict=True)


def _convert(value: Any, *, strict: bool) -> Any:
    if isinstance(value, enum.Enum):
        return value.value if not isinstance(value, int) else int(value)
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, np.ndarray):
        if value.dtype.names:
            return [
                {name: _convert(row[name], strict=strict) for name in value.dtype.names}
                for row in value.reshape(-1)
            ]
        return _convert(value.tolist(), strict=strict)
    if isinstance(value, np.generic):
        return _convert(value.item(), strict=strict)
    if isinstance(value, dt.datetime | dt.date):
        return value.isoformat()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, bytes | bytearray | memoryview):
        return {"bytes": len(value)}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            f.name: _convert(getattr(value, f.name), strict=strict)
            for f in dataclasses.fields(value)
        }
    if isinstance(value, dict):
        return {str(k): _convert(v, strict=strict) for k, v in value.items()}
    if isinstance(value, set | frozenset):
        return sorted(
            (_convert(v, strict=strict) for v in value), key=lambda v: (type(v).__name__, str(v))
        )
    if isinstance(value, list | tuple):
        return [_convert(v, strict=strict) for v in value]
    if strict:
        raise TypeError(f"{type(value).__name__} is not JSON serialisable")
    return str(value)
