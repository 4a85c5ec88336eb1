"""The `[session]` settings a lab leaves out are exactly the engine's own defaults."""

from __future__ import annotations

import dataclasses

from mocapbench.daemon.runner import engine_settings
from mocapbench.daemon.settings import SessionSettings, Settings
from mocapbench.protocol.engine_settings import EngineSettings


def test_an_empty_session_section_runs_the_engine_on_its_own_defaults() -> None:
    assert engine_settings(Settings(), None) == EngineSettings()


def test_every_engine_setting_a_lab_can_set_reaches_the_engine() -> None:
    engine_fields = {f.name for f in dataclasses.fields(EngineSettings)}
    shared = engine_fields & set(SessionSettings.model_fields)
    assert len(shared) >= 10
    changed = {}
    for name in shared:
        value = getattr(EngineSettings(), name)
        if isinstance(value, bool):
            changed[name] = not value
        elif isinstance(value, int | float):
            changed[name] = value * 2 if name != "max_drop_fraction" else 0.5
        else:
            changed[name] = "abort" if value == "repeat" else "repeat"
    settings = Settings(session=SessionSettings(**changed))
    engine = engine_settings(settings, None)
    assert {name: getattr(engine, name) for name in shared} == changed
