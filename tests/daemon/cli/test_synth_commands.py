"""``mocapbench synth`` as a user runs it: BVH and NPZ out, the same walk as the library."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from mocapbench.motion.bvh import read_bvh
from mocapbench.motion.walker import BeltSchedule, synthesize


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", "from mocapbench.daemon.cli import main; main()", *args],
        capture_output=True,
        text=True,
        env=dict(os.environ),
        timeout=120,
    )


def test_synth_bvh_is_the_library_walk(tmp_path: Path) -> None:
    out = tmp_path / "walk.bvh"
    done = run_cli(
        "synth", "--speed", "4", "--steps", "6", "--then", "6", "--steps", "6",
        "--skeleton", "optitrack", "--profile", "vicon", "--rate", "100", "--seed", "1",
        "-o", str(out),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "6 steps at 4 km/h" in done.stderr and "6 steps at 6 km/h" in done.stderr
    written = read_bvh(out, units="cm", up="y")
    expected = synthesize(
        BeltSchedule.of((4, 6), (6, 6)), skeleton="optitrack", profile="vicon", rate_hz=100, seed=1
    )
    assert written.n_frames == expected.n_frames
    assert sorted(written.skeleton.names) == sorted(expected.skeleton.names)
    assert written.rate_hz == 100
    # BVH lists joints depth first and keeps 10 micrometres; the poses are the same
    order = [written.skeleton.index(n) for n in expected.skeleton.names]
    difference = written.global_positions()[:, order] - expected.global_positions()
    assert np.abs(difference).max() < 1e-4


def test_synth_defaults_the_rate_to_the_profiles_system_rate(tmp_path: Path) -> None:
    out = tmp_path / "walk.npz"
    done = run_cli("synth", "--steps", "5", "--profile", "captury", "-o", str(out))
    assert done.returncode == 0, done.stderr
    with np.load(out) as data:
        meta = json.loads(str(data["meta"]))
        assert meta["rate_hz"] == 50.0 and meta["profile"] == "captury"
        assert data["rotation"].shape == (len(data["time"]), len(data["names"]), 4)
        assert data["belt_speed_kmh"].shape == data["time"].shape
        assert meta["stages"][0]["steps"] == 5
        assert len(meta["toe_off_s"]["left"]) >= 3


def test_synth_can_leave_occlusion_gaps_in_npz(tmp_path: Path) -> None:
    out = tmp_path / "raw.npz"
    done = run_cli(
        "synth", "--steps", "30", "--profile", "optitrack", "--no-gap-fill", "-o", str(out)
    )
    assert done.returncode == 0, done.stderr
    with np.load(out) as data:
        assert np.isnan(data["rotation"]).any() and not data["valid"].all()
    done = run_cli("synth", "--no-gap-fill", "-o", str(tmp_path / "raw.bvh"))
    assert done.returncode == 2 and "use .npz" in done.stderr


def test_synth_bandai_bvh_has_position_channels_like_the_fixture(tmp_path: Path) -> None:
    out = tmp_path / "bandai.bvh"
    assert run_cli("synth", "--steps", "4", "--skeleton", "bandai", "-o", str(out)).returncode == 0
    text = out.read_text()
    assert text.count("CHANNELS 6") == 22
    assert read_bvh(out).skeleton.names[:2] == ("joint_Root", "Hips")


def test_synth_user_errors_are_one_line_and_exit_2(tmp_path: Path) -> None:
    for args in (["--profile", "vhs"], ["--speed", "4", "--then", "6", "--steps", "10"]):
        done = run_cli("synth", *args, "-o", str(tmp_path / "x.bvh"))
        assert done.returncode == 2, (args, done.stderr)
        assert done.stderr.startswith("error:") and "Traceback" not in done.stderr
    done = run_cli("synth", "-o", str(tmp_path / "x.txt"))
    assert done.returncode == 2 and ".bvh or .npz" in done.stderr
