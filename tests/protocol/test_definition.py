"""Measuring protocols as TOML: the shipped ones, and refusals that name the file and the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from mocapbench.protocol.definition import (
    MeasuringProtocol,
    ProtocolError,
    RampLimits,
    SettleRule,
    StageSpec,
    load_protocol,
    protocol_names,
)

GOOD = """
name = "lab"
description = "two stages"
[ramp]
accel_mps2 = 0.15
[defaults]
warmup_steps = 3
[defaults.settle]
tolerance_kmh = 0.1
[[stages]]
name = "slow"
speed_kmh = 3.0
steps = 50
[[stages]]
speed_kmh = 5.5
steps = 60
warmup_steps = 0
settle = { hold_s = 5.0 }
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "lab.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_the_paper_protocol_is_the_default_and_says_what_the_paper_says() -> None:
    assert {"paper", "short"} <= set(protocol_names())
    paper = load_protocol("paper")
    assert [(s.name, s.speed_kmh, s.steps) for s in paper.stages] == [
        ("4kmh", 4.0, 100),
        ("6kmh", 6.0, 100),
    ]
    assert all(s.warmup_steps == 4 and s.settle == SettleRule(0.15, 3.0) for s in paper.stages)
    assert paper.ramp == RampLimits(0.2)
    assert paper.total_steps == 200
    short = load_protocol("short")
    assert [(s.speed_kmh, s.steps) for s in short.stages] == [(4.0, 20), (6.0, 20)]


def test_defaults_apply_and_stages_override_them(tmp_path: Path) -> None:
    protocol = load_protocol(write(tmp_path, GOOD))
    slow, fast = protocol.stages
    assert slow == StageSpec("slow", 3.0, 50, 3, SettleRule(0.1, 3.0))
    assert fast == StageSpec("5.5kmh", 5.5, 60, 0, SettleRule(0.1, 5.0))
    assert protocol.ramp.accel_mps2 == 0.15
    assert protocol.source == str(tmp_path / "lab.toml")


def test_as_dict_is_a_snapshot_that_reads_back_equal() -> None:
    paper = load_protocol("paper")
    snapshot = paper.as_dict()
    assert snapshot["stages"][1] == {
        "name": "6kmh",
        "speed_kmh": 6.0,
        "steps": 100,
        "warmup_steps": 4,
        "settle": {"tolerance_kmh": 0.15, "hold_s": 3.0},
    }
    assert MeasuringProtocol.from_dict(snapshot) == paper


@pytest.mark.parametrize(
    ("change", "key"),
    [
        (("[ramp]", "[ramp]\njerk = 1"), "unknown key ramp.jerk"),
        (('name = "lab"', 'name = "lab"\nspeed = 4'), "unknown key speed"),
        (("steps = 50", "steps = 50\nstep = 3"), r"unknown key stages\[0\]\.step"),
        (("hold_s = 5.0", "hold_s = 5.0, tol = 1"), r"unknown key stages\[1\]\.settle\.tol"),
        (("steps = 50", "steps = 0"), r"stages\[0\]\.steps must be > 0"),
        (("steps = 60", "steps = -1"), r"stages\[1\]\.steps must be > 0"),
        (("steps = 50", "steps = 50.5"), r"stages\[0\]\.steps must be a whole number"),
        (("speed_kmh = 3.0", "speed_kmh = 0"), r"stages\[0\]\.speed_kmh must be > 0"),
        (("speed_kmh = 3.0", "speed_kmh = 25"), r"stages\[0\]\.speed_kmh must be > 0 and <= 20"),
        (("speed_kmh = 3.0", 'speed_kmh = "fast"'), r"stages\[0\]\.speed_kmh must be a number"),
        (("speed_kmh = 3.0\n", ""), r"stages\[0\]\.speed_kmh is missing"),
        (("warmup_steps = 0", "warmup_steps = -2"), r"stages\[1\]\.warmup_steps must be >= 0"),
        (("tolerance_kmh = 0.1", "tolerance_kmh = 0"), r"stages\[0\]\.settle\.tolerance_kmh"),
        (("accel_mps2 = 0.15", "accel_mps2 = -1"), r"ramp\.accel_mps2 must be > 0"),
        (('name = "slow"', 'name = "5.5kmh"'), r"stages\[1\]\.name '5\.5kmh' is used twice"),
    ],
)
def test_a_bad_protocol_is_refused_naming_the_file_and_the_key(
    tmp_path: Path, change: tuple[str, str], key: str
) -> None:
    old, new = change
    assert old in GOOD
    path = write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(ProtocolError, match=key) as caught:
        load_protocol(path)
    assert str(path) in str(caught.value)


def test_no_stages_bad_toml_and_unknown_names_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ProtocolError, match="at least one"):
        load_protocol(write(tmp_path, 'name = "x"\n'))
    with pytest.raises(ProtocolError, match="not valid TOML"):
        load_protocol(write(tmp_path, "[[stages]\n"))
    with pytest.raises(ProtocolError, match=r"no protocol 'nonesuch'.*paper"):
        load_protocol("nonesuch")


def test_speeds_and_ramps_are_checked_against_the_treadmill() -> None:
    paper = load_protocol("paper")
    paper.validate_for(max_kmh=8.0, max_accel_mps2=0.2)
    with pytest.raises(ProtocolError, match=r"paper\.toml: stages\[1\]\.speed_kmh = 6 .*cap of 5"):
        paper.validate_for(max_kmh=5.0, max_accel_mps2=1.0)
    with pytest.raises(ProtocolError, match=r"ramp\.accel_mps2 = 0\.2 .* limit of 0\.1"):
        paper.validate_for(max_kmh=8.0, max_accel_mps2=0.1)
    with pytest.raises(ProtocolError, match=r"cap of 5\.5"):
        load_protocol("paper", max_kmh=5.5)


def test_a_protocol_built_in_code_is_validated_too() -> None:
    with pytest.raises(ProtocolError, match="at least one stage"):
        MeasuringProtocol("empty", "", ())
    with pytest.raises(ProtocolError, match=r"protocol 'x': stages\[0\]\.steps must be > 0"):
        MeasuringProtocol("x", "", (StageSpec("a", 4.0, 0),))
