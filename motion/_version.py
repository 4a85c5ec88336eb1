"""The installed software version, recorded with every score so it can be reproduced."""

from __future__ import annotations

from importlib import metadata

try:
    SOFTWARE_VERSION: str = metadata.version("mocapbench")
except metadata.PackageNotFoundError:  # running from a source tree that was never installed
    SOFTWARE_VERSION = "0+unknown"
