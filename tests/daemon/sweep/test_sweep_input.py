"""What a user types for a sweep: the --where selection and the sweep file, both checked
before anything runs, each error one line naming what is wrong."""

from __future__ import annotations

from pathlib import Path

import pytest

from mocapbench.daemon.storage.selection import Condition, parse_selection
from mocapbench.daemon.sweep import params_hash, parse_sweep, worker_url
from mocapbench.motion import MocapbenchError
from mocapbench.scoring.params import ScoringParameters


def test_conditions_joined_by_and() -> None:
    assert parse_selection("system=ART and state=done AND id>=3") == (
        Condition("system", "=", "ART"),
        Condition("state", "=", "done"),
        Condition("id", ">=", 3),
    )
    assert parse_selection("  subject != 'S 01'  and id<10") == (
        Condition("subject", "!=", "S 01"),
        Condition("id", "<", 10),
    )
    assert parse_selection('station="lab; DROP TABLE session"') == (
        Condition("station", "=", "lab; DROP TABLE session"),
    )


@pytest.mark.parametrize(
    ("query", "says"),
    [
        ("", "empty query"),
        ("colour=red", "unknown field 'colour'"),
        ("system", "expected FIELD OP VALUE"),
        ("system=ART and", "expected FIELD OP VALUE after system"),
        ("system=ART or id=1", "expected 'and'"),
        ("system>ART", "system takes = or !="),
        ("id=abc", "id is a whole number"),
        ("id=", "expected FIELD OP VALUE"),
        ("id=>3", "needs a value"),
        ("system=ART; DROP TABLE session", "needs quotes"),
        ("1=1", "unknown field '1'"),
        ("system='unclosed", "needs quotes"),
    ],
)
def test_a_bad_query_is_one_line_naming_the_fault(query: str, says: str) -> None:
    with pytest.raises(MocapbenchError) as error:
        parse_selection(query)
    message = str(error.value)
    assert says in message and "\n" not in message, message


def test_each_set_becomes_the_parameters_the_param_parser_makes() -> None:
    sweep = parse_sweep(
        """
        [sets.default]
        [sets.lp8]
        lowpass_hz = 8
        event_method = "oconnor"
        variance_thresholds = [0.9, 0.95]
        [sets.feet.joints]
        left_foot = "LeftAnkle"
        """
    )
    assert [s.name for s in sweep.sets] == ["default", "lp8", "feet"]
    assert sweep.baseline == "default"
    assert sweep.by_name("default").params == ScoringParameters()
    lp8 = sweep.by_name("lp8").params
    assert (lp8.lowpass_hz, lp8.event_method) == (8.0, "oconnor")
    assert lp8.variance_thresholds == (0.9, 0.95)
    assert sweep.by_name("feet").params.joints.left_foot == "LeftAnkle"


def test_the_hash_is_of_the_content_not_the_name_or_key_order() -> None:
    one = parse_sweep('[sets.a]\nlowpass_hz = 8\nevent_method = "oconnor"\n').sets[0]
    two = parse_sweep('[sets.b]\nevent_method = "oconnor"\nlowpass_hz = 8.0\n').sets[0]
    assert one.params_hash == two.params_hash
    assert one.params_hash != params_hash(ScoringParameters())
    assert len(one.params_hash) == 64 and int(one.params_hash, 16) >= 0


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("[sets.lp]\nlowpas_hz = 8\n", "set 'lp': lowpas_hz: unknown scoring parameter"),
        ("[sets.lp]\nlowpass_hz = 'fast'\n", "set 'lp': lowpass_hz: 'fast' is not a valid value"),
        ("[sets.ev]\nevent_method = 'guess'\n", "set 'ev': event_method: choose one of"),
        ("[sets.j.joints]\nnose = 'Head'\n", "set 'j': joints.nose: gait joints are"),
        ("[sets.a]\n[sets.b]\n", "sets 'a' and 'b' have the same parameters"),
        ("[sets.a]\nlowpass_hz = {x = 1}\n", "set 'a': lowpass_hz: expected a number"),
        ("baseline = 'zz'\n[sets.a]\n", "baseline 'zz' is not one of the sets"),
        ("lowpass_hz = 8\n", "unknown key(s) lowpass_hz"),
        ("", "no parameter set"),
        ("[sets.a\n", "not TOML"),
    ],
)
def test_a_bad_sweep_file_names_the_set_and_the_key(text: str, says: str) -> None:
    with pytest.raises(MocapbenchError) as error:
        parse_sweep(text, source="sweep.toml")
    message = str(error.value)
    assert message.startswith("sweep.toml: ") and says in message, message


def test_workers_get_an_absolute_database_url(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    assert worker_url("sqlite:///data/station.db") == f"sqlite:///{tmp_path}/data/station.db"
    assert (
        worker_url("postgresql://lab:secret@db.lab:5432/study")
        == "postgresql+psycopg://lab:secret@db.lab:5432/study"
    )
    with pytest.raises(MocapbenchError, match="not in-memory SQLite"):
        worker_url("sqlite://")
