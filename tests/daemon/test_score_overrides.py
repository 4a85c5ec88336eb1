"""``--param key=value`` parsing for ``rescore``, and stored parameters read back."""

from __future__ import annotations

import pytest

from mocapbench.daemon.score_overrides import parameters_from_dict, parse_overrides
from mocapbench.motion import MocapbenchError
from mocapbench.scoring.params import JointNames, ScoringParameters


def test_values_are_typed_by_the_parameter_fields() -> None:
    params = parse_overrides(
        [
            "lowpass_hz=8",
            "n_components=12",
            "event_method=oconnor",
            "canonical_frames=none",
            "variance_thresholds=0.8,0.95",
            "joints.left_foot=LAnkle",
        ]
    )
    assert params.lowpass_hz == 8.0 and isinstance(params.lowpass_hz, float)
    assert params.n_components == 12
    assert params.event_method == "oconnor"
    assert params.canonical_frames is None
    assert params.variance_thresholds == (0.8, 0.95)
    assert params.joints == JointNames(left_foot="LAnkle")
    assert parse_overrides([]) == ScoringParameters()


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("lowpass_hz", "expected KEY=VALUE"),
        ("no_such=1", "unknown scoring parameter"),
        ("lowpass_hz=fast", "not a valid value"),
        ("event_method=guess", "choose one of zeni, oconnor"),
        ("joints.nose=Head", "gait joints are"),
    ],
)
def test_bad_overrides_name_the_cause(item: str, message: str) -> None:
    with pytest.raises(MocapbenchError, match=message):
        parse_overrides([item])


def test_stored_parameters_read_back_equal() -> None:
    params = parse_overrides(["lowpass_hz=7.5", "joints.pelvis=Hips"])
    assert parameters_from_dict(params.as_dict()) == params
    with pytest.raises(MocapbenchError, match="unknown fields"):
        parameters_from_dict({**params.as_dict(), "from_the_future": 1})


def test_overrides_apply_over_a_base_and_keep_its_joints() -> None:
    base = ScoringParameters(event_method="oconnor", joints=JointNames(pelvis="Hips"))
    params = parse_overrides(["lowpass_hz=9", "joints.left_foot=LAnkle"], base=base)
    assert params.event_method == "oconnor" and params.lowpass_hz == 9.0
    assert params.joints == JointNames(pelvis="Hips", left_foot="LAnkle")
