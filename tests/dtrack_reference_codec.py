"""The DTrack ASCII codec as it was before its fast paths (commit bd699c7), kept as a test oracle.

The optimised codec (adapters/mocap/dtrack/codec.py) must decode every datagram to the same
DTrackFrame, raise the same DTrackDecodeError message for every bad one, and encode every
frame to the same bytes as this straightforward per-token version. Only the functions are here;
the data classes are the codec's own, so results compare with ``==``.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator

from mocapbench.adapters.mocap.dtrack.codec import (
    Body6D,
    DTrackDecodeError,
    DTrackFrame,
    Finger,
    Flystick,
    Hand,
    Human,
    HumanJoint,
    InertialBody,
    Marker,
    Matrix9,
    MeasurementTool,
    Timestamp2,
    Vec3,
)

# -- decoding -----------------------------------------------------------------------------------


_BLOCK_CONTENT = re.compile(r"\[([^\[\]]*)\]")
# possessive quantifiers: no backtracking, so a hostile datagram cannot make this quadratic
_WELL_FORMED_BLOCKS = re.compile(r"(?:\s*+\[[^\[\]]*+\])*+\s*+")


class _Blocks:
    """The ``[...]`` blocks of one line, taken in order, each as its list of number strings."""

    def __init__(self, keyword: str, text: str) -> None:
        self._keyword = keyword
        self._blocks = self._split(text)
        self._next = 0

    def _split(self, text: str) -> list[list[str]]:
        if _WELL_FORMED_BLOCKS.fullmatch(text) is None:
            raise DTrackDecodeError(f"{self._keyword}: unbalanced brackets or text outside a block")
        return [block.split() for block in _BLOCK_CONTENT.findall(text)]

    def take(self, n_values: int) -> list[str]:
        """The next block, which must hold at least ``n_values`` numbers (extra ones ignored)."""
        if self._next >= len(self._blocks):
            raise DTrackDecodeError(f"{self._keyword}: fewer blocks than its counts announce")
        block = self._blocks[self._next]
        self._next += 1
        if len(block) < n_values:
            raise DTrackDecodeError(
                f"{self._keyword}: block {self._next} has {len(block)} values, needs {n_values}"
            )
        return block

    def floats(self, n_values: int) -> tuple[float, ...]:
        return _floats(self.take(n_values)[:n_values])

    def vec3(self) -> Vec3:
        x, y, z = _floats(self.take(3)[:3])
        return (x, y, z)

    def matrix(self) -> Matrix9:
        b0, b1, b2, b3, b4, b5, b6, b7, b8 = _floats(self.take(9)[:9])
        return (b0, b1, b2, b3, b4, b5, b6, b7, b8)


def _floats(texts: list[str]) -> tuple[float, ...]:
    try:
        return tuple(map(float, texts))
    except ValueError:
        bad = next(t for t in texts if not _is_float(t))
        raise DTrackDecodeError(f"not a number: {bad!r:.30}") from None


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise DTrackDecodeError(f"not an integer: {text!r:.30}") from None


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise DTrackDecodeError(f"not a number: {text!r:.30}") from None


def _count(text: str) -> int:
    value = _int(text)
    if value < 0:
        raise DTrackDecodeError(f"negative count {value}")
    return value


def _head(keyword: str, rest: str, n_counts: int) -> tuple[list[int], _Blocks]:
    """Split ``rest`` into its leading counts and its blocks."""
    opener = rest.find("[")
    head = (rest if opener < 0 else rest[:opener]).split()
    if len(head) < n_counts:
        raise DTrackDecodeError(f"{keyword}: expected {n_counts} count(s) before the blocks")
    counts = [_count(v) for v in head[:n_counts]]
    return counts, _Blocks(keyword, "" if opener < 0 else rest[opener:])


def _parse_6d(rest: str) -> tuple[Body6D, ...]:
    (n,), blocks = _head("6d", rest, 1)
    bodies = []
    for _ in range(n):
        ident, quality = blocks.take(2)[:2]
        location = _floats(blocks.take(3)[:6])
        angles = (location[3], location[4], location[5]) if len(location) == 6 else None
        position = (location[0], location[1], location[2])
        bodies.append(Body6D(_int(ident), _float(quality), position, blocks.matrix(), angles))
    return tuple(bodies)


def _parse_6df2(rest: str) -> tuple[int, tuple[Flystick, ...]]:
    (calibrated, n), blocks = _head("6df2", rest, 2)
    sticks = []
    for _ in range(n):
        ident, quality, n_buttons_text, n_controllers_text = blocks.take(4)[:4]
        n_buttons, n_controllers = _count(n_buttons_text), _count(n_controllers_text)
        position, rotation = blocks.vec3(), blocks.matrix()
        n_words = (n_buttons + 31) // 32
        inputs = blocks.take(n_words + n_controllers)
        buttons = tuple(_int(v) for v in inputs[:n_words])
        controllers = tuple(_float(v) for v in inputs[n_words : n_words + n_controllers])
        sticks.append(
            Flystick(
                _int(ident), _float(quality), n_buttons, position, rotation, buttons, controllers
            )
        )
    return calibrated, tuple(sticks)


def _parse_6dmt(rest: str) -> tuple[MeasurementTool, ...]:
    (n,), blocks = _head("6dmt", rest, 1)
    tools = []
    for _ in range(n):
        ident, quality, buttons = blocks.take(3)[:3]
        position, rotation = blocks.vec3(), blocks.matrix()
        tools.append(
            MeasurementTool(_int(ident), _float(quality), _int(buttons), position, rotation)
        )
    return tuple(tools)


def _parse_6dj(rest: str) -> tuple[int, tuple[Human, ...]]:
    (calibrated, n), blocks = _head("6dj", rest, 2)
    humans = []
    for _ in range(n):
        ident, n_joints_text = blocks.take(2)[:2]
        joints = []
        for _ in range(_count(n_joints_text)):
            joint_id, quality = blocks.take(2)[:2]
            location = blocks.floats(6)
            joints.append(
                HumanJoint(
                    _int(joint_id),
                    _float(quality),
                    (location[0], location[1], location[2]),
                    (location[3], location[4], location[5]),
                    blocks.matrix(),
                )
            )
        humans.append(Human(_int(ident), tuple(joints)))
    return calibrated, tuple(humans)


def _parse_6di(rest: str) -> tuple[InertialBody, ...]:
    (n,), blocks = _head("6di", rest, 1)
    bodies = []
    for _ in range(n):
        ident, state, error = blocks.take(3)[:3]
        position, rotation = blocks.vec3(), blocks.matrix()
        bodies.append(InertialBody(_int(ident), _int(state), _float(error), position, rotation))
    return tuple(bodies)


def _parse_3d(rest: str) -> tuple[Marker, ...]:
    (n,), blocks = _head("3d", rest, 1)
    markers = []
    for _ in range(n):
        ident, quality = blocks.take(2)[:2]
        markers.append(Marker(_int(ident), _float(quality), blocks.vec3()))
    return tuple(markers)


def _parse_gl(rest: str) -> tuple[Hand, ...]:
    (n,), blocks = _head("gl", rest, 1)
    hands = []
    for _ in range(n):
        ident, quality, side, n_fingers_text = blocks.take(4)[:4]
        position, rotation = blocks.vec3(), blocks.matrix()
        fingers = []
        for _ in range(_count(n_fingers_text)):
            tip, tip_rotation = blocks.vec3(), blocks.matrix()
            ro, lo, a_om, lm, a_mi, li = blocks.floats(6)
            fingers.append(Finger(tip, tip_rotation, ro, lo, a_om, lm, a_mi, li))
        hands.append(
            Hand(_int(ident), _float(quality), _int(side), position, rotation, tuple(fingers))
        )
    return tuple(hands)


def _values(keyword: str, rest: str, n_values: int) -> list[str]:
    values = rest.split()
    if len(values) < n_values:
        raise DTrackDecodeError(f"{keyword}: expected {n_values} value(s)")
    return values[:n_values]


def _lines(payload: bytes) -> Iterator[str]:
    end = payload.find(b"\0")
    body = payload if end < 0 else payload[:end]
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError as exc:
        raise DTrackDecodeError(f"not ASCII at byte {exc.start}") from None
    for line in text.splitlines():
        stripped = line.strip()
        if stripped:
            yield stripped


def decode(payload: bytes) -> DTrackFrame:
    """One DTrack datagram as a :class:`DTrackFrame` (values exactly as on the wire)."""
    fields: dict[str, object] = {}
    seen: set[str] = set()
    ignored: list[str] = []
    for line in _lines(payload):
        keyword, _, rest = line.partition(" ")
        parser = _LINE_PARSERS.get(keyword)
        if parser is None:
            ignored.append(keyword[:32])
            continue
        if keyword in seen:
            raise DTrackDecodeError(f"line {keyword!r} appears twice in one datagram")
        seen.add(keyword)
        parser(rest, fields)
    return DTrackFrame(ignored_lines=tuple(ignored), **fields)  # type: ignore[arg-type]


def _line_fr(rest: str, fields: dict[str, object]) -> None:
    fields["frame_counter"] = _count(_values("fr", rest, 1)[0])


def _line_ts(rest: str, fields: dict[str, object]) -> None:
    fields["timestamp"] = _float(_values("ts", rest, 1)[0])


def _line_ts2(rest: str, fields: dict[str, object]) -> None:
    seconds, micro, latency = (_count(v) for v in _values("ts2", rest, 3))
    fields["timestamp2"] = Timestamp2(seconds, micro, latency)


def _line_6dcal(rest: str, fields: dict[str, object]) -> None:
    fields["bodies_calibrated"] = _count(_values("6dcal", rest, 1)[0])


def _line_glcal(rest: str, fields: dict[str, object]) -> None:
    fields["hands_calibrated"] = _count(_values("glcal", rest, 1)[0])


def _line_6d(rest: str, fields: dict[str, object]) -> None:
    fields["bodies"] = _parse_6d(rest)


def _line_6df2(rest: str, fields: dict[str, object]) -> None:
    calibrated, sticks = _parse_6df2(rest)
    fields["flysticks_calibrated"] = calibrated
    fields["flysticks"] = sticks


def _line_6dmt(rest: str, fields: dict[str, object]) -> None:
    fields["tools"] = _parse_6dmt(rest)


def _line_6dj(rest: str, fields: dict[str, object]) -> None:
    calibrated, humans = _parse_6dj(rest)
    fields["humans_calibrated"] = calibrated
    fields["humans"] = humans


def _line_6di(rest: str, fields: dict[str, object]) -> None:
    fields["inertial"] = _parse_6di(rest)


def _line_3d(rest: str, fields: dict[str, object]) -> None:
    fields["markers"] = _parse_3d(rest)


def _line_gl(rest: str, fields: dict[str, object]) -> None:
    fields["hands"] = _parse_gl(rest)


_LINE_PARSERS: dict[str, Callable[[str, dict[str, object]], None]] = {
    "fr": _line_fr,
    "ts": _line_ts,
    "ts2": _line_ts2,
    "6dcal": _line_6dcal,
    "6d": _line_6d,
    "6df2": _line_6df2,
    "6dmt": _line_6dmt,
    "glcal": _line_glcal,
    "gl": _line_gl,
    "6dj": _line_6dj,
    "6di": _line_6di,
    "3d": _line_3d,
}


# -- encoding -----------------------------------------------------------------------------------


_FIXED = {decimals: f"{{:.{decimals}f}}".format for decimals in (3, 6)}
# "-0.000" after rounding: DTrack never prints a negative zero
_NEGATIVE_ZERO = re.compile(r"(?<![\d.])-(0\.0+)(?![\d.])")


class _Format:
    """Number text: DTrack's fixed decimals by default; ``exact`` keeps every float bit."""

    def __init__(self, exact: bool) -> None:
        self.exact = exact

    def num(self, value: float, decimals: int) -> str:
        if self.exact:
            return repr(float(value))
        return _FIXED[decimals](value)

    def block(self, values: tuple[float, ...], decimals: int) -> str:
        text = map(repr, map(float, values)) if self.exact else map(_FIXED[decimals], values)
        return "[" + " ".join(text) + "]"

    def pose(self, position: tuple[float, ...], rotation: Matrix9) -> str:
        return self.block(position, 3) + self.block(rotation, 6)

    def finish(self, line: str) -> str:
        return line if self.exact else _NEGATIVE_ZERO.sub(r"\1", line)


