"""The codec's and the conversion's fast paths give what the straightforward versions give.

The oracle (tests/dtrack_reference_codec.py) is the codec as it was before its fast paths: for
every input, the optimised codec must return an equal DTrackFrame or raise DTrackDecodeError
with the same message, and encode to the same bytes.
"""

from __future__ import annotations

import random

import dtrack_reference_codec as reference
import numpy as np
import pytest
from dtrack_motion import swinging_frames
from dtrack_strategies import frames, humans
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mocapbench.adapters.mocap.dtrack.body import load_body
from mocapbench.adapters.mocap.dtrack.codec import (
    DTrackDecodeError,
    DTrackFrame,
    Human,
    HumanJoint,
    decode,
    encode,
)
from mocapbench.adapters.mocap.dtrack.emulator import dtrack_message
from mocapbench.adapters.mocap.dtrack.frames import are_rotations, quaternions_from_rotations

BODY = load_body()


def outcome(decoder: object, payload: bytes) -> object:
    try:
        return decoder(payload)  # type: ignore[operator]
    except DTrackDecodeError as exc:
        return ("error", str(exc))


def assert_same_decoding(payload: bytes) -> None:
    # repr: exact for floats, and NaN equals NaN, -0.0 differs from 0.0
    assert repr(outcome(decode, payload)) == repr(outcome(reference.decode, payload))


def emulator_datagrams(n: int) -> list[bytes]:
    stream = swinging_frames(BODY.skeleton)
    return [encode(dtrack_message(next(stream), BODY, k + 1, 1.7e9 + k / 60)) for k in range(n)]


@settings(max_examples=200, deadline=None)
@given(frames, st.booleans())
def test_encode_and_decode_agree_with_the_reference(message: DTrackFrame, exact: bool) -> None:
    wire = encode(message, exact=exact)
    assert wire == reference.encode(message, exact=exact)
    assert_same_decoding(wire)


@settings(max_examples=100, deadline=None)
@given(st.lists(humans, min_size=1, max_size=3).map(tuple))
def test_many_humans_decode_as_the_reference(people: tuple[Human, ...]) -> None:
    message = DTrackFrame(frame_counter=1, humans_calibrated=len(people), humans=people)
    assert_same_decoding(encode(message))
    assert_same_decoding(encode(message, exact=True))


def test_emulator_output_decodes_as_the_reference() -> None:
    for datagram in emulator_datagrams(5):
        assert decode(datagram) == reference.decode(datagram)
        assert decode(datagram).humans is not None


def test_mutated_emulator_output_gives_the_same_frame_or_the_same_error() -> None:
    rng = random.Random(7)
    seeds = emulator_datagrams(3)
    alphabet = b"0123456789 .-+e[]\t\x1f\r\n\0_xnaif"
    kinds = {"ok": 0, "error": 0}
    for _ in range(3000):
        data = bytearray(rng.choice(seeds))
        for _ in range(rng.randint(1, 4)):
            pos = rng.randrange(len(data) + 1)
            op = rng.randrange(4)
            if op == 0:
                del data[pos : pos + rng.randint(1, 6)]
            elif op == 1:
                data[pos:pos] = bytes(rng.choice(alphabet) for _ in range(rng.randint(1, 3)))
            elif op == 2 and data:
                data[min(pos, len(data) - 1)] = rng.choice(alphabet)
            else:
                start = rng.randrange(len(data))
                data[pos:pos] = data[start : start + rng.randint(1, 80)]
        payload = bytes(data)
        result = outcome(decode, payload)
        assert repr(result) == repr(outcome(reference.decode, payload)), payload
        kinds["error" if isinstance(result, tuple) else "ok"] += 1
    assert kinds["ok"] > 100 and kinds["error"] > 100  # both paths were exercised


# 6dj lines built token by token: blocks with the defined number of values or one more or
# fewer, numbers DTrack writes and text float() reads or rejects, odd whitespace.
GOOD = ["0", "1", "-1", "2", "20", "1.000", "-0.000", "0.5", "1e3", "nan", "-inf", "1_0", "+4"]
BAD = ["0x1", "1.2.3", "--1", "x", "1e"]
tokens = st.sampled_from(GOOD * 40 + BAD)  # most lines are valid numbers with a few bad ones
spaces = st.sampled_from([" "] * 20 + ["  ", "\t", "\x1f", " \x0b "])


RARELY_OFF_BY_ONE = st.sampled_from([0] * 60 + [1, -1])


