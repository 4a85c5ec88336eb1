"""DTrack ASCII codec: known datagrams, round trips, forward compatibility, bad input."""

from __future__ import annotations

import contextlib
import math
import random

import pytest
from dtrack_strategies import frames
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapbench.adapters.mocap.dtrack.codec import (
    DTrackDecodeError,
    DTrackFrame,
    decode,
    encode,
)
from mocapbench.motion import MocapbenchError

# A DTrack2 frame as published in a public test sender (research/protocols.md §2), with the
# ART-Human line of a public C# unit test appended.
DTRACK2_EXAMPLE = (
    b"fr 3823\r\n"
    b"ts 44597.741924\r\n"
    b"6dcal 1\r\n"
    b"6df2 1 1 [0 -1.000 8 3][0.000 0.000 0.000][0.000000 0.000000 0.000000 0.000000 "
    b"0.000000 0.000000 0.000000 0.000000 0.000000][0 0.00 0.00 0.00]\r\n"
    b"6d 1 [0 1.000][84.203 37.681 172.102 99.1970 6.7130 9.6575][0.979069 0.086946 0.184021 "
    b"-0.166608 -0.176923 0.970021 0.116897 -0.980377 -0.158734]\r\n"
    b"3d 0\r\n"
    b"6dj 1 1 [0 1][0 1.000][-8.0677 -173.6933 995.9617 -0.0000 0.0000 -5.9987][0.994524 "
    b"-0.104505 0.000000 0.104505 0.994524 -0.000000 0.000000 0.000000 1.000000]\r\n"
    b"\0"
)


def test_published_example_decodes_to_its_values() -> None:
    m = decode(DTRACK2_EXAMPLE)
    assert m.frame_counter == 3823
    assert m.timestamp == 44597.741924
    assert m.bodies_calibrated == 1
    assert m.markers == ()
    (body,) = m.bodies or ()
    assert (body.id, body.quality) == (0, 1.0)
    assert body.position == (84.203, 37.681, 172.102)
    assert body.angles == (99.197, 6.713, 9.6575)
    assert body.rotation[0:3] == (0.979069, 0.086946, 0.184021)  # first column
    (stick,) = m.flysticks or ()
    assert (m.flysticks_calibrated, stick.quality, stick.n_buttons) == (1, -1.0, 8)
    assert stick.buttons == (0,) and stick.controllers == (0.0, 0.0, 0.0)
    (human,) = m.humans or ()
    assert m.humans_calibrated == 1 and human.id == 0
    (joint,) = human.joints
    assert joint.position == (-8.0677, -173.6933, 995.9617)
    assert joint.angles[2] == -5.9987
    assert joint.rotation[3:6] == (0.104505, 0.994524, -0.0)


def test_unknown_lines_and_extra_values_are_ignored() -> None:
    payload = (
        b"fr 7 99\n"  # an extra value after the counter
        b"6dcov 1 [0 1 2 3][" + b"0 " * 21 + b"]\n"  # known to DTrack, not needed here
        b"st 1 [0 1 2]\n"
        b"3d 1 [4 0.5 77][1 2 3 4 5 6]\n"  # extra numbers inside both blocks
        b"zz unknown future line\n"
    )
    m = decode(payload)
    assert m.frame_counter == 7
    assert m.markers is not None and m.markers[0].position == (1.0, 2.0, 3.0)
    assert m.ignored_lines == ("6dcov", "st", "zz")


def test_line_order_does_not_matter_and_nul_ends_the_datagram() -> None:
    m = decode(b"3d 0\r\nfr 12\r\n\0fr 13 garbage after the terminator \xff")
    assert (m.frame_counter, m.markers) == (12, ())


def test_encode_looks_like_dtrack() -> None:
    text = encode(decode(DTRACK2_EXAMPLE)).decode("ascii")
    assert text.endswith("\r\n\0")
    assert "6d 1 [0 1.000][84.203 37.681 172.102 99.197 6.713 9.658][0.979069 " in text
    assert "-0.000" not in text


@settings(max_examples=200, deadline=None)
@given(frames)
def test_exact_round_trip(message: DTrackFrame) -> None:
    assert decode(encode(message, exact=True)) == message


