"""``mocapbench score`` / ``compare`` as a user runs them: JSON document, report, bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fixture_paths import BANDAI, require_fixtures

from mocapbench.motion.bvh import write_bvh
from mocapbench.motion.walker import BeltSchedule, Stage, synthesize

DATASET2 = BANDAI / "dataset-2"


def run_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", "from mocapbench.daemon.cli import main; main()", *args],
        capture_output=True,
        text=True,
        env=dict(os.environ),
        timeout=300,
        cwd=cwd,
    )


def test_score_json_document_has_the_documented_keys(tmp_path: Path) -> None:
    require_fixtures(DATASET2)
    report = tmp_path / "report.html"
    result = run_cli(
        "score",
        str(DATASET2 / "dataset-2_walk_normal_00*.bvh"),
        "--system",
        "bandai",
        "--json",
        "--report",
        str(report),
    )
    assert result.returncode == 0, result.stderr
    document = json.loads(result.stdout)
    assert document["software"]["version"]
    assert document["parameters"]["n_components"] == 10
    assert len(document["inputs"]) == 9
    assert {"path", "frames", "rate_hz", "joints"} <= set(document["inputs"][0])
    system = document["systems"]["bandai"]
    assert system["steps"]["left"] + system["steps"]["right"] >= 9 * 12
    assert system["steps"]["rejected"] >= 0
    for side in ("left", "right", "mean"):
        measures = system["measures"][side]
        for key in (
            "pca_efficiency",
            "entropy_bits",
            "entropy_log2_n",
            "entropy_bins",
            "sparc",
            "ldlj",
        ):
            assert isinstance(measures[key], float | int), (side, key)
        for key in ("pca_efficiency", "entropy_bits", "sparc", "ldlj"):
            low, high = system["intervals"][side][key]
            assert low < measures[key] < high, (side, key)
    html = report.read_text()
    assert html.count("<svg") >= 4 and "Parameters" in html and "http" not in html.split("<svg")[0]
    assert "Measures with their intervals over steps" in html and "jackknife" in html
    # the measures table carries each interval as the JSON has it (the report's 4-decimal cells)
    low, high = system["intervals"]["left"]["entropy_bits"]
    value = system["measures"]["left"]["entropy_bits"]
    assert f"<td>{value:.4f} [{low:.4f}, {high:.4f}]</td>" in html
    fig1 = html.split("<h2>Explained variance (Fig. 1)</h2>")[1].split("<h2>")[0]
    assert fig1.count('id="LineCollection_') == 2  # PCA's interval on each side's curve


def test_compare_ranks_and_reports_selectivity(tmp_path: Path) -> None:
    schedule = BeltSchedule((Stage(4.0, 20), Stage(6.0, 20)))
    for name in ("art", "captury"):
        take = synthesize(schedule, skeleton="vicon", rate_hz=100.0, seed=4, profile=name)
        write_bvh(take, tmp_path / f"{name}.bvh")
    result = run_cli(
        "compare",
        "--system",
        f"art={tmp_path / 'art.bvh'}",
        "--system",
        f"captury={tmp_path / 'captury.bvh'}",
        "--json",
    )
    assert result.returncode == 0, result.stderr
    document = json.loads(result.stdout)
    assert document["ranking"]["pca_efficiency"] == ["art", "captury"]
    assert document["ranking"]["entropy_bits"] == ["art", "captury"]
    row = document["selectivity"]["pca_efficiency"][0]
    assert row["system"] == "art" and row["next"] == "captury" and row["ratio"] > 1
    measures = {n: document["systems"][n]["measures"] for n in ("art", "captury")}
    for name, other in (("art", "captury"), ("captury", "art")):
        paper = document["selectivity_paper"]["pca_efficiency"][name]
        own = abs(
            measures[name]["left"]["pca_efficiency"] - measures[name]["right"]["pca_efficiency"]
        )
        distance = abs(
            measures[name]["mean"]["pca_efficiency"] - measures[other]["mean"]["pca_efficiency"]
        )
        assert paper["closest"] == other
        assert paper["own_difference"] == pytest.approx(own)
        assert paper["distance_to_closest"] == pytest.approx(distance)
        assert paper["selective"] == (distance >= 3 * own)
        assert len(paper["ratio_interval"]) == 2
    for measure in ("pca_efficiency", "entropy_bits", "sparc", "ldlj"):
        pair = document["superiority"][measure]
        assert pair["art"]["captury"]["probability"] + pair["captury"]["art"][
            "probability"
        ] == pytest.approx(1.0)


def test_the_json_contract_of_compare_holds_literally(tmp_path: Path) -> None:
    """Issue 16's JSON contract, path by path, as a script would read ``compare --json``
    under ``--method paper``: every measure a number at systems.<name>.measures.<side>.<m>,
    its interval [low, high] at systems.<name>.intervals.<side>.<m>, selectivity_paper and
    superiority per measure, and "method": "paper" in parameters."""
    schedule = BeltSchedule((Stage(4.0, 40),))  # 20 a side: PCA's interval needs > 12 kept
    args = []
    for name in ("vicon", "optitrack"):
        take = synthesize(schedule, skeleton="vicon", rate_hz=60.0, seed=6, profile=name)
        write_bvh(take, tmp_path / f"{name}.bvh")
        args += ["--system", f"{name}={tmp_path / (name + '.bvh')}"]
    result = run_cli("compare", *args, "--json", "--method", "paper")
    assert result.returncode == 0, result.stderr
    document = json.loads(result.stdout)
    assert document["parameters"]["method"] == "paper"
    measures = ("pca_efficiency", "entropy_bits", "sparc", "ldlj")
    for name in ("vicon", "optitrack"):
        system = document["systems"][name]
        for side in ("left", "right", "mean"):
            for measure in measures:
                value = system["measures"][side][measure]
                interval = system["intervals"][side][measure]
                assert isinstance(value, float), (name, side, measure)
                assert isinstance(interval, list) and len(interval) == 2
                low, high = interval
                assert low <= high, (name, side, measure, interval)
    for measure in measures:
        for name, other in (("vicon", "optitrack"), ("optitrack", "vicon")):
            row = document["selectivity_paper"][measure][name]
            assert {"own_difference", "distance_to_closest", "ratio", "selective"} <= set(row)
            sides = document["systems"][name]["measures"]
            own = abs(sides["left"][measure] - sides["right"][measure])
            distance = abs(
                sides["mean"][measure] - document["systems"][other]["measures"]["mean"][measure]
            )
            assert row["own_difference"] == pytest.approx(own)
            assert row["distance_to_closest"] == pytest.approx(distance)
            assert row["ratio"] == pytest.approx(distance / own)
            assert row["selective"] is (distance >= 3 * own)
            probability = document["superiority"][measure][name][other]["probability"]
            assert 0.0 <= probability <= 1.0
        pair = document["superiority"][measure]
        assert pair["vicon"]["optitrack"]["probability"] == pytest.approx(
            1.0 - pair["optitrack"]["vicon"]["probability"]
        )


@pytest.mark.parametrize(
    ("make", "message"),
    [
        ("short", "usable left-stance steps"),
        ("nofeet", "no a left foot or ankle joint found"),
        ("missing", "no file matches"),
        ("mixed", "different skeleton"),
    ],
)
def test_bad_input_says_what_was_found_and_what_is_needed(
    tmp_path: Path, make: str, message: str
) -> None:
    schedule = BeltSchedule((Stage(4.0, 3),))
    if make == "short":
        write_bvh(synthesize(schedule, skeleton="vicon", rate_hz=60.0), tmp_path / "a.bvh")
    elif make == "nofeet":
        (tmp_path / "a.bvh").write_text(
            "HIERARCHY\nROOT Body\n{\nOFFSET 0 0 0\nCHANNELS 3 Xposition Yposition Zposition\n"
            "JOINT Arm\n{\nOFFSET 0 1 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n"
            "End Site\n{\nOFFSET 0 1 0\n}\n}\n}\nMOTION\nFrames: 2\nFrame Time: 0.01\n"
            "0 0 0 0 0 0\n0 0 0 0 0 0\n"
        )
    elif make == "mixed":
        big = BeltSchedule((Stage(4.0, 12),))
        write_bvh(synthesize(big, skeleton="vicon", rate_hz=60.0), tmp_path / "a.bvh")
        write_bvh(synthesize(big, skeleton="captury", rate_hz=60.0), tmp_path / "b.bvh")
    pattern = str(tmp_path / ("*.bvh" if make != "missing" else "none*.bvh"))
    result = run_cli("score", pattern)
    assert result.returncode == 2, result.stdout + result.stderr
    assert message in result.stderr
    assert "Traceback" not in result.stderr


def test_score_and_compare_take_param_overrides_like_rescore(tmp_path: Path) -> None:
    schedule = BeltSchedule((Stage(4.0, 14), Stage(6.0, 14)))
    for name in ("art", "captury"):
        take = synthesize(schedule, skeleton="vicon", rate_hz=100.0, seed=4, profile=name)
        write_bvh(take, tmp_path / f"{name}.bvh")
    overrides = ("--param", "n_components=3", "--param", "canonical_frames=40")
    scored = run_cli("score", str(tmp_path / "art.bvh"), "--json", *overrides)
    assert scored.returncode == 0, scored.stderr
    document = json.loads(scored.stdout)
    assert document["parameters"]["n_components"] == 3
    left = document["systems"]["system"]["measures"]["left"]
    assert left["canonical_frames"] == 40
    # the efficiency is the cumulative ratio of the first 3 components, not of 10
    assert left["pca_efficiency"] == pytest.approx(sum(left["explained_variance_ratio"][:3]))
    compared = run_cli(
        "compare",
        "--system",
        f"art={tmp_path / 'art.bvh'}",
        "--system",
        f"captury={tmp_path / 'captury.bvh'}",
        "--json",
        "--events",
        "oconnor",
        "--param",
        "entropy_reading=fixed-width-mm",
    )
    assert compared.returncode == 0, compared.stderr
    parameters = json.loads(compared.stdout)["parameters"]
    assert parameters["entropy_reading"] == "fixed-width-mm"
    assert parameters["event_method"] == "oconnor"


@pytest.mark.parametrize("command", ["score", "compare"])
def test_a_bad_param_is_a_clear_error(tmp_path: Path, command: str) -> None:
    systems = ["--system", "a=x.bvh", "--system", "b=y.bvh"] if command == "compare" else ["x"]
    result = run_cli(command, *systems, "--param", "no_such=1")
    assert result.returncode == 2
    assert "unknown scoring parameter" in result.stderr
    assert "Traceback" not in result.stderr


def test_method_paper_scores_with_the_preset_and_says_so(tmp_path: Path) -> None:
    schedule = BeltSchedule((Stage(4.0, 14), Stage(6.0, 14)))
    write_bvh(synthesize(schedule, skeleton="vicon", rate_hz=100.0, seed=4), tmp_path / "a.bvh")
    result = run_cli("score", str(tmp_path / "a.bvh"), "--json", "--method", "paper")
    assert result.returncode == 0, result.stderr
    document = json.loads(result.stdout)
    parameters = document["parameters"]
    assert parameters["method"] == "paper"
    assert parameters["entropy_reading"] == "paper-concatenated"
    assert parameters["canonical_frames"] is None
    left = document["systems"]["system"]["measures"]["left"]
    assert left["entropy_reading"] == "paper-concatenated"
    # native timing: the canonical timeline is the median step length at 100 Hz, not 100 frames
    durations = document["systems"]["system"]["steps"]["durations_s"]["left"]
    assert abs(left["canonical_frames"] - 100 * np.median(durations)) <= 2
    bad = run_cli("score", str(tmp_path / "a.bvh"), "--method", "literal")
    assert bad.returncode == 2 and "--method must be ours or paper" in bad.stderr


def test_compare_sensitivity_rescored_with_each_choice_changed(tmp_path: Path) -> None:
    schedule = BeltSchedule((Stage(4.0, 16), Stage(6.0, 16)))
    for name in ("art", "captury"):
        take = synthesize(schedule, skeleton="vicon", rate_hz=100.0, seed=4, profile=name)
        write_bvh(take, tmp_path / f"{name}.bvh")
    systems = (
        "--system",
        f"art={tmp_path / 'art.bvh'}",
        "--system",
        f"captury={tmp_path / 'captury.bvh'}",
    )
    result = run_cli("compare", *systems, "--json", "--sensitivity")
    assert result.returncode == 0, result.stderr
    document = json.loads(result.stdout)
    sensitivity = document["sensitivity"]
    assert set(sensitivity) == {
        "method",
        "entropy_reading",
        "canonical_frames",
        "features",
        "event_method",
    }
    assert set(sensitivity["entropy_reading"]) == {
        "per-dimension",
        "fixed-width-mm",
        "paper-concatenated",
    }
    for value, row in sensitivity["entropy_reading"].items():
        # another entropy reading cannot move any other measure's ranking
        for measure in ("pca_efficiency", "sparc", "ldlj"):
            assert row["ranking"][measure] == document["ranking"][measure], (value, measure)
            assert row["same"][measure]
    assert sensitivity["method"]["paper"]["ranking"]["pca_efficiency"] in (
        ["art", "captury"],
        ["captury", "art"],
    )
    shown = run_cli("compare", *systems, "--sensitivity")
    assert shown.returncode == 0 and "features=positions" in shown.stdout
