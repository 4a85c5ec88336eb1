"""The optional ``vicon-sdk`` backend: without Vicon's ``vicon_dssdk`` (not on PyPI, absent
here) opening it says how to install it and nothing else breaks; its skeleton builder orders
segments as the pure-Python ``vicon`` source does."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from mocapbench.adapters.mocap.source import SourceError, open_source, source_names
from mocapbench.adapters.mocap.vicon.codec import SubjectInfo, SubjectSegment
from mocapbench.adapters.mocap.vicon.frames import subject_model
from mocapbench.adapters.mocap.vicon.sdk import ViconSdkSource, sdk_skeleton


@pytest.fixture
def sdk_absent(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """As on a machine without the SDK, even if one is installed here."""
    monkeypatch.setitem(sys.modules, "vicon_dssdk", None)
    monkeypatch.setitem(sys.modules, "vicon_dssdk.ViconDataStream", None)
    yield


def test_opening_without_the_sdk_says_how_to_install_it(sdk_absent: None) -> None:
    assert "vicon-sdk" in source_names()
    with pytest.raises(SourceError) as err:
        open_source("vicon-sdk", host="127.0.0.1:801")
    message = str(err.value)
    assert "\n" not in message
    assert "vicon_dssdk" in message and "Vicon DataStream SDK download" in message
    assert "not on PyPI" in message
    with pytest.raises(SourceError, match="vicon_dssdk"):
        ViconSdkSource()


def test_the_other_vicon_sources_do_not_need_the_sdk(sdk_absent: None) -> None:
    assert open_source("vicon", host="127.0.0.1:8801").name == "vicon"
    assert open_source("vicon-tracker").name == "vicon-tracker"


def test_record_with_vicon_sdk_is_a_one_line_error_without_the_sdk(tmp_path: Path) -> None:
    try:
        import vicon_dssdk  # type: ignore[import-not-found]  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("vicon_dssdk is installed here")
    result = subprocess.run(
        [
            sys.executable,
            "-c",
            "from mocapbench.daemon.cli import main; main()",
            "record",
            "--source",
            "vicon-sdk",
            "-o",
            str(tmp_path / "x.mcf"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "vicon_dssdk" in errors[0]
    assert "Traceback" not in result.stderr


def test_sdk_skeleton_orders_segments_as_the_vicon_source() -> None:
    # server order with a child listed before its parent's sibling subtree
    rows = [
        ("Hips", "", (0.0, 0.0, 950.0)),
        ("LeftUpLeg", "Hips", (90.0, 0.0, -50.0)),
        ("Spine", "Hips", (0.0, 0.0, 100.0)),
        ("LeftLeg", "LeftUpLeg", (0.0, 0.0, -420.0)),
        ("Head", "Spine", (0.0, 0.0, 300.0)),
    ]
    skeleton = sdk_skeleton(rows)
    ids = {name: i + 1 for i, (name, _, _) in enumerate(rows)}
    info = SubjectInfo(
        1,
        "S",
        tuple(SubjectSegment(ids.get(parent, 0), ids[name], name) for name, parent, _ in rows),
    )
    reference = subject_model(info, None).skeleton
    assert skeleton.names == reference.names and skeleton.parents == reference.parents
    assert skeleton.names == ("Hips", "LeftUpLeg", "LeftLeg", "Spine", "Head")
    np.testing.assert_allclose(skeleton.offsets[2], [0.0, 0.0, -0.42])  # mm -> m


def test_sdk_skeleton_refuses_forests() -> None:
    with pytest.raises(SourceError, match="one root"):
        sdk_skeleton([("A", "", (0, 0, 0)), ("B", "", (0, 0, 0))])
