"""The codec, fast paths included, reads and writes what A.R.T.'s documented grammar says.

The oracle (tests/dtrack_grammar_oracle.py) is written from the documented line grammar, not
from the codec: for every input, the codec must reject what the grammar rejects and give the
values the grammar reads for everything else; what it encodes must read back, by the grammar,
as the frame it was given (to DTrack's precision, or bit for bit with ``exact=True``).
"""

from __future__ import annotations

import math
import random

import dtrack_grammar_oracle as grammar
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


def lines_of(frame: DTrackFrame) -> dict[str, object]:
    """The codec's frame in the oracle's shape: per line identifier, the values block by
    block in the documented wire order."""
    lines: dict[str, object] = {}
    plain = {
        "fr": frame.frame_counter,
        "ts": frame.timestamp,
        "6dcal": frame.bodies_calibrated,
        "glcal": frame.hands_calibrated,
    }
    lines.update((key, (value,)) for key, value in plain.items() if value is not None)
    if frame.timestamp2 is not None:
        t = frame.timestamp2
        lines["ts2"] = (t.seconds, t.microseconds, t.latency_us)
    if frame.bodies is not None:
        lines["6d"] = (
            (len(frame.bodies),),
            tuple(
                ((b.id, b.quality), (*b.position, *(b.angles or ())), b.rotation)
                for b in frame.bodies
            ),
        )
    if frame.flysticks is not None:
        lines["6df2"] = (
            (frame.flysticks_calibrated, len(frame.flysticks)),
            tuple(
                (
                    (s.id, s.quality, s.n_buttons, len(s.controllers)),
                    s.position,
                    s.rotation,
                    (*s.buttons, *s.controllers),
                )
                for s in frame.flysticks
            ),
        )
    if frame.tools is not None:
        lines["6dmt"] = (
            (len(frame.tools),),
            tuple(((t.id, t.quality, t.buttons), t.position, t.rotation) for t in frame.tools),
        )
    if frame.hands is not None:
        lines["gl"] = ((len(frame.hands),), tuple(_hand_blocks(h) for h in frame.hands))
    if frame.humans is not None:
        lines["6dj"] = (
            (frame.humans_calibrated, len(frame.humans)),
            tuple(_human_blocks(h) for h in frame.humans),
        )
    if frame.inertial is not None:
        lines["6di"] = (
            (len(frame.inertial),),
            tuple(((b.id, b.state, b.error), b.position, b.rotation) for b in frame.inertial),
        )
    if frame.markers is not None:
        lines["3d"] = (
            (len(frame.markers),),
            tuple(((m.id, m.quality), m.position) for m in frame.markers),
        )
    return lines


# the documented third finger block: [ro lo alphaoi lm alphami li]
FINGER_WIRE_ORDER = ("tip_radius", "outer_length", "outer_middle_angle")
FINGER_WIRE_ORDER += ("middle_length", "middle_inner_angle", "inner_length")


def _hand_blocks(hand: object) -> tuple[tuple[float, ...], ...]:
    h = hand  # a codec Hand
    blocks: list[tuple[float, ...]] = [
        (h.id, h.quality, h.side, len(h.fingers)),  # type: ignore[attr-defined]
        h.position,  # type: ignore[attr-defined]
        h.rotation,  # type: ignore[attr-defined]
    ]
    for g in h.fingers:  # type: ignore[attr-defined]
        blocks += [g.position, g.rotation, tuple(getattr(g, name) for name in FINGER_WIRE_ORDER)]
    return tuple(blocks)


def _human_blocks(human: Human) -> tuple[tuple[float, ...], ...]:
    blocks: list[tuple[float, ...]] = [(human.id, len(human.joints))]
    for j in human.joints:
        blocks += [(j.id, j.quality), (*j.position, *j.angles), j.rotation]
    return tuple(blocks)


def codec_reading(payload: bytes) -> object:
    try:
        frame = decode(payload)
    except DTrackDecodeError:
        return "rejected"
    return sorted(lines_of(frame).items()), frame.ignored_lines


def grammar_reading(payload: bytes) -> object:
    try:
        datagram = grammar.read(payload)
    except grammar.Rejected:
        return "rejected"
    return sorted(datagram.lines.items()), tuple(k[:32] for k in datagram.unknown)


