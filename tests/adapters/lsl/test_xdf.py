"""XDF import: a real file from the XDF maintainers' test set (tests/fixtures/xdf), and MoCap
recordings written by the spec-following test writer (tests/xdf_writing.py, itself checked
against pyxdf here) in the XDF MoCap convention: positions in millimetres, quaternions A-D,
clock offsets that the import must apply; values, times and scores checked against the walk
that was written."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocapbench.adapters.lsl.xdf import XdfError, read_xdf_mocap
from mocapbench.motion import Take
from mocapbench.motion.walker import BeltSchedule, synthesize
from mocapbench.scoring.params import ScoringParameters
from mocapbench.scoring.pipeline import score_system
from tests.recorded_session import run_cli
from tests.xdf_writing import XdfStreamData, stream_header, write_xdf

MINIMAL = Path(__file__).parents[2] / "fixtures" / "xdf" / "minimal.xdf"
#: the sender's clock starts at this time
SENDER_START = 1000.0
#: the recorder's measurements of the sender's clock (sender time, offset): -2.5 s, drifting
#: 1 ms per 10 s
OFFSETS = [(SENDER_START + t, -2.5 + 1e-4 * t) for t in np.arange(0.0, 40.0, 5.0)]


@pytest.fixture(scope="module")
def walk() -> Take:
    return synthesize(BeltSchedule.of((4.0, 24)), skeleton="vicon", rate_hz=100.0, seed=5)


def convention_channels(take: Take, unit: str) -> str:
    """desc/channels per the XDF MoCap convention, written out here from the convention."""
    rows = []
    for name in take.skeleton.names:
        for axis in "XYZ":
            rows.append((f"{name}_{axis}", name, f"Position{axis}", unit))
        for part in "ABCD":
            rows.append((f"{name}_q{part}", name, f"Orientation{part}", "normalized"))
    return (
        "<channels>"
        + "".join(
            f"<channel><label>{label}</label><marker>{marker}</marker><type>{kind}</type>"
            f"<unit>{u}</unit></channel>"
            for label, marker, kind, u in rows
        )
        + "</channels>"
    )


def convention_samples(take: Take, scale: float) -> np.ndarray:
    positions, orientations = take.global_poses()
    wxyz = orientations[..., [3, 0, 1, 2]]  # A is the scalar part
    per_joint = np.concatenate([positions * scale, wxyz], axis=2)
    return per_joint.reshape(take.n_frames, -1)


def foreign_file(
    take: Take, path: Path, hierarchy: str = "", channel_format: str = "float32"
) -> np.ndarray:
    """The walk as another program would record it: mm, no frame numbers; returns the sender's
    time stamps."""
    stamps = SENDER_START + take.time
    samples = convention_samples(take, 1000.0)
    header = stream_header(
        "Vicon skeleton",
        "MoCap",
        samples.shape[1],
        take.rate_hz,
        channel_format,
        convention_channels(take, "millimeters") + hierarchy,
        "vicon-1",
    )
    write_xdf(path, [XdfStreamData(7, header, samples, stamps, channel_format, OFFSETS)])
    return stamps


def test_the_test_writer_writes_what_pyxdf_reads(walk: Take, tmp_path: Path) -> None:
    import pyxdf

    path = tmp_path / "walk.xdf"
    stamps = foreign_file(walk, path)
    (stream,), _ = pyxdf.load_xdf(str(path), synchronize_clocks=False, dejitter_timestamps=False)
    assert stream["info"]["type"] == ["MoCap"]
    np.testing.assert_array_equal(stream["time_stamps"], stamps)
    expected = convention_samples(walk, 1000.0).astype(np.float32)
    np.testing.assert_array_equal(stream["time_series"], expected)
    np.testing.assert_allclose(stream["clock_values"], [v for _, v in OFFSETS])


def test_a_real_xdf_without_mocap_is_refused_naming_its_streams() -> None:
    assert MINIMAL.is_file(), "tests/fixtures/xdf/minimal.xdf is part of the repository"
    with pytest.raises(XdfError, match=r"SendDataC \(EEG\), SendDataString \(StringMarker\)"):
        read_xdf_mocap(MINIMAL)
    done = run_cli("import", str(MINIMAL))
    assert done.returncode == 2
    assert "no MoCap stream" in done.stderr and "Traceback" not in done.stderr


def test_a_foreign_mocap_stream_is_read_in_metres_on_the_recorders_clock(
    walk: Take, tmp_path: Path
) -> None:
    path = tmp_path / "walk.xdf"
    stamps = foreign_file(walk, path)
    (stream,) = read_xdf_mocap(path)
    take = stream.take
    assert (stream.name, take.meta.system, take.rate_hz) == (
        "Vicon skeleton",
        "Vicon skeleton",
        100.0,
    )
    # the file's clock offsets applied: sender time + offset measured at that time
    expected = stamps - 2.5 + 1e-4 * (stamps - SENDER_START)
    np.testing.assert_allclose(take.time, expected, atol=1e-6)
    positions, orientations = walk.global_poses()
    assert take.skeleton.names == walk.skeleton.names
    np.testing.assert_allclose(take.global_positions(), positions, atol=1e-4)  # float32 mm
    angle = (
        Rotation.from_quat(take.orientation.reshape(-1, 4)).inv()
        * Rotation.from_quat(orientations.reshape(-1, 4))
    ).magnitude()
    assert angle.max() < 1e-5
    np.testing.assert_array_equal(take.frame, np.arange(walk.n_frames))


def test_occlusions_positions_only_and_unknown_units_are_handled(
    walk: Take, tmp_path: Path
) -> None:
    samples = convention_samples(walk, 1.0)
    samples[10, 0:7] = np.nan  # the first joint occluded in frame 10
    channels = convention_channels(walk, "meters")
    header = stream_header("s", "MoCap", samples.shape[1], 100.0, desc=channels)
    path = tmp_path / "occluded.xdf"
    write_xdf(path, [XdfStreamData(1, header, samples, walk.time)])
    (stream,) = read_xdf_mocap(path)
    assert not stream.take.valid[10, 0] and stream.take.valid[10, 1:].all()
    assert stream.take.valid.sum() == stream.take.valid.size - 1
    furlongs = stream_header(
        "s",
        "MoCap",
        samples.shape[1],
        100.0,
        desc=channels.replace("<unit>meters</unit>", "<unit>furlongs</unit>"),
    )
    write_xdf(path, [XdfStreamData(1, furlongs, samples, walk.time)])
    with pytest.raises(XdfError, match="position unit furlongs"):
        read_xdf_mocap(path)
    n = walk.skeleton.n_joints
    positions_only = (
        "<channels>"
        + "".join(
            f"<channel><marker>m{j}</marker><type>Position{a}</type><unit>m</unit></channel>"
            for j in range(n)
            for a in "XYZ"
        )
        + "</channels>"
    )
    header = stream_header("markers", "MoCap", 3 * n, 100.0, desc=positions_only)
    write_xdf(path, [XdfStreamData(1, header, np.zeros((5, 3 * n)), np.arange(5) / 100.0)])
    with pytest.raises(XdfError, match="no orientation channels"):
        read_xdf_mocap(path)
    (tmp_path / "garbage.xdf").write_bytes(b"XDF:\x01\xff\xff")
    with pytest.raises(XdfError, match="not a readable XDF file"):
        read_xdf_mocap(tmp_path / "garbage.xdf")


def test_an_xdf_walk_with_its_hierarchy_scores_as_the_walk_itself(
    walk: Take, tmp_path: Path
) -> None:
    """With the joint hierarchy in desc/skeleton the import is the same take, so the scores
    equal those of the walk scored directly; the command prints them as `score` does."""
    skeleton = walk.skeleton
    hierarchy = (
        "<skeleton>"
        + "".join(
            f"<segment><name>{name}</name><parent>{'' if p < 0 else skeleton.names[p]}</parent>"
            f"<offset>{' '.join(repr(float(v)) for v in skeleton.offsets[j])}</offset></segment>"
            for j, (name, p) in enumerate(zip(skeleton.names, skeleton.parents, strict=True))
        )
        + "</skeleton>"
    )
    path = tmp_path / "walk.xdf"
    foreign_file(walk, path, hierarchy, "double64")
    (stream,) = read_xdf_mocap(path)
    assert stream.take.skeleton.parents == skeleton.parents
    done = run_cli("import", str(path), "--system", "vicon", "--json")
    assert done.returncode == 0, done.stderr
    scored = json.loads(done.stdout)["systems"]["vicon"]
    bare = replace(walk, meta=replace(walk.meta, extra={}))  # an XDF stream has no belt speed
    direct = score_system("vicon", [("walk", bare)], ScoringParameters()).to_dict()
    for side in ("left", "right"):
        assert scored["steps"][side] == direct["steps"][side] >= 8
        # double64 samples (float32 noise in a near-constant rotation is scaled to unit
        # variance by the PCA, and moves it by tenths of a percent)
        for measure in ("pca_efficiency", "sparc"):
            assert scored["measures"][side][measure] == pytest.approx(
                direct["measures"][side][measure], rel=1e-6
            )