def _encode_6d(f: _Format, bodies: tuple[Body6D, ...]) -> str:
    parts = [f"6d {len(bodies)}"]
    for b in bodies:
        location = b.position if b.angles is None else (*b.position, *b.angles)
        parts.append(f"[{b.id} {f.num(b.quality, 3)}]{f.pose(location, b.rotation)}")
    return " ".join(parts)


def _encode_6df2(f: _Format, calibrated: int, sticks: tuple[Flystick, ...]) -> str:
    parts = [f"6df2 {calibrated} {len(sticks)}"]
    for s in sticks:
        inputs = [*(str(int(w)) for w in s.buttons), *(f.num(c, 3) for c in s.controllers)]
        parts.append(
            f"[{s.id} {f.num(s.quality, 3)} {s.n_buttons} {len(s.controllers)}]"
            f"{f.pose(s.position, s.rotation)}[{' '.join(inputs)}]"
        )
    return " ".join(parts)


def _encode_6dmt(f: _Format, tools: tuple[MeasurementTool, ...]) -> str:
    parts = [f"6dmt {len(tools)}"]
    for t in tools:
        parts.append(f"[{t.id} {f.num(t.quality, 3)} {t.buttons}]{f.pose(t.position, t.rotation)}")
    return " ".join(parts)