@settings(max_examples=100, deadline=None)
@given(frames)
def test_dtrack_precision_round_trip_is_close_and_stable(message: DTrackFrame) -> None:
    wire = encode(message)
    again = decode(wire)
    assert encode(again) == wire  # fixed point: re-encoding changes nothing
    if message.bodies:
        for sent, got in zip(message.bodies, again.bodies or (), strict=True):
            assert all(
                math.isclose(a, b, abs_tol=5.000001e-4)  # half a unit of the last digit
                for a, b in zip(sent.position, got.position, strict=True)
            )
            assert all(
                math.isclose(a, b, abs_tol=5.000001e-7)
                for a, b in zip(sent.rotation, got.rotation, strict=True)
            )


@pytest.mark.parametrize(
    ("payload", "cause"),
    [
        (b"fr x\n", "not an integer"),
        (b"fr -3\n", "negative count"),
        (b"fr\n", "expected 1 value"),
        (b"6d 2 [0 1.0][1 2 3][1 0 0 0 1 0 0 0 1]\n", "fewer blocks"),
        (b"6d 1 [0 1.0][1 2][1 0 0 0 1 0 0 0 1]\n", "has 2 values, needs 3"),
        (b"6d 1 [0 1.0][1 2 3][1 0 0 0 1 0 0 0 1\n", "unbalanced brackets"),
        (b"6d 1 [0 1.0 [1 2 3]]\n", "unbalanced"),
        (b"3d 1 [0 q][1 2 3]\n", "not a number"),
        (b"fr 1\nfr 2\n", "twice"),
        (b"fr 1\n\xe9\n", "not ASCII"),
        (b"6dj 1 1 [0 300][0 1.0][1 2 3 4 5 6][1 0 0 0 1 0 0 0 1]\n", "fewer blocks"),
        # DTrack numbers are C decimal text: Python's "1_000" is not one
        (b"fr 1_0\n", "not an integer"),
        (b"3d 1 [0 1.0][1_0 2 3]\n", "not a number"),
        (b"6dj 1 1 [0 1][0 1.0][1 2 3 4 5 6][1_0 0 0 0 1 0 0 0 1]\n", "not a number"),
        # printable ASCII separated by spaces: str.split() would read these as spaces, and
        # splitlines() "\x1c" and "\x0b" as line ends
        (b"3d 1 [0\t1.0][1 2 3]\n", "control character"),
        (b"3d 1 [0\x1f1.0][1 2 3]\n", "control character"),
        (b"fr 1\x1c6d 0\n", "control character"),
        (b"fr 1\x0b3d 0\n", "control character"),
    ],
)
def test_malformed_datagrams_name_the_cause(payload: bytes, cause: str) -> None:
    with pytest.raises(DTrackDecodeError, match=cause):
        decode(payload)


def test_decode_error_is_a_mocapbench_error() -> None:
    assert issubclass(DTrackDecodeError, MocapbenchError)


def _mutate(data: bytearray, rng: random.Random) -> bytes:
    alphabet = b"0123456789 .-[]\r\n\0e+xfrt6dj"
    for _ in range(rng.randint(1, 6)):
        op = rng.randrange(4)
        pos = rng.randrange(len(data) + 1)
        if op == 0 and data:
            del data[pos : pos + rng.randint(1, 8)]
        elif op == 1:
            data[pos:pos] = bytes(rng.choice(alphabet) for _ in range(rng.randint(1, 4)))
        elif op == 2 and data:
            data[min(pos, len(data) - 1)] = rng.randrange(256)
        else:
            cut = rng.randrange(len(data) + 1)
            data[cut:] = b""
    return bytes(data)


def test_mutation_fuzz_only_the_codec_error_escapes() -> None:
    rng = random.Random(4)
    seeds = [DTRACK2_EXAMPLE]
    outcomes = {"ok": 0, "error": 0}
    for _ in range(3000):
        mutated = _mutate(bytearray(rng.choice(seeds)), rng)
        try:
            decode(mutated)
            outcomes["ok"] += 1
        except DTrackDecodeError:
            outcomes["error"] += 1
    assert outcomes["ok"] > 100 and outcomes["error"] > 100


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_arbitrary_bytes_raise_only_the_codec_error(payload: bytes) -> None:
    with contextlib.suppress(DTrackDecodeError):
        decode(payload)


def test_hostile_whitespace_is_rejected_in_linear_time() -> None:
    import time

    payload = b"3d 1 [0 1][1 2 3]" + b" " * 60_000 + b"x"
    started = time.perf_counter()
    with pytest.raises(DTrackDecodeError):
        decode(payload)
    assert time.perf_counter() - started < 0.5
