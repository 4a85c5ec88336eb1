"""Post-processed exports attached to a real session: one short emulated OptiTrack session
(NatNet, vendor takes on), its stages "post-processed" the documented way (gap filling of
occluded and dropped samples, then a zero-phase 2nd-order Butterworth low-pass at 6 Hz on the
root position and the joint rotations) and written to BVH, imported back, matched by take
name and by time, scored like the live data and shown beside them; every refusal named."""

from __future__ import annotations

import itertools
import json
import re
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import butter, filtfilt

from mocapbench.adapters.capture.framefile import read_frame_file
from mocapbench.daemon.post_processed import (
    ImportProblem,
    OverlappingTakesError,
    UnmatchableError,
    WrongSessionError,
    WrongSkeletonError,
    import_exports,
    post_processing_record,
    score_post_processed,
)
from mocapbench.daemon.results import side_by_side
from mocapbench.daemon.salvage import latest_parameters
from mocapbench.daemon.session_scores import recorded_stages, usable_stages
from mocapbench.daemon.storage import Database
from mocapbench.motion import Take
from mocapbench.motion.bvh import write_bvh
from tests.recorded_session import run_cli, short_optitrack_session

POST_PROCESSING = "gap fill, Butterworth 6 Hz"


def post_process(take: Take, cutoff_hz: float = 6.0) -> Take:
    """Gap filling (every source frame from the first to the last, occluded and dropped
    samples interpolated), then Butterworth low-pass filtering (zero phase)."""
    frames = np.arange(take.frame[0], take.frame[-1] + 1)
    rate = take.rate_hz
    rotation = take.rotation.copy()
    for t in range(1, len(rotation)):  # one sign per joint along time, so filtering is fair
        flip = np.einsum("jc,jc->j", rotation[t], rotation[t - 1]) < 0
        rotation[t, flip] *= -1
    n_joints = take.skeleton.n_joints
    filled = np.empty((len(frames), n_joints, 4))
    for j in range(n_joints):
        ok = take.valid[:, j] & np.isfinite(rotation[:, j]).all(axis=1)
        for c in range(4):
            filled[:, j, c] = np.interp(frames, take.frame[ok], rotation[ok, j, c])
    ok = np.isfinite(take.root_position).all(axis=1) & take.valid[:, 0]
    root = np.stack(
        [np.interp(frames, take.frame[ok], take.root_position[ok, c]) for c in range(3)], axis=1
    )
    b, a = butter(2, cutoff_hz / (rate / 2))
    root = filtfilt(b, a, root, axis=0)
    filled = filtfilt(b, a, filled, axis=0)
    filled /= np.linalg.norm(filled, axis=-1, keepdims=True)
    return Take(
        skeleton=take.skeleton,
        time=take.time[0] + (frames - frames[0]) / rate,
        frame=frames.astype(np.int64),
        root_position=root,
        rotation=filled,
        valid=np.ones((len(frames), n_joints), dtype=bool),
        meta=replace(take.meta, source="post-processed", extra={}),
    )


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """One short OptiTrack session, and its stages post-processed (Take per stage name)."""
    tmp = tmp_path_factory.mktemp("post")
    settings, report = short_optitrack_session(tmp)
    db = Database.from_url(settings.storage.url)
    detail = db.session_detail(report.session_id)
    db.close()
    mcf = next(r for r in detail["recordings"] if r["format"] == "mcf")
    content = read_frame_file(Path(mcf["path"]))
    stages = usable_stages(recorded_stages(content), include_cut=False)
    return {
        "url": settings.storage.url,
        "id": report.session_id,
        "tmp": tmp,
        "takes": {s.name: post_process(s.take) for s in stages},
        "live": content.to_take(),
        "skeleton": content.skeleton,
        "vendor_takes": report.vendor_takes,
    }


def fresh_db(session: dict, tmp_path: Path) -> Database:
    """A copy of the session's database, so each test imports into an untouched session."""
    source = Path(session["url"].removeprefix("sqlite:///"))
    target = tmp_path / "copy.db"
    shutil.copy(source, target)
    for suffix in ("-wal", "-shm"):
        if Path(f"{source}{suffix}").exists():
            shutil.copy(f"{source}{suffix}", f"{target}{suffix}")
    db = Database.from_url(f"sqlite:///{target}")
    db.upgrade()
    return db


