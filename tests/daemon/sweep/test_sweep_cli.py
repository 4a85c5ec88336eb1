"""``mocapbench rescore --where QUERY --sweep FILE``: the command as a user runs it, its errors
as one line, its progress on stderr, its summary (``--json``) and the rank-stability figures
against hand-computed ones."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from recorded_session import run_cli
from sweep_testing import SWEEP_TOML, Recorded, store_sessions

from mocapbench.daemon.storage import Database
from mocapbench.daemon.sweep import compare_rankings, ranking


def test_kendall_tau_and_moves_against_hand_computed_values() -> None:
    base = {"A": 0.99, "B": 0.98, "C": 0.97, "D": 0.96}
    same = {"A": 0.95, "B": 0.94, "C": 0.93, "D": 0.90}
    one_swap = {"A": 0.99, "B": 0.97, "C": 0.98, "D": 0.96}
    reversed_ = {"A": 0.1, "B": 0.2, "C": 0.3, "D": 0.4}
    assert ranking(base, True) == ["A", "B", "C", "D"]
    assert ranking(base, False) == ["D", "C", "B", "A"]
    assert compare_rankings(base, same, True) | {"shifts": None} == {
        "kendall_tau": 1.0,
        "moved": 0,
        "max_shift": 0,
        "shifts": None,
        "compared": 4,
    }
    swapped = compare_rankings(base, one_swap, True)
    # 6 pairs, 5 concordant and 1 discordant: (5 - 1) / 6
    assert swapped["kendall_tau"] == pytest.approx(4 / 6)
    assert (swapped["moved"], swapped["max_shift"]) == (2, 1)
    assert swapped["shifts"] == {"A": 0, "B": 1, "C": -1, "D": 0}
    flipped = compare_rankings(base, reversed_, True)
    assert flipped["kendall_tau"] == pytest.approx(-1.0)
    assert (flipped["moved"], flipped["max_shift"]) == (4, 3)
    # only the names both have are compared; one name is no ranking
    partial = compare_rankings(base, {"A": 1.0}, True)
    assert partial["kendall_tau"] is None and partial["compared"] == 1


def _one_line_error(args: list[str]) -> str:
    run = run_cli(*args, timeout=120)
    output = run.stdout + run.stderr
    assert run.returncode == 2, output
    assert "Traceback" not in output
    # the one error line (a first use may log the database's migration before it)
    (line,) = [line for line in run.stderr.splitlines() if line.startswith("error:")]
    return line


def test_bad_input_is_a_one_line_error(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    sweep = tmp_path / "sweep.toml"
    sweep.write_text("[sets.fast]\nlowpass_hz = 'quick'\n")
    good = tmp_path / "good.toml"
    good.write_text(SWEEP_TOML)
    assert "--where: unknown field 'colour'" in _one_line_error(
        ["rescore", "--where", "colour=red", "--sweep", str(good), "--url", url]
    )
    line = _one_line_error(["rescore", "--where", "id>=1", "--sweep", str(sweep), "--url", url])
    assert "set 'fast': lowpass_hz: 'quick' is not a valid value" in line
    assert "not both" in _one_line_error(
        ["rescore", "3", "--where", "id>=1", "--sweep", str(good), "--url", url]
    )
    assert "no session with a frames recording matches" in _one_line_error(
        ["rescore", "--where", "id>=1", "--sweep", str(good), "--url", url]
    )


def test_the_command_sweeps_shows_progress_and_sums_up(
    tmp_path: Path, recordings: list[Recorded]
) -> None:
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    db = Database.from_url(url)
    db.upgrade()
    ids = store_sessions(db, recordings)
    db.close()
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(SWEEP_TOML)
    args = ["rescore", "--where", "system=ART", "--sweep", str(sweep), "--json", "--url", url]
    first = run_cli(*args, "--workers", "2", timeout=300)
    assert first.returncode == 0, first.stderr
    summary = json.loads(first.stdout)
    art = [sid for sid, r in zip(ids, recordings, strict=True) if r.system == "ART"]
    assert (summary["sessions"], summary["tasks"], summary["added"]) == (len(art), 6, 6)
    assert "scoring" in first.stderr and "6/6" in first.stderr  # the progress bar
    stability = summary["stability"]
    assert stability["rank_by"] == "session"  # one system chosen: its sessions are ranked
    assert [s["name"] for s in stability["sets"]] == ["base", "lp8"]
    base = stability["sets"][0]["measures"]["pca_efficiency"]
    assert sorted(base["ranking"]) == sorted(f"session {sid}" for sid in art)
    assert base["kendall_tau"] == 1.0 and base["moved"] == 0  # the baseline against itself

    again = run_cli(*args, timeout=300)
    assert again.returncode == 0, again.stderr
    repeat = json.loads(again.stdout)
    assert (repeat["ran"], repeat["already_stored"], repeat["added"]) == (0, 6, 0)
    assert repeat["stability"] == stability  # read from the store, not from the run


def test_rescore_of_one_session_works_as_before(tmp_path: Path, recordings: list[Recorded]) -> None:
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    db = Database.from_url(url)
    db.upgrade()
    (session,) = store_sessions(db, recordings[:1])
    run = run_cli("rescore", str(session), "--param", "lowpass_hz=8", "--url", url, timeout=120)
    assert run.returncode == 0, run.stderr
    (score_set,) = db.session_detail(session)["score_sets"]
    assert f"score set {score_set['id']} added (origin rescore)" in run.stdout
    assert score_set["origin"] == "rescore" and score_set["params_hash"] is None
    assert score_set["parameters"]["lowpass_hz"] == 8.0
    db.close()
    assert "give a SESSION id" in _one_line_error(["rescore", "--url", url])
