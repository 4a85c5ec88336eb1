"""Table 1 (measured) of a whole session: computed from the closed frames file at the end,
stored with the recording, shown by ``results --json``, the API's session detail and the
report, and given again by ``mocapbench timing FILE.mcf`` from the file alone."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

from typer.testing import CliRunner

from mocapbench.daemon.cli import _register_commands, app
from mocapbench.daemon.live_demo import demo_settings, run_system
from mocapbench.daemon.report import render_report
from mocapbench.daemon.settings import Settings, StorageSettings
from mocapbench.daemon.storage import Database
from mocapbench.daemon.stored_scores import report_document
from mocapbench.daemon.timing import session_timing

TIME_SCALE = 4.0


def test_a_session_stores_its_timing_table_and_the_file_gives_it_again(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'lab.db'}"
    base = demo_settings(Settings(), tmp_path, TIME_SCALE, "short")
    session = base.session.model_copy(update={"rate_tolerance": 0.25})
    settings = base.model_copy(update={"storage": StorageSettings(url=url), "session": session})
    db = Database.from_url(url)
    db.upgrade()
    try:
        report = asyncio.run(run_system("optitrack", settings, db))
        assert report.state == "done", report.reason
        detail = db.session_detail(report.session_id)
        stored = session_timing(detail)
        document = report_document(db, [report.session_id])
    finally:
        db.close()
    assert stored is not None and "error" not in stored
    assert report.timing == stored  # what `session run` prints at the end
    frames_row = next(r for r in detail["recordings"] if r["format"] == "mcf")
    assert stored["frames"] == frames_row["frames"]  # every frame of the recording
    assert stored["clock"] == "timestamp"  # NatNet's frame timestamp
    assert stored["jumps"] == 0 and stored["resets"] == 0
    # the frame numbers missing from the file: what the client's health saw dropped, and the
    # late frames it discarded (a loaded machine drops some at 4 x 120 frames/s)
    health = frames_row["health"]
    print({k: health[k] for k in ("dropped", "late", "duplicates", "queue_overflows")})
    assert stored["dropped"] == health["dropped"] + health["late"] + health["queue_overflows"]
    assert stored["duplicated"] == 0
    # no drift is asserted here: the emulator paces against the host's clock, but at 4 x 120
    # frames/s on a loaded machine it falls behind for whole seconds, and the table then
    # rightly measures its frames as late (tests/adapters/mocap/dtrack/test_dtrack_timing.py
    # measures injected drift back); the model is consistent with itself:
    rate = (1 + stored["drift_ppm"] * 1e-6) / stored["source_period_s"]
    assert stored["measured_rate_hz"] == rate
    assert stored["nominal_rate_hz"] == TIME_SCALE * 120.0

    # the static phase: the emulated subject cannot stand (the walker has no standing pose and
    # walks in place on a stopped belt at 0.6 km/h), and the table must say so rather than
    # call the motion jitter
    static = stored["static"]
    assert "error" not in static, static
    assert static["still"] is False and "not standing still" in static["note"]
    assert static["fastest_joint_speed_mps"] > 0.1  # a foot, stepping

    _register_commands()
    runner = CliRunner()
    path = frames_row["path"]
    again = runner.invoke(app, ["timing", path, "--json"])
    assert again.exit_code == 0, again.output
    assert json.loads(again.output) == stored  # reproduced from the file alone
    text = runner.invoke(app, ["timing", path])
    assert text.exit_code == 0 and "Table 1 (measured)" in text.output
    assert "drift (source vs host monotonic)" in text.output

    results = runner.invoke(
        app, ["results", "--session", str(report.session_id), "--json", "--url", url]
    )
    assert results.exit_code == 0, results.output
    assert json.loads(results.output)["sessions"][0]["timing"] == stored

    html = render_report(document)
    assert document["timing"] == {"OptiTrack": stored}  # by the system's label
    assert "<h2>Table 1 (measured)</h2>" in html
    assert f"{stored['drift_ppm']:+.2f} ppm" in html
