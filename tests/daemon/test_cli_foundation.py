"""The console script as a user runs it: export, settings precedence, clean user errors."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fixture_paths import BANDAI, require_fixtures

from mocapbench.daemon.settings import SettingsError, load_settings
from mocapbench.motion.bvh import read_bvh_positions

FIXTURE = BANDAI / "dataset-2" / "dataset-2_walk_normal_001.bvh"


def run_cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", "from mocapbench.daemon.cli import main; main()", *args],
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
        timeout=120,
    )


def test_export_csv_and_npz(tmp_path: Path) -> None:
    require_fixtures(FIXTURE)
    _, positions = read_bvh_positions(FIXTURE)
    out_csv, out_npz = tmp_path / "walk.csv", tmp_path / "walk.npz"
    assert run_cli("export", str(FIXTURE), "-o", str(out_csv)).returncode == 0
    assert run_cli("export", str(FIXTURE), "-o", str(out_npz)).returncode == 0
    with out_csv.open() as handle:
        rows = list(csv.reader(handle))
    assert rows[0][:5] == ["frame", "time", "joint_Root_x", "joint_Root_y", "joint_Root_z"]
    assert rows[0][5:8] == ["Hips_x", "Hips_y", "Hips_z"]
    assert len(rows) == 1 + len(positions)
    assert np.allclose([float(v) for v in rows[11][2:]], positions[10].ravel(), atol=1e-6)
    data = np.load(out_npz)
    assert data["positions"].shape == positions.shape
    assert list(data["names"])[:2] == ["joint_Root", "Hips"]
    assert np.allclose(data["positions"], positions)
    assert np.allclose(np.diff(data["time"]), 1 / 30)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["export", "missing.bvh", "-o", "x.csv"], "cannot read the file"),
        (["export", "in.bvh", "-o", "x.txt"], "must end in .csv or .npz"),
        (["--config", "nowhere.toml", "export", "in.bvh", "-o", "x.csv"], "does not exist"),
        (["export", "in.bvh", "-o", "x.csv", "--units", "furlong"], "--units must be one of"),
    ],
)
def test_user_errors_are_one_line_without_traceback(
    tmp_path: Path, args: list[str], message: str
) -> None:
    os.chdir(tmp_path)
    (tmp_path / "in.bvh").write_text("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\n}\nMOTION\n")
    result = run_cli(*args)
    assert result.returncode == 2
    assert message in result.stderr
    assert "Traceback" not in result.stderr


def test_malformed_bvh_names_the_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.bvh"
    bad.write_text(
        "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Xposition\n}\nMOTION\n"
        "Frames: 2\nFrame Time: 0.1\n1\nfoo\n"
    )
    result = run_cli("export", str(bad), "-o", str(tmp_path / "x.csv"))
    assert result.returncode == 2
    assert "bad.bvh:11: value 1 is not a number: 'foo'" in result.stderr
    assert "Traceback" not in result.stderr


def test_settings_precedence(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    profile = tmp_path / "lab.toml"
    profile.write_text('log_level = "WARNING"\n[bvh]\nunits = "mm"\n')
    assert load_settings().bvh.units == "auto"  # config/default.toml
    assert load_settings(profile).bvh.units == "mm"  # lab profile over defaults
    monkeypatch.setenv("MOCAPBENCH_BVH__UNITS", "m")
    assert load_settings(profile).bvh.units == "m"  # environment over the profile
    assert load_settings(profile).log_level == "WARNING"
    assert load_settings(profile, log_level="DEBUG").log_level == "DEBUG"  # flags over all


def test_bad_profile_is_a_clear_error(tmp_path: Path) -> None:
    profile = tmp_path / "lab.toml"
    profile.write_text("[bvh]\nunits = 'parsec'\n")
    with pytest.raises(SettingsError, match="invalid settings"):
        load_settings(profile)
    profile.write_text("[bvh\n")
    with pytest.raises(SettingsError, match="not valid TOML"):
        load_settings(profile)
