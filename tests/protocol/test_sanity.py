"""Coordinate and anatomy sanity: the synthetic walker as each system streams it is green, and
each fault a lab meets (Y-up, centimetres, mirrored axes, swapped labels, a stretched bone)
is caught and named; the real walking fixtures are green."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from fixture_paths import BANDAI, bandai_files, require_fixtures
from scipy.spatial.transform import Rotation

from mocapbench.motion import Frame, Skeleton
from mocapbench.motion.bvh import read_bvh
from mocapbench.motion.walker import skeleton_template, stream_frames
from mocapbench.protocol.sanity import check_coordinates, red_items
from mocapbench.scoring.joints import name_words

SYSTEMS = ["optitrack", "vicon", "art", "captury"]


def walker(system: str) -> tuple[Skeleton, list[Frame]]:
    frames = stream_frames(0.6, skeleton=system, rate_hz=60.0, profile=system)
    return skeleton_template(system), list(itertools.islice(frames, 120))


def red_keys(skeleton: Skeleton, frames: list[Frame]) -> list[str]:
    return [item.key for item in red_items(check_coordinates(skeleton, frames))]


def _side(name: str) -> str | None:
    words = name_words(name)
    if any(w in ("left", "l") for w in words):
        return "left"
    if any(w in ("right", "r") for w in words):
        return "right"
    return None


def left_right_pairs(skeleton: Skeleton) -> list[int]:
    """A permutation of joints that exchanges each left joint with its right twin."""
    order = list(range(skeleton.n_joints))
    rest = {
        j: [w for w in name_words(n) if w not in ("left", "l", "right", "r")]
        for j, n in enumerate(skeleton.names)
    }
    for j, name in enumerate(skeleton.names):
        if _side(name) != "left":
            continue
        twin = next(
            k
            for k, other in enumerate(skeleton.names)
            if _side(other) == "right" and rest[k] == rest[j]
        )
        order[j], order[twin] = twin, j
    return order


@pytest.mark.parametrize("system", SYSTEMS)
def test_clean_walker_is_green(system: str) -> None:
    skeleton, frames = walker(system)
    items = check_coordinates(skeleton, frames)
    assert all(item.ok for item in items), [i for i in items if not i.ok]


@pytest.mark.parametrize("system", SYSTEMS)
def test_y_up_is_named_with_the_up_axis_setting(system: str) -> None:
    skeleton, frames = walker(system)
    to_y_up = Rotation.from_euler("x", -90, degrees=True)  # canonical +Z becomes +Y
    turned = [
        dataclasses.replace(
            f,
            position=to_y_up.apply(f.position),
            orientation=(to_y_up * Rotation.from_quat(f.orientation)).as_quat(),
        )
        for f in frames
    ]
    items = {i.key: i for i in check_coordinates(skeleton, turned)}
    assert red_keys(skeleton, turned) == ["up_axis"]
    assert "+Y" in items["up_axis"].detail and "up_axis=y" in items["up_axis"].fix


@pytest.mark.parametrize("system", SYSTEMS)
def test_centimetres_are_named(system: str) -> None:
    skeleton, frames = walker(system)
    scaled = [dataclasses.replace(f, position=f.position * 100.0) for f in frames]
    items = {i.key: i for i in check_coordinates(skeleton, scaled)}
    assert red_keys(skeleton, scaled) == ["units"]
    assert "centimetres" in items["units"].detail and "metres" in items["units"].fix


@pytest.mark.parametrize("system", SYSTEMS)
def test_positions_converted_but_orientations_not_are_named(system: str) -> None:
    """The driver bug of ros-drivers/mocap_optitrack#56: positions turned from the server's
    Y-up axes into ours, orientations left in the server's axes (R_server = C R C^T). A
    subject facing the lab's Y axis (a treadmill along it): every segment is turned 90 deg
    about the vertical, which the unconverted orientations turn about a horizontal axis."""
    skeleton, frames = walker(system)
    facing_y = Rotation.from_euler("z", 90, degrees=True)
    turned = [
        dataclasses.replace(
            f,
            position=facing_y.apply(f.position),
            orientation=(facing_y * Rotation.from_quat(f.orientation)).as_quat(),
        )
        for f in frames
    ]
    assert red_keys(skeleton, turned) == []  # facing another way is no fault
    to_y_up = Rotation.from_euler("x", -90, degrees=True)
    unconverted = [
        dataclasses.replace(
            f,
            orientation=(to_y_up * Rotation.from_quat(f.orientation) * to_y_up.inv()).as_quat(),
        )
        for f in turned
    ]
    items = {i.key: i for i in check_coordinates(skeleton, unconverted)}
    assert red_keys(skeleton, unconverted) == ["frames_consistent"]
    assert "different axis conventions" in items["frames_consistent"].detail


@pytest.mark.parametrize("system", SYSTEMS)
def test_mirrored_axes_are_a_handedness_fault(system: str) -> None:
    """A stream whose x axis is flipped: positions, orientations and its skeleton alike."""
    skeleton, frames = walker(system)
    flip = np.diag([-1.0, 1.0, 1.0])

    def mirrored(q: np.ndarray) -> np.ndarray:
        return Rotation.from_matrix(flip @ Rotation.from_quat(q).as_matrix() @ flip).as_quat()

    frames = [
        dataclasses.replace(f, position=f.position @ flip, orientation=mirrored(f.orientation))
        for f in frames
    ]
    skeleton = dataclasses.replace(
        skeleton, offsets=skeleton.offsets @ flip, end_site_offsets=skeleton.end_site_offsets @ flip
    )
    assert red_keys(skeleton, frames) == ["handedness"]


@pytest.mark.parametrize("system", SYSTEMS)
def test_swapped_left_right_labels_are_named(system: str) -> None:
    skeleton, frames = walker(system)
    swap = left_right_pairs(skeleton)
    frames = [
        dataclasses.replace(
            f, position=f.position[swap], orientation=f.orientation[swap], valid=f.valid[swap]
        )
        for f in frames
    ]
    items = {i.key: i for i in check_coordinates(skeleton, frames)}
    assert red_keys(skeleton, frames) == ["left_right"]
    assert "swapped" in items["left_right"].detail


@pytest.mark.parametrize("system", SYSTEMS)
def test_a_stretching_shin_is_named(system: str) -> None:
    skeleton, frames = walker(system)
    foot = next(
        j for j, n in enumerate(skeleton.names) if _side(n) == "left" and "foot" in name_words(n)
    )
    below = {foot}
    for j, parent in enumerate(skeleton.parents):
        if parent in below:
            below.add(j)
    moved = sorted(below)
    stretched = []
    for i, f in enumerate(frames):
        position = f.position.copy()
        position[moved] += [0.0, 0.0, -0.001 * i]  # 12 cm longer after 2 s
        stretched.append(dataclasses.replace(f, position=position))
    items = {i.key: i for i in check_coordinates(skeleton, stretched)}
    assert red_keys(skeleton, stretched) == ["bone_lengths"]
    assert skeleton.names[foot] in items["bone_lengths"].detail


def test_real_walking_fixtures_are_green() -> None:
    require_fixtures(BANDAI)
    for path in bandai_files("dataset-1") + bandai_files("dataset-2"):
        take = read_bvh(path)
        frames = list(itertools.islice(take.frames(), 90))
        translating = []
        if take.local_translation is not None:  # joints with position channels keep no length
            spread = np.ptp(take.local_translation, axis=0).max(axis=1)
            translating = [j for j in range(1, take.skeleton.n_joints) if spread[j] > 1e-6]
        items = check_coordinates(take.skeleton, frames, translating_joints=translating)
        assert all(item.ok for item in items), (path.name, [i for i in items if not i.ok])


def test_an_up_axis_no_setting_converts_names_the_servers_setting() -> None:
    skeleton, frames = walker("optitrack")
    to_x_up = Rotation.from_euler("y", 90, degrees=True)  # canonical +Z becomes +X
    turned = [
        dataclasses.replace(
            f,
            position=to_x_up.apply(f.position),
            orientation=(to_x_up * Rotation.from_quat(f.orientation)).as_quat(),
        )
        for f in frames
    ]
    items = {i.key: i for i in check_coordinates(skeleton, turned)}
    assert "+X" in items["up_axis"].detail
    assert (
        "up_axis=" not in items["up_axis"].fix
        and "server's streaming up axis" in items["up_axis"].fix
    )


def test_left_and_right_are_judged_against_the_walking_direction_once_walking() -> None:
    skeleton = skeleton_template("optitrack")
    walking = list(itertools.islice(stream_frames(4.0, skeleton="optitrack", rate_hz=60.0), 180))
    standing = [dataclasses.replace(walking[0], frame_number=k) for k in range(60)]
    verdicts = {
        name: {i.key: i for i in check_coordinates(skeleton, frames)}
        for name, frames in (("walking", walking), ("standing", standing))
    }
    assert verdicts["walking"]["left_right"].ok is True
    assert "walking direction" in verdicts["walking"]["left_right"].detail
    assert verdicts["standing"]["left_right"].ok is True
    assert "toes point" in verdicts["standing"]["left_right"].detail
    swap = left_right_pairs(skeleton)
    swapped = [
        dataclasses.replace(
            f, position=f.position[swap], orientation=f.orientation[swap], valid=f.valid[swap]
        )
        for f in walking
    ]
    item = {i.key: i for i in check_coordinates(skeleton, swapped)}["left_right"]
    assert item.ok is False and "walking direction" in item.detail


def test_where_the_toes_and_the_walk_disagree_the_walk_decides() -> None:
    # positions turned 180 deg about the vertical, orientations not: the subject walks
    # towards -X with its left foot at -Y (its left), while its toes, through the unturned
    # orientations, still point +X (which would put that foot on its right)
    skeleton = skeleton_template("optitrack")
    frames = list(itertools.islice(stream_frames(4.0, skeleton="optitrack", rate_hz=60.0), 180))
    turned = Rotation.from_euler("z", 180, degrees=True)
    moved = [dataclasses.replace(f, position=turned.apply(f.position)) for f in frames]
    items = {i.key: i for i in check_coordinates(skeleton, moved)}
    assert items["left_right"].ok is True and "walking direction" in items["left_right"].detail
    assert items["frames_consistent"].ok is False  # the orientations are what is wrong
