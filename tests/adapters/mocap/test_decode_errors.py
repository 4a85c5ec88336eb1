"""One error family for every wire decoder: a malformed datagram or packet of any source is a
``motion.DecodeError`` (a MocapbenchError and a ValueError), so the source base and the
tools count and skip it the same way whatever the vendor."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from mocapbench.adapters.mocap.captury import codec as captury
from mocapbench.adapters.mocap.dtrack import codec as dtrack
from mocapbench.adapters.mocap.natnet import codec as natnet
from mocapbench.adapters.mocap.qualisys import codec as qualisys
from mocapbench.adapters.mocap.vicon import codec as vicon
from mocapbench.adapters.mocap.vicon import tracker
from mocapbench.motion import DecodeError, MocapbenchError

# each decoder with input its format cannot hold: a NatNet frame of data cut after its
# message id and size, a Vicon packet shorter than its header, a QTM packet whose size field
# exceeds the bytes, a Captury packet too short for its header, a DTrack line of an unknown
# shape, a Vicon Tracker datagram of 3 bytes
MALFORMED: dict[str, tuple[Callable[[], object], str]] = {
    "natnet": (lambda: natnet.decode(b"\x07\x00\xff\x00", natnet.Version(4, 1)), "NatNetError"),
    "vicon": (lambda: vicon.decode(b"\x01\x02"), "ViconDecodeError"),
    "qualisys": (lambda: qualisys.decode_packet(b"\x00\x00\x00\xff\x00\x00\x00\x01"), "Qtm"),
    "captury": (lambda: captury.decode(b"\x01"), "CapturyDecodeError"),
    "dtrack": (lambda: dtrack.decode(b"6d 1 [0 1.0 oops]\r\n"), "DTrackDecodeError"),
    "vicon-tracker": (lambda: tracker.decode(b"\x01\x02\x03"), "TrackerDecodeError"),
}


@pytest.mark.parametrize("vendor", sorted(MALFORMED))
def test_every_vendor_decoder_raises_one_decode_error_family(vendor: str) -> None:
    decode, vendor_error = MALFORMED[vendor]
    with pytest.raises(DecodeError) as raised:
        decode()
    assert type(raised.value).__name__.startswith(vendor_error)
    assert isinstance(raised.value, MocapbenchError) and isinstance(raised.value, ValueError)
    assert str(raised.value)  # it names the cause