@st.composite
def six_dj_lines(draw: st.DrawFn) -> bytes:
    def block(n_values: int) -> str:
        n = max(0, n_values + draw(RARELY_OFF_BY_ONE))
        inner = draw(spaces).join(draw(tokens) for _ in range(n))
        return "[" + inner + "]" + draw(st.sampled_from([""] * 30 + [" ", "x"]))

    n_humans = draw(st.integers(0, 2))
    parts = [f"6dj {draw(st.sampled_from(['1'] * 10 + ['2', '-1', 'a']))} {n_humans}"]
    for _ in range(n_humans + draw(RARELY_OFF_BY_ONE)):
        n_joints = draw(st.integers(0, 3))
        stated = n_joints + draw(RARELY_OFF_BY_ONE)
        parts.append(f"[{draw(tokens)} {stated}]")
        parts.extend(block(2) + block(6) + block(9) for _ in range(n_joints))
    text = draw(spaces).join(parts) + draw(st.sampled_from([""] * 10 + [" [1 2]", " [", "]"]))
    return ("fr 1\r\n" + text + "\r\n").encode("utf-8")


@settings(max_examples=1500, deadline=None)
@given(six_dj_lines())
def test_generated_6dj_lines_give_the_same_values_and_errors(payload: bytes) -> None:
    assert_same_decoding(payload)


def test_encoder_writes_odd_joints_as_before() -> None:
    odd = HumanJoint(3, 1.0, (1.0, 2.0), (0.0, 0.0, 0.0, 4.0), (1.0,) * 9)  # type: ignore[arg-type]
    message = DTrackFrame(humans_calibrated=1, humans=(Human(0, (odd,)),))
    assert encode(message) == reference.encode(message)


# -- the conversion's vectorised quaternion table against the per-branch stack it replaced --


def stacked_quaternions(m: np.ndarray) -> np.ndarray:
    diagonal = np.stack(
        [
            m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2],
            m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
            -m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2],
            -m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2],
        ],
        axis=1,
    )
    xy, yx = m[:, 0, 1] + m[:, 1, 0], m[:, 2, 1] - m[:, 1, 2]
    xz, zx = m[:, 0, 2] + m[:, 2, 0], m[:, 0, 2] - m[:, 2, 0]
    yz, zy = m[:, 1, 2] + m[:, 2, 1], m[:, 1, 0] - m[:, 0, 1]
    one = 1.0 + diagonal
    candidates = np.stack(
        [
            np.stack([yx, zx, zy, one[:, 0]], axis=1),
            np.stack([one[:, 1], xy, xz, yx], axis=1),
            np.stack([xy, one[:, 2], yz, zx], axis=1),
            np.stack([xz, yz, one[:, 3], zy], axis=1),
        ],
        axis=1,
    )
    quat = candidates[np.arange(len(m)), np.argmax(diagonal, axis=1)]
    return quat / np.linalg.norm(quat, axis=1, keepdims=True)


def test_quaternion_table_is_bit_for_bit_the_stacked_version() -> None:
    rotations = Rotation.concatenate(
        [
            Rotation.random(5000, random_state=11),
            Rotation.from_euler("x", [[180], [-180]], degrees=True),
            Rotation.from_euler("y", [[180]], degrees=True),
            Rotation.from_euler("z", [[180]], degrees=True),
            Rotation.identity(2),
        ]
    )
    for matrices in (rotations.as_matrix(), np.round(rotations.as_matrix(), 6)):
        transposed_view = matrices.transpose(0, 2, 1).copy().transpose(0, 2, 1)  # as decoded
        assert np.array_equal(quaternions_from_rotations(matrices), stacked_quaternions(matrices))
        assert np.array_equal(
            quaternions_from_rotations(transposed_view), stacked_quaternions(matrices)
        )


def test_rotation_check_skips_nothing_when_all_are_finite() -> None:
    good = Rotation.random(50, random_state=2).as_matrix()
    bad = good.copy()
    bad[0, 0, 0] = np.nan
    bad[1] *= -1  # det -1
    bad[2, 2, 2] += 0.01  # not orthonormal
    assert are_rotations(good).all()
    assert are_rotations(bad).tolist()[:4] == [False, False, False, True]


@pytest.mark.parametrize("n_joints", [0, 1, 20])
def test_empty_and_single_joint_humans(n_joints: int) -> None:
    joints = tuple(
        HumanJoint(k, 1.0, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0), (1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0))  # type: ignore[arg-type]
        for k in range(n_joints)
    )
    message = DTrackFrame(frame_counter=2, humans_calibrated=1, humans=(Human(4, joints),))
    assert_same_decoding(encode(message))