def export(take: Take, folder: Path, name: str) -> Path:
    path = folder / f"{name}.bvh"
    write_bvh(take, path)
    return path


def test_post_processing_record_is_structured() -> None:
    record = post_processing_record([POST_PROCESSING, "trim 0.5 s"], software="Motive 3.1")
    assert record["software"] == "Motive 3.1"
    assert [(a["step"], a["action"], a["parameters"]) for a in record["actions"]] == [
        (1, "gap fill", {}),
        (2, "Butterworth", {"Hz": 6.0}),
        (3, "trim", {"s": 0.5}),
    ]


def test_vendor_takes_were_named_after_the_session_stages(session: dict) -> None:
    sid = session["id"]
    assert session["vendor_takes"] == [f"{sid:06d}_4kmh", f"{sid:06d}_6kmh"]


def test_exports_named_by_take_are_matched_scored_and_shown_beside_the_live_scores(
    session: dict, tmp_path: Path
) -> None:
    sid = session["id"]
    paths = [export(t, tmp_path, f"{sid:06d}_{name}") for name, t in session["takes"].items()]
    db = fresh_db(session, tmp_path)
    result = import_exports(db, sid, paths, post_processing=[POST_PROCESSING], software="synth")
    assert [(m.path.name, m.stage.name, m.by) for m in result.matches] == [
        (f"{sid:06d}_4kmh.bvh", "4kmh", "name"),
        (f"{sid:06d}_6kmh.bvh", "6kmh", "name"),
    ]
    detail = db.session_detail(sid)
    imported = [r for r in detail["recordings"] if r["origin"] == "post-processed"]
    assert len(imported) == 2 and {r["format"] for r in imported} == {"bvh"}
    record = imported[0]["post_processing"]
    assert [a["action"] for a in record["actions"]] == ["gap fill", "Butterworth"]
    assert record["matched_by"] == "name" and record["software"] == "synth"
    stage_ids = {s["id"] for s in detail["stages"] if s["state"] == "completed"}
    assert {r["stage_id"] for r in imported} == stage_ids
    assert all(r["sha256"] and r["frames"] > 100 for r in imported)
    origins = [s["origin"] for s in detail["score_sets"]]
    assert origins == ["live", "post-processed"]
    # the same parameters as the live scores
    assert detail["score_sets"][1]["parameters"] == detail["score_sets"][0]["parameters"]
    rows = side_by_side(detail["score_sets"])
    pca = {(r["stage"], r["side"]): r for r in rows if r["measure"] == "pca_efficiency"}
    assert {stage for stage, _ in pca} == {"session", "4kmh", "6kmh"}
    for row in pca.values():
        assert row["difference"] == pytest.approx(row["post_processed"] - row["live"])
    # filtering removes jitter: post-processed steps are at least as consistent as live ones
    assert pca[("session", "mean")]["post_processed"] >= pca[("session", "mean")]["live"] - 0.01
    # scoring the stored exports again gives the stored score
    params = latest_parameters(detail)
    _, _, pooled, _ = score_post_processed(db, sid, params)
    stored = {
        (s["measure"], s["side"]): s["value"]
        for s in detail["score_sets"][1]["scores"]
        if s["stage_id"] is None
    }
    assert pooled.side_measures()["mean"]["pca_efficiency"] == pytest.approx(
        stored[("pca_efficiency", "mean")]
    )
    db.close()


