"""The soak (tests/soak.py, ``make soak``) cut to about two minutes: one source through one
``serve``, sessions back to back, every one done and scored with no frame lost, the samples
and the plot written, and a few thousand fuzz cases per codec run beside it."""

from __future__ import annotations

import json
from pathlib import Path

from soak import CODECS, main


def test_a_short_soak_ends_every_session_done_and_scored(tmp_path: Path) -> None:
    status = main(
        [
            "--minutes", "1.5", "--systems", "optitrack", "--time-scale", "4",
            "--fuzz-cases", "2000", "--out", str(tmp_path),
        ]
    )  # fmt: skip
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert status == 0, summary["not_done"]
    assert summary["sessions"] >= 1
    assert summary["done_and_scored"] == summary["sessions"]
    assert summary["frames"] > 0 and summary["frames_lost"] == 0
    assert {"optitrack station", "optitrack http"} <= set(summary["processes"])
    assert (tmp_path / "soak.png").stat().st_size > 0
    for codec in CODECS:  # every fuzz run ended and said how many cases it ran
        assert "2000" in summary["fuzz"][codec], summary["fuzz"][codec]
