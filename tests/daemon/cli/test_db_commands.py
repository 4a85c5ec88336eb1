"""``mocapbench db upgrade|status`` and ``mocapbench results`` as a user runs them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from storage_testing import BACKENDS, database_url
from typer.testing import CliRunner

from mocapbench.daemon.storage import Database, MocapSystemInfo, ScoreRow

PARAMS = {"event_method": "zeni"}
#: the newest migration shipped, read from the folder's file names (NNNN_what.py)
MIGRATIONS = Path(__file__).parents[3] / "daemon" / "storage" / "migrations" / "versions"
HEAD = max(p.name[:4] for p in MIGRATIONS.glob("[0-9][0-9][0-9][0-9]_*.py"))


def run_cli(
    *args: str, cwd: Path | None = None, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", "from mocapbench.daemon.cli import main; main()", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        env={**os.environ, **(env or {})},
        timeout=120,
    )


def invoke(*args: str) -> str:
    """In process (fast); the subprocess tests below cover the console script itself."""
    from mocapbench.daemon.cli import _register_commands, app

    _register_commands()
    result = CliRunner().invoke(app, list(args), catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result.stdout


def seed(url: str) -> dict[str, int]:
    """Two systems, three sessions: scored live, scored live + rescored, never scored."""
    with Database.from_url(url) as db:
        station = db.ensure_station("lab-1")
        vicon = db.ensure_mocap_system(MocapSystemInfo("vicon-lab", "Vicon", cameras=12))
        qualisys = db.ensure_mocap_system(MocapSystemInfo("qualisys-lab", "Qualisys"))
        ids = {}
        for key, system, subject in (
            ("a", vicon, "S01"),
            ("b", qualisys, "S02"),
            ("c", vicon, "S03"),
        ):
            ids[key] = db.create_session(
                station_id=station,
                system_id=system,
                subject_id=db.ensure_subject(subject),
                operator="op",
                protocol={"name": "paper", "stages": []},
                config={},
                software_version="0.1.0",
            )
        stage = db.add_stage(ids["a"], 0, "4kmh", 4.0, 100)
        db.add_scores(
            ids["a"],
            [
                ScoreRow("pca_efficiency", "left", 0.8123, None, PARAMS, "0.1.0", 0.8011, 0.8234),
                ScoreRow("pca_efficiency", "right", 0.7987, None, PARAMS, "0.1.0"),
                ScoreRow("entropy_bits", "mean", 5.25, None, PARAMS, "0.1.0"),
                ScoreRow("pca_efficiency", "left", 0.7011, stage, PARAMS, "0.1.0"),
                ScoreRow("steps", "left", 100, stage, PARAMS, "0.1.0"),
            ],
        )
        db.add_scores(ids["b"], [ScoreRow("pca_efficiency", "left", 0.61, None, PARAMS, "0.1.0")])
        db.add_scores(
            ids["b"],
            [ScoreRow("pca_efficiency", "left", 0.64, None, PARAMS, "0.1.0")],
            origin="rescore",
        )
        db.set_session_state(ids["c"], "aborted", ended=True)
        return ids


def test_upgrade_then_status_on_a_sqlite_file(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'data' / 'station.db'}"
    status = json.loads(invoke("db", "status", "--url", url, "--json"))
    assert status["current_revision"] is None and status["up_to_date"] is False
    assert "out of date: run `mocapbench db upgrade`" in invoke("db", "status", "--url", url)
    upgraded = invoke("db", "upgrade", "--url", url)
    assert f"migrated from an empty database to revision {HEAD}" in upgraded
    assert f"already at revision {HEAD}" in invoke("db", "upgrade", "--url", url)
    shown = invoke("db", "status", "--url", url)
    assert f"revision  {HEAD}; this software: {HEAD}" in shown
    assert "mocap_system" in shown and "journal" in shown and "out of date" not in shown


def test_db_commands_use_the_settings_url(tmp_path: Path) -> None:
    """No --url: storage.url from the settings (here the environment), relative to the cwd."""
    env = {"MOCAPBENCH_STORAGE__URL": "sqlite:///lab/db/station.db"}
    result = run_cli("db", "upgrade", cwd=tmp_path, env=env)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "lab" / "db" / "station.db").is_file()
    status = json.loads(run_cli("db", "status", "--json", cwd=tmp_path, env=env).stdout)
    assert status["up_to_date"] is True and status["counts"]["session"] == 0


def test_results_table_and_json(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'station.db'}"
    invoke("db", "upgrade", "--url", url)
    ids = seed(url)
    document = json.loads(invoke("results", "--url", url, "--json"))
    sessions = document["sessions"]
    assert [s["id"] for s in sessions] == [ids["a"], ids["b"], ids["c"]]
    assert [s["origin"] for s in sessions[1]["score_sets"]] == ["live", "rescore"]
    assert sessions[2]["score_sets"] == [] and sessions[2]["state"] == "aborted"
    values = {
        (r["stage"], r["side"], r["measure"]): r["value"]
        for r in sessions[0]["score_sets"][0]["scores"]
    }
    assert values[(None, "left", "pca_efficiency")] == pytest.approx(0.8123)
    assert values[("4kmh", "left", "steps")] == 100
    bounds = {
        (r["stage"], r["side"], r["measure"]): (r["low"], r["high"])
        for r in sessions[0]["score_sets"][0]["scores"]
    }
    assert bounds[(None, "left", "pca_efficiency")] == (0.8011, 0.8234)
    assert bounds[(None, "right", "pca_efficiency")] == (None, None)

    table = invoke("results", "--url", url, "--session", str(ids["a"]))
    lines = table.splitlines()
    session_rows = [line for line in lines if "session" in line and "0.8123" in line]
    assert session_rows and "0.7987" not in session_rows[0]  # left and right on rows of their own
    assert any("4kmh" in line and "0.7011" in line and "100" in line for line in lines)
    assert any("5.25" in line for line in lines)
    assert "[0.8011, 0.8234]" in table.replace("\n", "") or "[0.8011," in table  # the interval
    assert "qualisys-lab" not in table

    by_system = invoke("results", "--url", url, "--system", "qualisys-lab", "--json")
    (only,) = json.loads(by_system)["sessions"]
    assert only["system"] == "qualisys-lab"
    assert [s["scores"][0]["value"] for s in only["score_sets"]] == [0.61, 0.64]
    assert "no sessions for system 'kinect'" in invoke(
        "results", "--url", url, "--system", "kinect"
    )


def test_results_errors_are_one_line(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'station.db'}"
    unmigrated = run_cli("results", "--url", url)
    assert unmigrated.returncode == 2
    assert "run `mocapbench db upgrade`" in unmigrated.stderr
    assert "Traceback" not in unmigrated.stderr
    assert run_cli("db", "upgrade", "--url", url).returncode == 0
    missing = run_cli("results", "--url", url, "--session", "41")
    assert missing.returncode == 2 and "no session 41" in missing.stderr
    refused = run_cli("db", "status", "--url", "postgresql://mb:pw-9f3k@127.0.0.1:1/x")
    assert refused.returncode == 2
    assert "pw-9f3k" not in refused.stderr and "127.0.0.1" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("backend", BACKENDS)
def test_results_on_each_backend(backend: str, tmp_path: Path) -> None:
    with database_url(backend, tmp_path) as url:
        invoke("db", "upgrade", "--url", url)
        ids = seed(url)
        result = invoke("results", "--url", url, "--json", "--session", str(ids["b"]))
        (entry,) = json.loads(result)["sessions"]
        assert entry["subject"] == "S02"
        assert [s["origin"] for s in entry["score_sets"]] == ["live", "rescore"]
        status = json.loads(invoke("db", "status", "--url", url, "--json"))
        assert status["dialect"] == backend and status["counts"]["score"] == 7
