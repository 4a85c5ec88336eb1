"""The one JSON coercer (motion/jsonable.py): every kind the project hands to JSON, and the
strict variant for documents with a format."""

from __future__ import annotations

import dataclasses
import datetime as dt
import enum
import json
from pathlib import Path

import numpy as np
import pytest

from mocapbench.motion.jsonable import json_default, to_jsonable


class Colour(enum.Enum):
    RED = "red"


class Level(enum.IntEnum):
    HIGH = 3


@dataclasses.dataclass
class Point:
    x: float
    tags: frozenset[str]


def test_every_kind_becomes_plain_json() -> None:
    value = {
        "when": dt.datetime(2026, 12, 21, 15, 4, 5, tzinfo=dt.UTC),
        "day": dt.date(2026, 12, 21),
        "path": Path("/data/sessions/000001"),
        "enum": Colour.RED,
        "int_enum": Level.HIGH,
        "array": np.array([[1.5, np.nan], [np.inf, -2.0]]),
        "scalar": np.float32(0.25),
        "records": np.array([(1, 2.5)], dtype=[("id", "<i4"), ("kmh", "<f8")]),
        "bytes": b"\x00\x01\x02",
        "point": Point(1.0, frozenset({"b", "a"})),
        "mixed_set": {3, "x"},
        7: (1, 2),
    }
    assert to_jsonable(value) == {
        "when": "2026-12-21T15:04:05+00:00",
        "day": "2026-12-21",
        "path": "/data/sessions/000001",
        "enum": "red",
        "int_enum": 3,
        "array": [[1.5, None], [None, -2.0]],
        "scalar": 0.25,
        "records": [{"id": 1, "kmh": 2.5}],
        "bytes": {"bytes": 3},
        "point": {"x": 1.0, "tags": ["a", "b"]},
        "mixed_set": [3, "x"],
        "7": [1, 2],
    }
    json.dumps(to_jsonable(value), allow_nan=False)  # nothing left that JSON cannot hold


def test_an_unknown_kind_is_text_leniently_and_an_error_strictly() -> None:
    assert to_jsonable({"o": complex(1, 2)}) == {"o": "(1+2j)"}
    with pytest.raises(TypeError, match="complex is not JSON serialisable"):
        json.dumps({"o": complex(1, 2)}, default=json_default)
    assert json.loads(json.dumps({"p": Path("a/b")}, default=json_default)) == {"p": "a/b"}
