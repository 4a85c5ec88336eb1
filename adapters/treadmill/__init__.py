"""The Treadmill contract, the safety layer and the device drivers.

The rest of the system drives a belt only through :class:`SafeTreadmill`::

    from mocapbench.adapters.treadmill import SafeTreadmill, load_profile, open_treadmill

    driver = open_treadmill("modbus-tcp", load_profile("generic-kmh"), host="10.0.0.7")
    async with SafeTreadmill(driver) as belt:
        await belt.start()
        await belt.set_speed(4.0)

Drivers import their hardware libraries (pymodbus, pyserial, canopen) only when opened.
"""

from .contract import (
    BeltState,
    Treadmill,
    TreadmillError,
    TreadmillNoAnswer,
    TreadmillRefused,
    TreadmillStatus,
)
from .registry import (
    TreadmillProfile,
    load_profile,
    open_treadmill,
    register_treadmill,
    shipped_profile_names,
    treadmill_names,
)
from .safety import BeltLatched, ContactLost, SafeTreadmill, SafetyLimits, SpeedCapExceeded
from .steady import SteadyStateDetector

__all__ = [
    "BeltLatched",
    "BeltState",
    "ContactLost",
    "SafeTreadmill",
    "SafetyLimits",
    "SpeedCapExceeded",
    "SteadyStateDetector",
    "Treadmill",
    "TreadmillError",
    "TreadmillNoAnswer",
    "TreadmillProfile",
    "TreadmillRefused",
    "TreadmillStatus",
    "load_profile",
    "open_treadmill",
    "register_treadmill",
    "shipped_profile_names",
    "treadmill_names",
]
