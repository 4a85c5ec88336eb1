"""The report's "Table 1 (measured)" section: one column per session, side by side, from the
stored timing documents (a session without one says so)."""

from __future__ import annotations

import numpy as np

from mocapbench.daemon.report import timing_section
from mocapbench.daemon.results import json_ready
from mocapbench.daemon.timing import timing_text
from mocapbench.scoring.timing import timing_table


def _timing(drift_ppm: float) -> dict[str, object]:
    n = np.arange(2000)
    host = np.round((10.0 + n / 100.0 / (1 + drift_ppm * 1e-6)) * 1e9).astype(np.int64)
    table = timing_table(n, n / 100.0, host, nominal_rate_hz=100.0)
    return dict(json_ready(table.as_dict()))


def test_sessions_are_side_by_side_and_a_missing_table_is_said() -> None:
    html = "".join(timing_section({"ART": _timing(50.0), "Vicon": _timing(-20.0), "Old": None}))
    assert "<h2>Table 1 (measured)</h2>" in html
    assert "<th>ART</th><th>Vicon</th><th>Old</th>" in html
    assert "+50.00 ppm" in html and "-20.00 ppm" in html
    assert "no timing stored" in html


def test_the_terminal_text_names_every_measure() -> None:
    text = timing_text(_timing(50.0))
    for measure in (
        "drift (source vs host monotonic)",
        "clock jumps / resets",
        "transport jitter above the floor",
        "inter-arrival",
        "frames per wake-up",
        "update rate nominal / measured / delivered",
        "dropped / duplicated / out of order",
        "longest gap",
    ):
        assert measure in text
    assert "+50.00 ppm" in text
