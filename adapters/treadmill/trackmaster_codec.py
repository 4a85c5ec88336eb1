"""The Trackmaster-style one-byte-opcode serial protocol (also Woodway, Medisoft): pure bytes.

Host sends one opcode byte, plus four ASCII digits for set-speed and set-elevation; the
controller answers only when asked: an acknowledgement byte (opcode + 0x10) for commands, or a
reply byte (opcode + 0x10) followed by data for requests. Speeds are tenths of a mph, so
4 km/h is commanded as 2.5 mph = 4.023 km/h (see ../shared/research/treadmill.md §2.1, §8).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .contract import KMH_PER_MPH, TreadmillError

START_WITH_WATCHDOG = 0xA0  # "Communication Disconnect Stop" enabled: the only start we send
START_WITHOUT_WATCHDOG = 0xA1  # never sent; an emulator accepts it to test that we refuse it
STOP = 0xA2
SET_SPEED = 0xA3
SET_ELEVATION = 0xA4
AUTO_STOP = 0xAA
STATUS = 0xC0
ACTUAL_SPEED = 0xC1
ACTUAL_ELEVATION = 0xC2
SET_SPEED_READBACK = 0xC3
SET_ELEVATION_READBACK = 0xC4

ERROR_MASTER_TIMEOUT = 0xBD  # Woodway: the watchdog stopped the belt
ERROR_OUT_OF_RANGE = 0xBE
ERROR_ILLEGAL_COMMAND = 0xBF
ERRORS = {
    ERROR_MASTER_TIMEOUT: "master timeout (the device watchdog stopped the belt)",
    ERROR_OUT_OF_RANGE: "input data out of range",
    ERROR_ILLEGAL_COMMAND: "illegal or unrecognised command",
}

BELT_STOPPED = 0x31
BELT_RUNNING_WATCHDOG = 0x32
BELT_RUNNING_NO_WATCHDOG = 0x33

MPH_TENTH_KMH = 0.1 * KMH_PER_MPH
WATCHDOG_S = 0.5  # CDS: stops the belt when no command arrives within 0.5 s

#: data bytes that follow the opcode (host -> device)
REQUEST_DATA = {SET_SPEED: 4, SET_ELEVATION: 4}
#: data bytes that follow the reply byte (device -> host)
REPLY_DATA = {
    STATUS: 1,
    ACTUAL_SPEED: 4,
    ACTUAL_ELEVATION: 4,
    SET_SPEED_READBACK: 4,
    SET_ELEVATION_READBACK: 4,
}
#: accepted and acknowledged, but without effect (time, protocol, stage, reset, weight)
ACCEPTED_NOT_IMPLEMENTED = range(0xA5, 0xAA)


class TrackmasterCodecError(TreadmillError):
    """Bytes that are not a valid Trackmaster-protocol message."""


def reply_byte(opcode: int) -> int:
    return opcode + 0x10


def encode_speed(kmh: float) -> bytes:
    """Four ASCII digits of tenths of a mph (forward), e.g. 4 km/h -> b"0025"."""
    if not math.isfinite(kmh) or kmh < 0:
        raise TrackmasterCodecError(f"speed {kmh} km/h cannot be encoded")
    tenths = math.floor(kmh / MPH_TENTH_KMH + 0.5)
    if tenths > 999:  # Woodway puts a direction digit first; three digits remain
        raise TrackmasterCodecError(f"speed {kmh} km/h is beyond the protocol's 99.9 mph")
    return f"{tenths:04d}".encode("ascii")


def decode_speed(data: bytes, *, direction_digit: bool = False) -> float:
    """km/h from four ASCII digits; with ``direction_digit`` a leading '3' means reverse."""
    if len(data) != 4 or not data.isdigit():
        raise TrackmasterCodecError(f"speed field {data!r} is not four ASCII digits")
    if direction_digit:
        sign = -1.0 if data[:1] == b"3" else 1.0
        if data[:1] not in (b"0", b"3"):
            raise TrackmasterCodecError(f"speed field {data!r}: unknown direction digit")
        return sign * int(data[1:]) * MPH_TENTH_KMH
    return int(data) * MPH_TENTH_KMH


def encode_request(opcode: int, data: bytes = b"") -> bytes:
    if len(data) != REQUEST_DATA.get(opcode, 0):
        raise TrackmasterCodecError(
            f"opcode {opcode:#04x} takes {REQUEST_DATA.get(opcode, 0)} bytes"
        )
    return bytes([opcode]) + data


@dataclass(frozen=True)
class Reply:
    opcode: int
    data: bytes


def check_reply_byte(opcode: int, first: int) -> None:
    """Raise on an error byte or a reply to some other request."""
    if first in ERRORS:
        raise TrackmasterCodecError(f"device answered {first:#04x}: {ERRORS[first]}")
    if first != reply_byte(opcode):
        raise TrackmasterCodecError(
            f"device answered {first:#04x} to {opcode:#04x} (expected {reply_byte(opcode):#04x})"
        )


def decode_reply(opcode: int, reply: bytes) -> Reply:
    """A complete reply to ``opcode`` (reply byte plus its data)."""
    if not reply:
        raise TrackmasterCodecError(f"no reply to {opcode:#04x}")
    check_reply_byte(opcode, reply[0])
    expected = REPLY_DATA.get(opcode, 0)
    if len(reply) - 1 != expected:
        raise TrackmasterCodecError(f"reply to {opcode:#04x} has {len(reply) - 1} data bytes")
    return Reply(opcode, reply[1:])
