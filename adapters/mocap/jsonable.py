"""Decoded protocol objects as plain JSON types (``mocapbench decode``), shared by the vendor
wire decoders: dataclasses become dicts, numpy arrays lists (structured arrays: a dict per
record), sets sorted lists, bytes their length, NaN and infinities null (JSON has none)."""

from __future__ import annotations

import dataclasses
import enum
import math
from typing import Any

import numpy as np


def to_jsonable(value: Any) -> Any:
    """``value`` as nested dicts, lists, str, int, float, bool and None."""
    if isinstance(value, enum.Enum):
        return value.value if not isinstance(value, int) else int(value)
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, np.ndarray):
        if value.dtype.names:
            return [
                {name: to_jsonable(row[name]) for name in value.dtype.names}
                for row in value.reshape(-1)
            ]
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return to_jsonable(value.item())
    if isinstance(value, bytes | bytearray | memoryview):
        return {"bytes": len(value)}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, set | frozenset):
        return sorted(to_jsonable(v) for v in value)
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    return str(value)
