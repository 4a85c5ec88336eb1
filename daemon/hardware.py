"""Opening a station's hardware from its settings: the mocap source and the (safe) treadmill.

Both are opened by registry name, so a lab profile names a driver and a source the way it
would name a python-can interface; nothing here knows a vendor.
"""

from __future__ import annotations

import logging

from mocapbench.adapters.mocap.source import MocapSource, open_source
from mocapbench.adapters.treadmill.registry import load_profile, open_treadmill
from mocapbench.adapters.treadmill.safety import SafeTreadmill, SafetyLimits

from .settings import SourceSettings, TreadmillSettings

logger = logging.getLogger(__name__)

#: the shipped profile a driver uses when the lab profile names none
DEFAULT_TREADMILL_PROFILE = {
    "modbus-tcp": "generic-kmh",
    "modbus-rtu": "generic-kmh",
    "canopen": "canopen-vl",
}


def open_mocap_source(spec: SourceSettings) -> MocapSource:
    """The configured source, not yet connected (``async with`` connects it)."""
    return open_source(spec.name, **spec.options)


def safety_limits(spec: TreadmillSettings, time_scale: float = 1.0) -> SafetyLimits:
    """Speed cap and acceleration limit: lab profile, else the treadmill profile, else defaults.

    With emulated hardware running ``time_scale`` times faster, the acceleration limit in wall
    seconds grows by the same factor, so the ramp takes the same session time.
    """
    profile = load_profile(_profile_name(spec))
    section = profile.section("limits")
    accel = float(spec.accel_mps2 or section.get("accel_mps2", 0.2))
    return SafetyLimits(
        max_kmh=float(spec.max_kmh or section.get("max_kmh", 8.0)),
        accel_mps2=accel * time_scale,
    )


def open_safe_treadmill(spec: TreadmillSettings, time_scale: float = 1.0) -> SafeTreadmill:
    """The configured driver behind SafeTreadmill (not yet connected)."""
    profile = load_profile(_profile_name(spec))
    driver = open_treadmill(spec.driver, profile, **spec.connection)
    return SafeTreadmill(driver, safety_limits(spec, time_scale))


def _profile_name(spec: TreadmillSettings) -> str:
    return spec.profile or DEFAULT_TREADMILL_PROFILE.get(spec.driver, spec.driver)
