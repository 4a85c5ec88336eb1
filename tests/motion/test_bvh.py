"""BVH reader/writer: real fixtures, the bvhio oracle, round trips, conversions, bad input."""

from __future__ import annotations

import random
import re
from pathlib import Path

import numpy as np
import pytest
from fixture_paths import BANDAI, bandai_files, require_fixtures
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mocapbench.motion import Skeleton, Take, TakeMeta
from mocapbench.motion.bvh import BVHError, format_bvh, parse_bvh, read_bvh, read_bvh_positions

CHANNELS_6 = "Xposition Yposition Zposition Zrotation Xrotation Yrotation"


def small_bvh(
    motion: str, frames: int = 2, channels: str = "CHANNELS 3 Zrotation Xrotation Yrotation"
) -> str:
    return f"""HIERARCHY
ROOT Hips
{{
\tOFFSET 0 90 0
\tCHANNELS 6 {CHANNELS_6}
\tJOINT LeftUpLeg
\t{{
\t\tOFFSET 10 -5 0
\t\t{channels}
\t\tEnd Site
\t\t{{
\t\t\tOFFSET 0 -40 0
\t\t}}
\t}}
}}
MOTION
Frames: {frames}
Frame Time: 0.01
{motion}"""


GOOD_MOTION = "0 90 0 0 0 0 10 20 30\n1 90 0 5 0 0 10 20 30\n"


# -- real data --------------------------------------------------------------------------------


def test_every_fixture_reads_in_metres_z_up() -> None:
    require_fixtures(BANDAI)
    files = bandai_files("dataset-2") + bandai_files("dataset-1")
    assert len(files) >= 20
    for path in files:
        take, positions = read_bvh_positions(path)
        assert take.meta.units == "cm" and take.meta.up == "y"
        assert take.rate_hz == 30.0
        assert take.skeleton.n_joints == 22
        head = positions[:, take.skeleton.index("Head"), 2]
        toes = positions[:, [take.skeleton.index("Toes_L"), take.skeleton.index("Toes_R")], 2]
        # a standing adult in metres, Z up: head about 1.5 m above the toes
        assert 1.3 < float(np.median(head - toes.min(axis=1))) < 1.9, path.name
        assert toes.min() > -0.05


def _bvhio_positions(path: Path, frames: list[int]) -> tuple[list[str], np.ndarray]:
    bvhio = pytest.importorskip("bvhio")
    root = bvhio.readAsHierarchy(str(path))
    layout = [joint for joint, _, _ in root.layout()]
    out = np.empty((len(frames), len(layout), 3))
    for row, frame in enumerate(frames):
        root.loadPose(frame)
        out[row] = [tuple(joint.PositionWorld) for joint in layout]
    return [joint.Name for joint in layout], out