def _encode_6dj(f: _Format, calibrated: int, humans: tuple[Human, ...]) -> str:
    parts = [f"6dj {calibrated} {len(humans)}"]
    for h in humans:
        joints = "".join(
            f"[{j.id} {f.num(j.quality, 3)}]{f.pose((*j.position, *j.angles), j.rotation)}"
            for j in h.joints
        )
        parts.append(f"[{h.id} {len(h.joints)}]{joints}")
    return " ".join(parts)


def _encode_6di(f: _Format, bodies: tuple[InertialBody, ...]) -> str:
    parts = [f"6di {len(bodies)}"]
    for b in bodies:
        parts.append(f"[{b.id} {b.state} {f.num(b.error, 3)}]{f.pose(b.position, b.rotation)}")
    return " ".join(parts)


def _encode_3d(f: _Format, markers: tuple[Marker, ...]) -> str:
    parts = [f"3d {len(markers)}"]
    parts.extend(f"[{m.id} {f.num(m.quality, 3)}]{f.block(m.position, 3)}" for m in markers)
    return " ".join(parts)


def _encode_gl(f: _Format, hands: tuple[Hand, ...]) -> str:
    parts = [f"gl {len(hands)}"]
    for h in hands:
        fingers = "".join(
            f.pose(g.position, g.rotation)
            + f.block(
                (
                    g.tip_radius,
                    g.outer_length,
                    g.outer_middle_angle,
                    g.middle_length,
                    g.middle_inner_angle,
                    g.inner_length,
                ),
                3,
            )
            for g in h.fingers
        )
        parts.append(
            f"[{h.id} {f.num(h.quality, 3)} {h.side} {len(h.fingers)}]"
            f"{f.pose(h.position, h.rotation)}{fingers}"
        )
    return " ".join(parts)


