"""The pre-flight check list: green, red with what to do, or unknown, from the API's JSON."""

from __future__ import annotations

from typing import Any

import pytest

from mocapbench.daemon.web.data import is_loopback
from mocapbench.daemon.web.preflight import (
    Limits,
    all_green,
    preflight,
    skeleton_from_json,
)
from mocapbench.motion.skeletons import skeleton_names, skeleton_template

#: what the station's hub reports when every coordinate check of its frames is green
GREEN_COORDINATES = [
    {"key": key, "label": label, "ok": True, "detail": "", "fix": ""}
    for key, label in (("up_axis", "Up axis"), ("units", "Units"), ("handedness", "Handedness"))
]


def source(skeleton: Any = "optitrack", **health: Any) -> dict[str, Any]:
    if isinstance(skeleton, str):
        template = skeleton_template(skeleton)
        skeleton = {"joints": list(template.names), "parents": list(template.parents)}
    return {
        "name": "natnet",
        "connected": True,
        "error": None,
        "skeleton": skeleton,
        "coordinates": GREEN_COORDINATES,
        "health": {
            "frames": 1000,
            "dropped": 2,
            "drop_fraction": 2 / 1002,
            "rate_hz": 119.0,
            "nominal_rate_hz": 120.0,
            "silent_s": 0.01,
        }
        | health,
    }


TREADMILL = {"driver": "modbus-tcp", "connected": True, "state": "stopped", "actual_kmh": 0.0}


def by_key(items: list[Any]) -> dict[str, Any]:
    return {item.key: item for item in items}


@pytest.mark.parametrize("name", skeleton_names())
def test_every_vendor_skeleton_is_all_green(name: str) -> None:
    items = preflight([source(name)], TREADMILL)
    assert all_green(items), [i for i in items if i.ok is not True]
    assert [i.key for i in items] == [
        "stream",
        "rate",
        "drops",
        "skeleton",
        "feet",
        "coordinates",
        "treadmill",
        "belt",
    ]
    assert "foot" in by_key(items)["feet"].detail.lower()


def test_no_source_and_no_stream_are_red_with_what_to_do() -> None:
    items = by_key(preflight([], TREADMILL))
    assert items["stream"].ok is False and "[source]" in items["stream"].fix
    assert items["rate"].ok is None and items["feet"].ok is None

    off = by_key(preflight([source() | {"connected": False}], TREADMILL))
    assert off["stream"].ok is False and "not connected" in off["stream"].detail
    assert "stream" in off["stream"].fix
    silent = by_key(preflight([source(silent_s=5.0)], TREADMILL))
    assert silent["stream"].ok is False and "silent for 5.0 s" in silent["stream"].detail
    assert silent["rate"].ok is None  # nothing to judge without a stream


def test_rate_and_drops_are_judged_against_the_session_limits() -> None:
    slow = by_key(preflight([source(rate_hz=90.0)], TREADMILL))
    assert slow["rate"].ok is False and "90.0 Hz of nominal 120 Hz" in slow["rate"].detail
    assert slow["rate"].fix
    tolerant = by_key(preflight([source(rate_hz=90.0)], TREADMILL, Limits(rate_tolerance=0.3)))
    assert tolerant["rate"].ok is True
    lossy = by_key(preflight([source(dropped=50, drop_fraction=50 / 1050)], TREADMILL))
    assert lossy["drops"].ok is False and "4.76%" in lossy["drops"].detail
    assert "network" in lossy["drops"].fix
    unknown = by_key(preflight([source(nominal_rate_hz=None)], TREADMILL))
    assert unknown["rate"].ok is None and "frame_rate_hz" in unknown["rate"].fix


def test_skeleton_missing_or_without_feet() -> None:
    none = by_key(preflight([source(skeleton=None)], TREADMILL))
    assert none["skeleton"].ok is False and "skeleton" in none["skeleton"].fix
    assert none["feet"].ok is None
    odd = {"joints": ["root", "a", "b"], "parents": [-1, 0, 1]}
    items = by_key(preflight([source(skeleton=odd)], TREADMILL))
    assert items["skeleton"].ok is True and "3 joints" in items["skeleton"].detail
    assert items["feet"].ok is False and "left foot" in items["feet"].detail
    assert "joint" in items["feet"].fix
    broken = by_key(preflight([source(skeleton={"joints": ["a"], "parents": []})], TREADMILL))
    assert broken["skeleton"].ok is False


def test_skeleton_from_json_takes_names_or_joints() -> None:
    skeleton = skeleton_from_json({"names": ["Hips", "LeftFoot"], "parents": [-1, 0]})
    assert skeleton.names == ("Hips", "LeftFoot") and skeleton.parents == (-1, 0)


@pytest.mark.parametrize(
    ("treadmill", "treadmill_ok", "belt_ok", "words"),
    [
        (None, False, None, "[treadmill]"),
        ({"driver": "sim", "connected": False, "state": "disconnected"}, False, None, "cable"),
        (TREADMILL | {"state": "running", "actual_kmh": 2.0}, True, False, "stop the belt"),
        (TREADMILL | {"state": "estop"}, True, False, "emergency stop"),
        (TREADMILL | {"state": "fault"}, True, False, "clear the fault"),
        (TREADMILL | {"state": "stopped", "actual_kmh": 2.07}, True, False, "stands still"),
    ],
)
def test_treadmill_items(
    treadmill: Any, treadmill_ok: bool, belt_ok: bool | None, words: str
) -> None:
    items = by_key(preflight([source()], treadmill))
    assert items["treadmill"].ok is treadmill_ok
    assert items["belt"].ok is belt_ok
    red = items["treadmill"] if treadmill_ok is False else items["belt"]
    assert words in red.fix.lower() or words in red.fix
    assert not all_green(list(items.values()))


@pytest.mark.parametrize(
    ("host", "loopback"),
    [
        ("127.0.0.1", True),
        ("127.8.9.10", True),
        ("::1", True),
        ("::ffff:127.0.0.1", True),
        ("192.168.1.20", False),
        ("10.0.0.1", False),
        ("::ffff:192.0.2.1", False),
        ("testclient", False),
        ("", False),
        (None, False),
    ],
)
def test_loopback(host: str | None, loopback: bool) -> None:
    assert is_loopback(host) is loopback


def test_a_red_coordinate_check_blocks_with_its_fix_unless_overridden() -> None:
    units = {
        "key": "units",
        "label": "Units",
        "ok": False,
        "detail": "the stream is in centimetres, mocapbench reads metres",
        "fix": "set the mocap software's streaming units to metres",
    }
    red = by_key(preflight([source() | {"coordinates": [*GREEN_COORDINATES, units]}], TREADMILL))
    item = red["coordinates"]
    assert item.ok is False and "Units: the stream is in centimetres" in item.detail
    assert item.fix == units["fix"]
    overridden = by_key(
        preflight(
            [source() | {"coordinates": [units]}], TREADMILL, Limits(coordinate_override=True)
        )
    )
    assert overridden["coordinates"].ok is None
    assert "coordinate_override" in overridden["coordinates"].detail
    unjudged = by_key(preflight([source() | {"coordinates": None}], TREADMILL))
    assert unjudged["coordinates"].ok is None