def test_an_unnamed_export_is_matched_by_time(session: dict, tmp_path: Path) -> None:
    take = session["takes"]["6kmh"]
    # a trial the operator named himself, cut from the middle of the stage
    middle = take.slice(take.n_frames // 4, 3 * take.n_frames // 4)
    path = export(middle, tmp_path, "walking_trial_07")
    db = fresh_db(session, tmp_path)
    (match,) = import_exports(db, session["id"], [path], post_processing=[POST_PROCESSING]).matches
    assert (match.stage.name, match.by) == ("6kmh", "time")
    assert match.offset_s == pytest.approx(float(middle.time[0]), abs=0.1)
    assert match.rms_m is not None and match.rms_m < 0.01
    db.close()


def test_time_matching_finds_the_true_stride_whatever_the_cut() -> None:
    """The gait repeats every stride; where the cut falls against the coarse search grid must
    not make a neighbouring stride win (it did for every third cut before candidates were
    refined: 0.95 s off at 6 km/h)."""
    from mocapbench.daemon.post_processed import align
    from mocapbench.motion.walker import BeltSchedule, synthesize

    take = synthesize(BeltSchedule.of((6.0, 40)), rate_hz=120.0, profile="optitrack", seed=3)
    quarter = take.n_frames // 4
    errors = []
    for shift in range(0, 24, 2):  # 0.2 s of cuts: every phase of the 25 Hz grid, twice
        middle = take.slice(quarter + shift, 3 * quarter + shift)
        offset, rms, _ = align(take, post_process(middle))
        errors.append(offset - float(middle.time[0]))
        assert rms < 0.01
    assert max(abs(e) for e in errors) < 0.01, errors


def test_wrong_skeleton_is_refused(session: dict, tmp_path: Path) -> None:
    from mocapbench.motion.walker import skeleton_template, stream_frames

    skeleton = skeleton_template("vicon")  # another vendor's native skeleton
    frames = list(itertools.islice(stream_frames(4.0, skeleton="vicon", rate_hz=120.0), 600))
    sid = session["id"]
    path = export(Take.from_frames(skeleton, frames), tmp_path, f"{sid:06d}_4kmh")
    db = fresh_db(session, tmp_path)
    with pytest.raises(WrongSkeletonError, match="not the session's native skeleton"):
        import_exports(db, sid, [path])
    assert db.session_detail(sid)["score_sets"][-1]["origin"] == "live"  # nothing stored
    db.close()


def test_wrong_session_is_refused(session: dict, tmp_path: Path) -> None:
    other = session["id"] + 41
    path = export(session["takes"]["4kmh"], tmp_path, f"{other:06d}_4kmh")
    db = fresh_db(session, tmp_path)
    with pytest.raises(WrongSessionError, match=f"named for session {other}"):
        import_exports(db, session["id"], [path])
    db.close()


def test_overlapping_takes_are_refused(session: dict, tmp_path: Path) -> None:
    sid = session["id"]
    take = session["takes"]["4kmh"]
    named = export(take, tmp_path, f"{sid:06d}_4kmh")
    again = export(take.slice(100, take.n_frames - 100), tmp_path, "second_export")
    db = fresh_db(session, tmp_path)
    with pytest.raises(OverlappingTakesError, match="both record stage 4kmh"):
        import_exports(db, sid, [named, again])
    # one export of the whole session spans both stages
    whole = post_process(session["live"])
    with pytest.raises(OverlappingTakesError, match="spans stages 4kmh and 6kmh"):
        import_exports(db, sid, [export(whole, tmp_path, "everything")])
    db.close()


def test_an_export_of_another_walk_is_unmatchable(session: dict, tmp_path: Path) -> None:
    from mocapbench.motion.walker import stream_frames

    frames = itertools.islice(stream_frames(5.0, skeleton="optitrack", rate_hz=120, seed=9), 900)
    take = post_process(Take.from_frames(session["skeleton"], frames))
    path = export(take, tmp_path, "someone_else")
    db = fresh_db(session, tmp_path)
    with pytest.raises(UnmatchableError, match="nor found in its live recording"):
        import_exports(db, session["id"], [path])
    db.close()


def test_other_formats_and_c3d_of_markers_only_are_refused(session: dict, tmp_path: Path) -> None:
    import ezc3d

    db = fresh_db(session, tmp_path)
    trc = tmp_path / "take.trc"
    trc.write_text("PathFileType 4\n")
    with pytest.raises(ImportProblem, match="only BVH and C3D"):
        import_exports(db, session["id"], [trc])
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [120]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = ["LASI", "RASI"]
    c3d["data"]["points"] = np.ones((4, 2, 50))
    markers = tmp_path / f"{session['id']:06d}_4kmh.c3d"
    c3d.write(str(markers))
    with pytest.raises(ImportProblem, match="2 marker trajectories but no skeleton rotations"):
        import_exports(db, session["id"], [markers])
    db.close()


def test_c3d_with_segment_rotations_is_imported_like_bvh(session: dict, tmp_path: Path) -> None:
    import ezc3d

    sid = session["id"]
    take = session["takes"]["4kmh"]
    positions, orientations = take.global_poses()
    from scipy.spatial.transform import Rotation

    n_frames, n_joints = positions.shape[:2]
    matrices = np.zeros((n_frames, n_joints, 4, 4))
    matrices[..., :3, :3] = (
        Rotation.from_quat(orientations.reshape(-1, 4))
        .as_matrix()
        .reshape(n_frames, n_joints, 3, 3)
    )
    matrices[..., :3, 3] = positions * 1000.0  # mm
    matrices[..., 3, 3] = 1.0
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [take.rate_hz]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = ["marker"]
    c3d.add_parameter("POINT", "UNITS", "mm")
    c3d["data"]["points"] = np.ones((4, 1, n_frames))
    c3d["data"]["rotations"] = np.moveaxis(matrices, (0, 1), (3, 2))  # (4, 4, J, T)
    c3d.add_parameter("ROTATION", "LABELS", list(take.skeleton.names))
    path = tmp_path / f"{sid:06d}_4kmh.c3d"
    c3d.write(str(path))
    db = fresh_db(session, tmp_path)
    (match,) = import_exports(db, sid, [path], post_processing=[POST_PROCESSING]).matches
    assert (match.stage.name, match.by, match.format) == ("4kmh", "name", "c3d")
    np.testing.assert_allclose(match.take.global_positions(), positions, atol=1e-5)
    detail = db.session_detail(sid)
    assert detail["score_sets"][-1]["origin"] == "post-processed"
    db.close()


def test_import_results_and_report_on_the_command_line(session: dict, tmp_path: Path) -> None:
    sid = session["id"]
    paths = [export(t, tmp_path, f"{sid:06d}_{name}") for name, t in session["takes"].items()]
    db = fresh_db(session, tmp_path)
    url = db.url
    db.close()
    done = run_cli(
        "import", str(sid), *map(str, paths), "--post-processing", POST_PROCESSING, "--url", url
    )
    assert done.returncode == 0, done.stderr
    assert "matched by" in done.stdout and "live and post-processed" in done.stdout
    shown = run_cli("results", "--session", str(sid), "--json", "--url", url)
    assert shown.returncode == 0, shown.stderr
    (entry,) = json.loads(shown.stdout)["sessions"]
    assert {s["origin"] for s in entry["score_sets"]} == {"live", "post-processed"}
    assert any(r["measure"] == "pca_efficiency" for r in entry["live_vs_post_processed"])
    only = run_cli(
        "results", "--session", str(sid), "--origin", "post-processed", "--json", "--url", url
    )
    assert [s["origin"] for s in json.loads(only.stdout)["sessions"][0]["score_sets"]] == [
        "post-processed"
    ]
    for origin in ("live", "post-processed"):
        report = tmp_path / f"{origin}.html"
        made = run_cli("report", str(sid), "--origin", origin, "-o", str(report), "--url", url)
        assert made.returncode == 0, made.stderr
        page = report.read_text()
        assert f"Data: {origin}." in page and "Live and post-processed" in page
        stored = "post-processed" if origin == "post-processed" else "live"
        assert re.search(rf"read from stored score set \d+ \({stored}\)", page), origin
        checked = run_cli(
            "report", str(sid), "--origin", origin, "--verify", "-o", str(report), "--url", url
        )
        assert checked.returncode == 0, checked.stderr
        page = report.read_text()
        assert re.search(rf"reproduces stored score set \d+ \({stored}\)", page), origin
    again = run_cli("import", str(sid), str(paths[0]), "--url", url, "--post-processing", "x")
    assert again.returncode == 0  # a second import of a stage is another set, never overwrites
    wrong = run_cli("import", str(sid), str(tmp_path / "missing.bvh"), "--url", url)
    assert wrong.returncode == 2 and "no such file" in wrong.stderr