def encode(frame: DTrackFrame, *, exact: bool = False) -> bytes:
    """The datagram DTrack would send for ``frame``: CR/LF line ends and a terminating NUL.

    Numbers get DTrack's own precision (3 decimals for mm and quality, 6 for rotations and
    ``ts``); ``exact=True`` writes every float so that ``decode`` gives it back bit for bit.
    """
    f = _Format(exact)
    lines: list[str] = []
    if frame.frame_counter is not None:
        lines.append(f"fr {frame.frame_counter}")
    if frame.timestamp is not None:
        lines.append(f"ts {f.num(frame.timestamp, 6)}")
    if frame.timestamp2 is not None:
        t = frame.timestamp2
        lines.append(f"ts2 {t.seconds} {t.microseconds} {t.latency_us}")
    if frame.bodies_calibrated is not None:
        lines.append(f"6dcal {frame.bodies_calibrated}")
    if frame.flysticks is not None:
        lines.append(_encode_6df2(f, frame.flysticks_calibrated, frame.flysticks))
    if frame.bodies is not None:
        lines.append(_encode_6d(f, frame.bodies))
    if frame.tools is not None:
        lines.append(_encode_6dmt(f, frame.tools))
    if frame.hands_calibrated is not None:
        lines.append(f"glcal {frame.hands_calibrated}")
    if frame.hands is not None:
        lines.append(_encode_gl(f, frame.hands))
    if frame.humans is not None:
        lines.append(_encode_6dj(f, frame.humans_calibrated, frame.humans))
    if frame.inertial is not None:
        lines.append(_encode_6di(f, frame.inertial))
    if frame.markers is not None:
        lines.append(_encode_3d(f, frame.markers))
    return (f.finish("\r\n".join(lines)) + "\r\n").encode("ascii") + b"\0"