def assert_reads_as_the_grammar(payload: bytes) -> str:
    """The codec's and the grammar's reading agree; returns "rejected" or "ok"."""
    # repr: exact for floats, and NaN equals NaN, -0.0 differs from 0.0
    codec_result = codec_reading(payload)
    assert repr(codec_result) == repr(grammar_reading(payload)), payload
    return "rejected" if codec_result == "rejected" else "ok"


def assert_close_at_dtrack_precision(read: object, sent: object, decimals: int = 3) -> None:
    """Same shape and integers; reals as DTrack prints them (``decimals``; 6 in a rotation)."""
    if isinstance(sent, tuple):
        assert isinstance(read, tuple) and len(read) == len(sent), (read, sent)
        is_rotation = len(sent) == 9 and all(isinstance(v, float) for v in sent)
        for r, s in zip(read, sent, strict=True):
            assert_close_at_dtrack_precision(r, s, 6 if is_rotation else decimals)
    elif isinstance(sent, float):
        assert math.isclose(read, sent, rel_tol=1e-12, abs_tol=0.50001 * 10**-decimals), (
            read,
            sent,
        )
    else:
        assert read == sent


def emulator_datagrams(n: int) -> list[bytes]:
    stream = swinging_frames(BODY.skeleton)
    return [encode(dtrack_message(next(stream), BODY, k + 1, 1.7e9 + k / 60)) for k in range(n)]


@settings(max_examples=200, deadline=None)
@given(frames)
def test_exact_encoding_reads_back_bit_for_bit_by_the_grammar(message: DTrackFrame) -> None:
    wire = encode(message, exact=True)
    assert repr(sorted(grammar.read(wire).lines.items())) == repr(sorted(lines_of(message).items()))
    assert_reads_as_the_grammar(wire)


@settings(max_examples=200, deadline=None)
@given(frames)
def test_dtrack_precision_encoding_reads_back_by_the_grammar(message: DTrackFrame) -> None:
    wire = encode(message)
    read = grammar.read(wire).lines
    sent = lines_of(message)
    assert sorted(read) == sorted(sent)
    for keyword, values in sent.items():
        assert_close_at_dtrack_precision(read[keyword], values, 6 if keyword == "ts" else 3)
    assert_reads_as_the_grammar(wire)


@settings(max_examples=100, deadline=None)
@given(st.lists(humans, min_size=1, max_size=3).map(tuple))
def test_many_humans_decode_as_the_grammar_reads_them(people: tuple[Human, ...]) -> None:
    message = DTrackFrame(frame_counter=1, humans_calibrated=len(people), humans=people)
    assert assert_reads_as_the_grammar(encode(message)) == "ok"
    assert assert_reads_as_the_grammar(encode(message, exact=True)) == "ok"


def test_emulator_output_decodes_as_the_grammar_reads_it() -> None:
    for datagram in emulator_datagrams(5):
        assert assert_reads_as_the_grammar(datagram) == "ok"
        assert decode(datagram).humans is not None


def test_mutated_emulator_output_gives_the_grammar_values_or_an_error() -> None:
    rng = random.Random(7)
    seeds = emulator_datagrams(3)
    alphabet = b"0123456789 .-+e[]\t\x1f\r\n\0_xnaif"
    kinds = {"ok": 0, "rejected": 0}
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
        kinds[assert_reads_as_the_grammar(bytes(data))] += 1
    assert kinds["ok"] > 100 and kinds["rejected"] > 100  # both paths were exercised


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
def test_generated_6dj_lines_read_as_the_grammar_reads_them(payload: bytes) -> None:
    assert_reads_as_the_grammar(payload)


def test_encoder_writes_odd_joints_value_for_value() -> None:
    odd = HumanJoint(3, 1.0, (1.0, 2.0), (0.0, 0.0, 0.0, 4.0), (1.0,) * 9)  # type: ignore[arg-type]
    message = DTrackFrame(humans_calibrated=1, humans=(Human(0, (odd,)),))
    counts, (human,) = grammar.read(encode(message)).lines["6dj"]  # type: ignore[misc]
    assert counts == (1, 1)
    assert human == ((0, 1), (3, 1.0), (1.0, 2.0, 0.0, 0.0, 0.0, 4.0), (1.0,) * 9)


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
    assert assert_reads_as_the_grammar(encode(message)) == "ok"
    assert decode(encode(message)) == message