def test_global_positions_agree_with_bvhio_on_every_fixture() -> None:
    """bvhio (PyGLM, float32) is the oracle: same positions within 1e-6 m plus its rounding."""
    require_fixtures(BANDAI)
    files = bandai_files("dataset-2") + bandai_files("dataset-1")
    worst = 0.0
    for path in files:
        take, ours = read_bvh_positions(path)
        frames = sorted({0, take.n_frames // 2, take.n_frames - 1})
        names, theirs_cm_yup = _bvhio_positions(path, frames)
        # file units (cm) and axes (Y up) to ours: (x, y, z) -> (x, -z, y), cm -> m
        theirs = theirs_cm_yup[..., [0, 2, 1]] * np.array([1.0, -1.0, 1.0]) * 0.01
        order = [take.skeleton.index(n) for n in names]
        error = np.abs(ours[frames][:, order] - theirs)
        # bvhio computes in float32: one ulp at the largest coordinate, per chain link
        ulp = np.spacing(np.float32(np.abs(theirs_cm_yup).max())) * 0.01 * 8
        assert error.max() <= 1e-6 + ulp, (path.name, error.max())
        worst = max(worst, float(error.max()))
    assert worst < 1e-5


def test_fixture_round_trip_keeps_positions() -> None:
    require_fixtures(BANDAI)
    for path in bandai_files("dataset-2")[:6]:
        take, positions = read_bvh_positions(path)
        again = parse_bvh(format_bvh(take))
        assert np.abs(again.global_positions() - positions).max() < 1e-6
        assert again.skeleton.names == take.skeleton.names


def test_short_fixture_is_read() -> None:
    path = BANDAI / "dataset-1" / "dataset-1_walk_normal_002.bvh"
    require_fixtures(path)
    assert read_bvh(path).n_frames == 31


# -- semantics on small files -------------------------------------------------------------------


def test_channel_order_and_position_channels_follow_the_file() -> None:
    take = parse_bvh(small_bvh(GOOD_MOTION), units="cm", up="y")
    # Z-X-Y listed: R = Rz(10) Rx(20) Ry(30), intrinsic, expressed in Z-up
    expected = Rotation.from_euler("ZXY", [10, 20, 30], degrees=True)
    change = Rotation.from_euler("x", 90, degrees=True)
    got = Rotation.from_quat(take.rotation[0, 1])
    assert (got * (change * expected * change.inv()).inv()).magnitude() < 1e-12
    # root position channels are the root's position (cm -> m, y-up -> z-up)
    assert np.allclose(take.root_position[1], [0.01, 0.0, 0.9])


def test_position_channels_overwrite_only_their_component() -> None:
    text = small_bvh("0 90 0 0 0 0 7\n0 90 0 0 0 0 8\n", channels="CHANNELS 1 Yposition")
    take = parse_bvh(text, units="m", up="z")
    assert take.local_translation is not None
    assert np.allclose(take.local_translation[:, 1], [[10, 7, 0], [10, 8, 0]])


def test_tabs_crlf_and_braces_on_name_lines() -> None:
    text = small_bvh(GOOD_MOTION).replace("\n", "\r\n").replace("Hips\r\n{", "Hips {")
    take = parse_bvh(text)
    assert take.n_frames == 2 and take.skeleton.names == ("Hips", "LeftUpLeg")
    assert len(take.skeleton.end_site_parents) == 1


def test_units_and_up_conversion_give_the_same_canonical_positions() -> None:
    cm_y = parse_bvh(small_bvh(GOOD_MOTION), units="cm", up="y").global_positions()
    # the same motion written in metres with Z up: swap axes as Y-up -> Z-up does
    mz = small_bvh(GOOD_MOTION).replace("OFFSET 0 90 0", "OFFSET 0 0 0.9")
    mz = mz.replace("OFFSET 10 -5 0", "OFFSET 0.1 0 -0.05").replace(
        "OFFSET 0 -40 0", "OFFSET 0 0 -0.4"
    )
    rows = []
    for line in GOOD_MOTION.strip().splitlines():
        v = [float(x) for x in line.split()]
        pos = np.array(v[:3]) * 0.01
        pos = [pos[0], -pos[2], pos[1]]
        rows.append(" ".join(map(str, [*pos, *v[3:]])))
    # rotations must be re-expressed too: convert through scipy and write as Z X Y
    change = Rotation.from_euler("x", 90, degrees=True)
    out_rows = []
    for line, row in zip(GOOD_MOTION.strip().splitlines(), rows, strict=True):
        v = [float(x) for x in line.split()]
        angles = []
        for joint in range(2):
            r = Rotation.from_euler("ZXY", v[3 + 3 * joint : 6 + 3 * joint], degrees=True)
            angles += list((change * r * change.inv()).as_euler("ZXY", degrees=True))
        out_rows.append(" ".join(map(str, [*row.split()[:3], *angles])))
    mz = mz.split("Frame Time: 0.01\n")[0] + "Frame Time: 0.01\n" + "\n".join(out_rows) + "\n"
    m_z = parse_bvh(mz, units="m", up="z").global_positions()
    assert np.abs(cm_y - m_z).max() < 1e-9


def test_auto_units_and_up() -> None:
    take = parse_bvh(small_bvh(GOOD_MOTION))
    assert (take.meta.units, take.meta.up) == ("cm", "y")
    assert (
        parse_bvh(small_bvh(GOOD_MOTION).replace("OFFSET 0 -40 0", "OFFSET 0 -900 0")).meta.units
        == "mm"
    )


# -- bad input: one clear error naming the line and the cause -----------------------------------


@pytest.mark.parametrize(
    ("text", "line", "cause"),
    [
        (small_bvh("0 90 0 0 0 0 10 20 30\n"), 19, "truncated MOTION"),
        (small_bvh("0 90 0 0 0 0 10 20\n1 90 0 5 0 0 10 20 30\n"), 19, "has 8 values"),
        (small_bvh("0 90 0 0 0 0 10 x 30\n1 90 0 5 0 0 10 20 30\n"), 19, "not a number: 'x'"),
        (small_bvh("", frames=0), 17, "zero frames"),
        (
            small_bvh(GOOD_MOTION, channels="CHANNELS 3 Zrotation Xrotation Wrotation"),
            9,
            "unknown channel 'Wrotation'",
        ),
        (
            small_bvh(GOOD_MOTION).replace("JOINT LeftUpLeg", "JOINT Hips"),
            6,
            "duplicate joint name 'Hips'",
        ),
        (
            small_bvh(GOOD_MOTION, channels="CHANNELS 4 Zrotation Xrotation Yrotation"),
            10,
            "unknown channel 'End'",
        ),
        (
            small_bvh(GOOD_MOTION).replace("OFFSET 10 -5 0", "OFFSET 10 -5 zero"),
            8,
            "must be a number",
        ),
        (small_bvh("0 90 0 0 0 0 10 20 30\n1 90 0 5 0 0 10 20 nan\n"), 20, "non-finite"),
        (small_bvh(GOOD_MOTION + "1 2 3 4 5 6 7 8 9\n"), 21, "header declares 2"),
        ("HIERARCHY\nROOT A\n{\n OFFSET 0 0 0\n", 4, "not closed"),
        ("", 1, "empty file"),
    ],
)
def test_bad_input_names_line_and_cause(text: str, line: int, cause: str) -> None:
    with pytest.raises(BVHError) as info:
        parse_bvh(text, source="bad.bvh")
    message = str(info.value)
    assert cause in message
    assert message.startswith(f"bad.bvh:{line}:"), message
    assert info.value.line == line


def test_mutated_fixtures_raise_only_bvherror() -> None:
    """Mutations of a real file (token swaps, deleted and duplicated lines, truncation) are
    either read or rejected with a BVHError — nothing else escapes."""
    path = BANDAI / "dataset-2" / "dataset-2_walk_normal_001.bvh"
    require_fixtures(path)
    original = path.read_text().splitlines()
    rng = random.Random(7)
    garbage = ["", "x", "{", "}", "1e999", "nan", "JOINT", "CHANNELS", "-", "3.2.1", "End Site"]
    outcomes = {"read": 0, "rejected": 0}
    for _ in range(150):
        lines = list(original)
        kind = rng.randrange(4)
        i = rng.randrange(len(lines))
        if kind == 0:
            tokens = lines[i].split() or [""]
            tokens[rng.randrange(len(tokens))] = rng.choice(garbage)
            lines[i] = " ".join(tokens)
        elif kind == 1:
            del lines[i]
        elif kind == 2:
            lines.insert(i, lines[rng.randrange(len(lines))])
        else:
            lines = lines[:i]
        try:
            parse_bvh("\n".join(lines))
            outcomes["read"] += 1
        except BVHError as exc:
            assert re.search(r":\d+: |<bvh>: ", str(exc)), str(exc)
            outcomes["rejected"] += 1
    assert outcomes["rejected"] > 50


# -- property tests on generated hierarchies ------------------------------------------------------


@st.composite
def takes(draw: st.DrawFn, depth_first: bool = False) -> Take:
    n_joints = draw(st.integers(1, 8))
    if depth_first:  # a chain: index order is the order BVH lists it
        parents = [-1, *range(n_joints - 1)]
    else:
        parents = [-1] + [draw(st.integers(0, j - 1)) for j in range(1, n_joints)]
    offsets = np.array(
        draw(st.lists(st.tuples(*[st.floats(-0.5, 0.5)] * 3), min_size=n_joints, max_size=n_joints))
    )
    n_frames = draw(st.integers(1, 5))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    translated = draw(st.booleans())
    skeleton = Skeleton(tuple(f"j{k}" for k in range(n_joints)), tuple(parents), offsets)
    return Take(
        skeleton=skeleton,
        time=np.arange(n_frames) / 100.0,
        frame=np.arange(n_frames),
        root_position=rng.uniform(-3, 3, (n_frames, 3)),
        rotation=Rotation.random(n_frames * n_joints, random_state=seed)
        .as_quat()
        .reshape(n_frames, n_joints, 4),
        valid=np.ones((n_frames, n_joints), bool),
        meta=TakeMeta(rate_hz=100.0),
        local_translation=rng.uniform(-0.5, 0.5, (n_frames, n_joints, 3)) if translated else None,
    )


@settings(max_examples=60, deadline=None)
@given(take=takes(), units=st.sampled_from(["m", "cm", "mm"]), up=st.sampled_from(["y", "z"]))
def test_write_read_round_trip_on_generated_hierarchies(take: Take, units: str, up: str) -> None:
    again = parse_bvh(format_bvh(take, units=units, up=up), units=units, up=up)  # type: ignore[arg-type]
    # BVH lists joints depth first, so compare joint by name
    order = [again.skeleton.index(name) for name in take.skeleton.names]
    assert [again.skeleton.parents[j] for j in order][1:] == [
        order[p] for p in take.skeleton.parents[1:]
    ]
    assert np.abs(again.global_positions()[:, order] - take.global_positions()).max() < 1e-6


@settings(max_examples=40, deadline=None)
@given(take=takes(depth_first=True), order=st.permutations(["Xrotation", "Yrotation", "Zrotation"]))
def test_any_rotation_order_matches_scipy(take: Take, order: list[str]) -> None:
    """A file written in any rotation order gives the rotations scipy composes for that order."""
    text = format_bvh(take, units="m", up="z")
    seq = "".join(c[0] for c in order)
    lines = text.splitlines()
    start = lines.index("MOTION") + 3
    header = "\n".join(lines[:start]).replace("Zrotation Xrotation Yrotation", " ".join(order))
    rows = []
    rot = Rotation.from_quat(take.rotation.reshape(-1, 4))
    angles = rot.as_euler(seq, degrees=True).reshape(take.n_frames, take.skeleton.n_joints, 3)
    for t, line in enumerate(lines[start:]):
        values = line.split()
        out, k = [], 0
        for j in range(take.skeleton.n_joints):
            n_pos = 3 if j == 0 or take.local_translation is not None else 0
            out += values[k : k + n_pos] + [f"{a:.9f}" for a in angles[t, j]]
            k += n_pos + 3
        rows.append(" ".join(out))
    again = parse_bvh(header + "\n" + "\n".join(rows) + "\n", units="m", up="z")
    assert np.abs(again.global_positions() - take.global_positions()).max() < 1e-6


# -- up axis and units from the body, not from placement OFFSETs --------------------------------

OFFSET_LINE = re.compile(r"^(\s*OFFSET)\s+(\S+)\s+(\S+)\s+(\S+)\s*$", re.MULTILINE)


def _shift_offsets(text: str, count: int, shift: tuple[float, float, float]) -> str:
    """``text`` with the first ``count`` OFFSET lines (root, then pelvis) moved by ``shift``."""
    matches = list(OFFSET_LINE.finditer(text))[:count]
    for match in reversed(matches):
        moved = [float(match.group(k + 2)) + shift[k] for k in range(3)]
        line = f"{match.group(1)} {moved[0]:.6f} {moved[1]:.6f} {moved[2]:.6f}"
        text = text[: match.start()] + line + text[match.end() :]
    return text


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("metres", [-6.0, -1.5, 2.0, 4.27, 9.0])
def test_auto_up_and_units_ignore_root_and_pelvis_offsets_of_the_fixtures(
    axis: int, metres: float
) -> None:
    """A Y-up BVH whose root -> pelvis OFFSET carries the start position in the room (the
    issue's ``OFFSET 4.59 91.49 -427.24``, cm) must still read as Y up, in centimetres."""
    require_fixtures(BANDAI)
    rng = random.Random(axis * 100 + int(metres * 10))
    path = rng.choice(bandai_files("dataset-2"))
    text = path.read_text()
    original = parse_bvh(text, units="cm", up="y").global_positions()
    shift = [0.0, 0.0, 0.0]
    shift[axis] = metres * 100.0  # the file is in centimetres
    for count in (1, 2):  # the root's OFFSET, then the root's and the pelvis's
        take = parse_bvh(_shift_offsets(text, count, (shift[0], shift[1], shift[2])))
        assert (take.meta.up, take.meta.units) == ("y", "cm"), (path.name, count)
        # the fixtures' position channels place every joint, so positions stay the same
        assert np.abs(take.global_positions() - original).max() < 1e-9


@pytest.mark.parametrize("up", ["y", "z"])
@pytest.mark.parametrize("units", ["m", "cm", "mm"])
@pytest.mark.parametrize("shift_m", [(3.0, 0.0, 0.0), (0.0, -4.0, 0.0), (0.0, 0.0, 7.5)])
def test_auto_up_and_units_of_a_written_walk_ignore_the_root_offset(
    up: str, units: str, shift_m: tuple[float, float, float]
) -> None:
    from mocapbench.motion.bvh import METRES_PER_UNIT
    from mocapbench.motion.walker import BeltSchedule, Stage, synthesize

    take = synthesize(BeltSchedule((Stage(4.0, 6),)), skeleton="vicon", rate_hz=60.0, seed=3)
    text = format_bvh(take, units=units, up=up)
    scale = 1.0 / METRES_PER_UNIT[units]
    shifted = _shift_offsets(text, 1, (shift_m[0] * scale, shift_m[1] * scale, shift_m[2] * scale))
    read = parse_bvh(shifted)
    assert (read.meta.up, read.meta.units) == (up, units)
    assert np.abs(read.global_positions() - take.global_positions()).max() < 1e-6


def _tilted_rest_pose(take: Take, tilt: Rotation) -> Take:
    """The same motion with every bone of the rest pose turned by ``tilt``: offsets R·o, local
    rotations R·q·R⁻¹ (the root's q·R⁻¹), so the global positions do not change."""
    sk = take.skeleton
    ends = np.array(sk.end_site_offsets).reshape(-1, 3)
    skeleton = Skeleton(
        sk.names,
        sk.parents,
        tilt.apply(np.array(sk.offsets)),
        sk.end_site_parents,
        tilt.apply(ends) if len(ends) else ends,
    )
    turned = np.empty_like(take.rotation)
    for j in range(sk.n_joints):
        local = Rotation.from_quat(take.rotation[:, j])
        turned[:, j] = (local * tilt.inv() if j == 0 else tilt * local * tilt.inv()).as_quat()
    return Take(skeleton, take.time, take.frame, take.root_position, turned, take.valid, take.meta)


@pytest.mark.parametrize("up", ["y", "z"])
def test_an_ambiguous_rest_pose_is_decided_by_the_motion(up: str) -> None:
    """Bones tilted 45° between Y and Z in the rest pose (the motion stands them up): the rest
    pose cannot say which axis is up, the feet on the floor can — on a treadmill too."""
    from mocapbench.motion.walker import BeltSchedule, Stage, synthesize

    take = synthesize(BeltSchedule((Stage(4.0, 8),)), skeleton="vicon", rate_hz=60.0, seed=5)
    tilted = _tilted_rest_pose(take, Rotation.from_euler("x", 45, degrees=True))
    assert np.abs(tilted.global_positions() - take.global_positions()).max() < 1e-9
    read = parse_bvh(format_bvh(tilted, units="cm", up=up))
    assert read.meta.up == up
    assert np.abs(read.global_positions() - take.global_positions()).max() < 1e-6
