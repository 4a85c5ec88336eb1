"""C3D export read back by ezc3d (an independent C3D parser) and by our own C3D import: joint
centres equal to the source's, units, rate and labels as C3D defines them, toe-offs where the
walker put them, stages where the session's recording marks them, and every refusal named."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocapbench.adapters.capture.framefile import read_frame_file
from mocapbench.daemon.c3d_export import ExportProblem, export_c3d
from mocapbench.daemon.post_processed import read_c3d_take
from mocapbench.daemon.session_scores import STAGE_END, STAGE_START, STAGE_STEPS
from mocapbench.daemon.storage import Database
from mocapbench.motion.bvh import read_bvh, write_bvh
from mocapbench.motion.c3d import C3DWriteError, write_c3d
from mocapbench.motion.walker import BeltSchedule, synthesize
from tests.fixture_paths import bandai_files, require_fixtures
from tests.recorded_session import run_cli, short_optitrack_session

ezc3d = pytest.importorskip("ezc3d")


def points_of(c3d: dict) -> np.ndarray:
    """ezc3d's (4, J, F) points as (F, J, 3), in the file's units."""
    return np.moveaxis(np.asarray(c3d["data"]["points"])[:3], (0, 1, 2), (2, 1, 0))


def events_of(c3d: dict) -> list[tuple[str, str, float]]:
    """(label, context, seconds) of every event, as ezc3d reads the EVENT group."""
    group = c3d["parameters"]["EVENT"]
    times = np.asarray(group["TIMES"]["value"])
    seconds = 60.0 * times[0] + times[1]
    labels = [str(v).strip() for v in group["LABELS"]["value"]]
    contexts = [str(v).strip() for v in group["CONTEXTS"]["value"]]
    assert int(np.ravel(group["USED"]["value"])[0]) == len(labels)
    return list(zip(labels, contexts, seconds.tolist(), strict=True))


@pytest.fixture(scope="module")
def real_bvh() -> Path:
    require_fixtures()
    return bandai_files("dataset-1")[0]


def test_a_real_bvh_exports_its_joint_centres_in_mm_with_rate_and_labels(
    real_bvh: Path, tmp_path: Path
) -> None:
    take = read_bvh(real_bvh)
    out = tmp_path / "walk.c3d"
    done = run_cli("export", str(real_bvh), "-o", str(out))
    assert done.returncode == 0, done.stderr
    c3d = ezc3d.c3d(str(out))
    point = c3d["parameters"]["POINT"]
    assert [str(v).strip() for v in point["UNITS"]["value"]] == ["mm"]
    assert float(np.ravel(point["RATE"]["value"])[0]) == pytest.approx(take.rate_hz)
    assert [str(v).strip() for v in point["LABELS"]["value"]] == list(take.skeleton.names)
    assert c3d["header"]["points"]["last_frame"] - c3d["header"]["points"]["first_frame"] + 1 == (
        take.n_frames
    )
    # C3D stores floats in 32 bits: equal to float32 precision of values up to ~2000 mm
    np.testing.assert_allclose(points_of(c3d), take.global_positions() * 1000.0, atol=1e-3)


def test_the_export_reads_back_through_our_own_c3d_import(real_bvh: Path, tmp_path: Path) -> None:
    take = read_bvh(real_bvh)
    out = tmp_path / "walk.c3d"
    export_c3d(str(real_bvh), out)
    back = read_c3d_take(out, take.skeleton, "bandai")
    positions, orientations = take.global_poses()
    np.testing.assert_allclose(back.global_positions(), positions, atol=1e-6)
    angle = (
        Rotation.from_quat(back.orientation.reshape(-1, 4)).inv()
        * Rotation.from_quat(orientations.reshape(-1, 4))
    ).magnitude()
    assert angle.max() < 1e-5
    assert back.rate_hz == pytest.approx(take.rate_hz)


def test_toe_off_events_lie_where_the_walker_put_the_toe_offs(tmp_path: Path) -> None:
    take = synthesize(BeltSchedule.of((4.0, 16)), skeleton="vicon", rate_hz=100.0, seed=3)
    bvh = tmp_path / "walk.bvh"
    write_bvh(take, bvh)
    out = tmp_path / "walk.c3d"
    export_c3d(str(bvh), out)
    events = events_of(ezc3d.c3d(str(out)))
    assert events, "no events written"
    start = float(take.time[0])
    for side, context in (("left", "Left"), ("right", "Right")):
        truth = np.asarray(take.meta.extra["toe_off_s"][side]) - start
        found = np.array([t for label, c, t in events if label == "Foot Off" and c == context])
        assert len(found) >= 6
        # every detected toe-off within two frames (20 ms) of a true one
        nearest = np.abs(found[:, None] - truth[None, :]).min(axis=1)
        assert nearest.max() <= 0.021, (side, nearest)


def test_dropped_frames_stay_gaps_on_the_uniform_c3d_clock(tmp_path: Path) -> None:
    take = synthesize(BeltSchedule.of((4.0, 8)), skeleton="vicon", rate_hz=100.0, seed=1)
    keep = np.ones(take.n_frames, dtype=bool)
    keep[[50, 51, 52, 200]] = False
    valid = take.valid.copy()
    valid[100, 3] = False  # one occluded joint in one frame
    holed = replace(
        take,
        time=take.time[keep],
        frame=take.frame[keep],
        root_position=take.root_position[keep],
        rotation=take.rotation[keep],
        valid=valid[keep],
        position=None if take.position is None else take.position[keep],
        orientation=None if take.orientation is None else take.orientation[keep],
    )
    out = tmp_path / "holed.c3d"
    write_c3d(out, holed)
    c3d = ezc3d.c3d(str(out))
    points = points_of(c3d)
    residuals = np.asarray(c3d["data"]["meta_points"]["residuals"])[0].T  # (F, J)
    assert len(points) == take.n_frames  # the gaps keep their place on the clock
    gone = np.isnan(points).any(axis=2)
    assert set(np.flatnonzero(gone.all(axis=1))) == {50, 51, 52, 200}
    assert np.flatnonzero(gone[100]).tolist() == [3]
    assert (residuals[gone] < 0).all() and (residuals[~gone] >= 0).all()
    np.testing.assert_allclose(points[~gone], (take.global_positions() * 1000.0)[~gone], atol=1e-3)


# -- a stored session --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """One short emulated OptiTrack session (two stages) in a fresh SQLite database."""
    settings, report = short_optitrack_session(tmp_path_factory.mktemp("c3d"))
    db = Database.from_url(settings.storage.url)
    detail = db.session_detail(report.session_id)
    db.close()
    mcf = next(r for r in detail["recordings"] if r["format"] == "mcf")
    return {"url": settings.storage.url, "id": report.session_id, "mcf": Path(mcf["path"])}


def test_a_session_exports_its_stages_and_toe_offs_as_events(session: dict, tmp_path: Path) -> None:
    out = tmp_path / "session.c3d"
    done = run_cli("export", str(session["id"]), "-o", str(out), "--url", session["url"])
    assert done.returncode == 0, done.stderr
    c3d = ezc3d.c3d(str(out))
    events = events_of(c3d)
    # the oracle: the frames file's own marks and the engine's counted steps, read raw
    content = read_frame_file(session["mcf"])
    numbers = [f.frame_number for f in content.frames]
    first, rate = numbers[0], float(content.meta["rate_hz"])
    stage_events = [(label, t) for label, context, t in events if context == "General"]
    expected = []
    for mark in content.marks:
        if mark.label == STAGE_START:
            name = mark.info["name"]
            expected.append((f"{name} start", (numbers[mark.frame_index] - first) / rate))
        elif mark.label == STAGE_END:
            expected.append((f"{name} end", (numbers[mark.frame_index - 1] - first) / rate))
    assert [label for label, _ in stage_events] == [label for label, _ in expected]
    np.testing.assert_allclose([t for _, t in stage_events], [t for _, t in expected], atol=1e-4)
    assert [label for label, _ in expected] == ["4kmh start", "4kmh end", "6kmh start", "6kmh end"]
    # every step the engine counted ends on a toe-off of its stance side that the export holds
    counted = [s for m in content.marks if m.label == STAGE_STEPS for s in m.info["steps"]]
    assert counted
    for step in counted:
        context = "Left" if step["side"] == "left" else "Right"
        times = [t for label, c, t in events if label == "Foot Off" and c == context]
        stop = (int(step["stop_frame"]) - first) / rate
        assert min(abs(np.array(times) - stop)) <= 0.05, step
    assert len(points_of(c3d)) == numbers[-1] - first + 1


def test_refusals_are_one_clear_line(session: dict, tmp_path: Path) -> None:
    missing = run_cli("export", "9999", "-o", str(tmp_path / "x.c3d"), "--url", session["url"])
    assert missing.returncode == 2
    assert "9999" in missing.stderr and "Traceback" not in missing.stderr
    nowhere = tmp_path / "no" / "such" / "dir" / "x.c3d"
    unwritable = run_cli("export", str(session["id"]), "-o", str(nowhere), "--url", session["url"])
    assert unwritable.returncode == 2
    assert "cannot write" in unwritable.stderr and "Traceback" not in unwritable.stderr
    assert not nowhere.parent.exists()
    (tmp_path / "a-file").write_text("not a folder")
    with pytest.raises(C3DWriteError, match="cannot write"):
        export_c3d(str(session["mcf"]), tmp_path / "a-file" / "x.c3d")
    (tmp_path / "notes.txt").write_text("not motion")
    with pytest.raises(ExportProblem, match="neither a BVH file nor a mocapbench frames"):
        export_c3d(str(tmp_path / "notes.txt"), tmp_path / "x.c3d")
    with pytest.raises(ExportProblem, match="no such file, and not a session id"):
        export_c3d(str(tmp_path / "absent.bvh"), tmp_path / "x.c3d")
    with pytest.raises(ExportProblem, match=r"must end in \.c3d"):
        export_c3d(str(session["mcf"]), tmp_path / "x.trc")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file", "notes.txt"]  # no partial
