"""Default settings and lab profiles (TOML), shipped as package data."""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def config_path(name: str) -> Path:
    """Path of a shipped configuration file, e.g. ``config_path("default.toml")``."""
    return Path(str(resources.files(__name__).joinpath(name)))
