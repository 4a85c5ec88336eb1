"""A.R.T. DTrack ASCII UDP output: bytes <-> :class:`DTrackFrame` (pure, no sockets).

One datagram is one frame: lines separated by CR/LF, terminated by NUL. Each line starts with
an identifier (``fr``, ``ts``, ``6d`` ...) followed by counts and ``[...]`` blocks of
space-separated numbers. Values are kept exactly as DTrack sends them: millimetres, rotation
matrices column-wise (``b0 b1 b2`` is the first column), quality in [0, 1] or -1 (not tracked).
Like A.R.T.'s own parser, extra numbers inside a block and unknown line identifiers are ignored,
so newer DTrack versions still decode. Text is printable ASCII with space-separated words and
numbers in C decimal notation (no tabs or other control characters, no Python-only ``1_000``).
Anything else that does not fit raises
:class:`DTrackDecodeError` and only that.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from mocapbench.motion.errors import DecodeError

Vec3 = tuple[float, float, float]
Matrix9 = tuple[float, float, float, float, float, float, float, float, float]


class DTrackDecodeError(DecodeError):
    """A datagram that is not valid DTrack ASCII output (the cause is in the message)."""


@dataclass(frozen=True, slots=True)
class Body6D:
    """``6d``: a standard rigid body. ``angles`` (eta, theta, phi, degrees) when sent."""

    id: int
    quality: float
    position: Vec3
    rotation: Matrix9
    angles: Vec3 | None = None


@dataclass(frozen=True, slots=True)
class Flystick:
    """``6df2``: a Flystick; ``buttons`` are 32-bit words holding ``n_buttons`` bits."""

    id: int
    quality: float
    n_buttons: int
    position: Vec3
    rotation: Matrix9
    buttons: tuple[int, ...]
    controllers: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class MeasurementTool:
    """``6dmt``: a (legacy) measurement tool with a button bit field."""

    id: int
    quality: float
    buttons: int
    position: Vec3
    rotation: Matrix9


@dataclass(frozen=True, slots=True)
class HumanJoint:
    """One ART-Human joint; ``angles`` are DTrack's deprecated joint angles (degrees)."""

    id: int
    quality: float
    position: Vec3
    angles: Vec3
    rotation: Matrix9


@dataclass(frozen=True, slots=True)
class Human:
    """``6dj``: one ART-Human model and its joints."""

    id: int
    joints: tuple[HumanJoint, ...]


@dataclass(frozen=True, slots=True)
class InertialBody:
    """``6di``: a hybrid body; ``state`` 0 none, 1 inertial, 2 optical, 3 both."""

    id: int
    state: int
    error: float
    position: Vec3
    rotation: Matrix9


@dataclass(frozen=True, slots=True)
class Marker:
    """``3d``: a single marker."""

    id: int
    quality: float
    position: Vec3


@dataclass(frozen=True, slots=True)
class Finger:
    """One finger of a ``gl`` hand: tip pose, tip radius, phalanx lengths and angles (deg)."""

    position: Vec3
    rotation: Matrix9
    tip_radius: float
    outer_length: float
    outer_middle_angle: float
    middle_length: float
    middle_inner_angle: float
    inner_length: float


@dataclass(frozen=True, slots=True)
class Hand:
    """``gl``: a Fingertracking hand; ``side`` 0 left, 1 right."""

    id: int
    quality: float
    side: int
    position: Vec3
    rotation: Matrix9
    fingers: tuple[Finger, ...]


@dataclass(frozen=True, slots=True)
class Timestamp2:
    """``ts2`` (DTRACK3): seconds since the Unix epoch, microseconds, latency in microseconds."""

    seconds: int
    microseconds: int
    latency_us: int


@dataclass(frozen=True, slots=True)
class DTrackFrame:
    """One datagram. A ``None`` field is a line that was absent; an empty tuple is ``6d 0``.

    ``*_calibrated`` are the calibrated counts sent on the same line (``6df2``/``6dj``) or on
    their own line (``6dcal``/``glcal``). ``ignored_lines`` names unknown identifiers seen.
    """

    frame_counter: int | None = None
    timestamp: float | None = None
    timestamp2: Timestamp2 | None = None
    bodies_calibrated: int | None = None
    bodies: tuple[Body6D, ...] | None = None
    flysticks_calibrated: int = 0
    flysticks: tuple[Flystick, ...] | None = None
    tools: tuple[MeasurementTool, ...] | None = None
    hands_calibrated: int | None = None
    hands: tuple[Hand, ...] | None = None
    humans_calibrated: int = 0
    humans: tuple[Human, ...] | None = None
    inertial: tuple[InertialBody, ...] | None = None
    markers: tuple[Marker, ...] | None = None
    ignored_lines: tuple[str, ...] = ()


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
        values = tuple(map(float, texts))
    except ValueError:
        values = ()
    if len(values) != len(texts) or any("_" in t for t in texts):
        bad = next(t for t in texts if not _is_float(t))
        raise DTrackDecodeError(f"not a number: {bad!r:.30}")
    return values


# Python's int() and float() also read "1_000"; DTrack numbers are C decimal text.
def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return "_" not in text


def _int(text: str) -> int:
    try:
        if "_" not in text:
            return int(text)
    except ValueError:
        pass
    raise DTrackDecodeError(f"not an integer: {text!r:.30}")


def _float(text: str) -> float:
    if not _is_float(text):
        raise DTrackDecodeError(f"not a number: {text!r:.30}")
    return float(text)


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
    fast = _parse_6dj_exact(rest)
    return fast if fast is not None else _parse_6dj_general(rest)


def _parse_6dj_general(rest: str) -> tuple[int, tuple[Human, ...]]:
    """Any valid 6dj line (extra values in blocks, trailing blocks); the error for any other."""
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


# The fast path for 6dj lines as DTrack sends them: every block holds exactly the values the
# format defines. The line is split once into tokens with each bracket a token of its own
# (inside a block these are exactly what block.split() gives); a joint is then 23 tokens,
#   [ id quality ] [ x y z eta theta phi ] [ b0 ... b8 ]
# at fixed offsets, so strided slices check the layout and read each value column at once.
_JOINT_TOKENS = 23
_OPEN_AT, _CLOSE_AT = (0, 4, 12), (3, 11, 22)  # bracket offsets within one joint's tokens
_POSITION_AT, _ANGLES_AT, _ROTATION_AT = range(5, 8), range(8, 11), range(13, 22)


def _bracket_tokens(text: str) -> list[str]:
    return text.replace("[", " [ ").replace("]", " ] ").split()


def _parse_6dj_exact(rest: str) -> tuple[int, tuple[Human, ...]] | None:
    """The line's humans when every block has exactly its defined values, else None.

    None means "not this layout" (or not valid): the general parser then decodes the line or
    raises, so results and errors are the general parser's by construction.
    """
    opener = rest.find("[")
    head = (rest if opener < 0 else rest[:opener]).split()
    if len(head) < 2:
        return None
    try:
        calibrated, n_humans = int(head[0]), int(head[1])
    except ValueError:
        return None
    text = "" if opener < 0 else rest[opener:]
    tokens = _bracket_tokens(text)
    if calibrated < 0 or n_humans < 0 or "_" in rest:
        return None
    at = 0
    humans = []
    for _ in range(n_humans):
        header = tokens[at : at + 4]
        if len(header) < 4 or header[0] != "[" or header[3] != "]":
            return None
        try:  # a bracket in place of a value fails here too
            ident, n_joints = int(header[1]), int(header[2])
        except ValueError:
            return None
        if n_joints < 0:
            return None
        joints = tokens[at + 4 : at + 4 + _JOINT_TOKENS * n_joints]
        at += 4 + _JOINT_TOKENS * n_joints
        if len(joints) != _JOINT_TOKENS * n_joints or not _brackets_in_place(joints, n_joints):
            return None
        columns = [joints[k::_JOINT_TOKENS] for k in range(_JOINT_TOKENS)]
        try:  # a value that is not a number, or a bracket out of place, fails here
            human = Human(
                ident,
                tuple(
                    map(
                        HumanJoint,
                        map(int, columns[1]),
                        map(float, columns[2]),
                        zip(*(map(float, columns[k]) for k in _POSITION_AT), strict=True),
                        zip(*(map(float, columns[k]) for k in _ANGLES_AT), strict=True),
                        zip(*(map(float, columns[k]) for k in _ROTATION_AT), strict=True),
                    )
                ),
            )
        except ValueError:
            return None
        humans.append(human)
    # trailing blocks (the general parser checks and ignores them), or brackets elsewhere than
    # at the offsets checked: each bracket is a token, so the counts tell
    n_blocks = sum(1 + 3 * len(h.joints) for h in humans)
    if at != len(tokens) or text.count("[") != n_blocks or text.count("]") != n_blocks:
        return None
    return calibrated, tuple(humans)


def _brackets_in_place(joints: list[str], n_joints: int) -> bool:
    """Brackets at every bracket offset of n_joints joints (the caller counts all brackets)."""
    opens = all(joints[k::_JOINT_TOKENS].count("[") == n_joints for k in _OPEN_AT)
    return opens and all(joints[k::_JOINT_TOKENS].count("]") == n_joints for k in _CLOSE_AT)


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


# DTrack writes printable ASCII, words separated by spaces, lines ended by CR/LF. Anything else
# must not pass: str.split() would take a tab or "\x1f" for a space, splitlines() "\x1c" or
# "\x0b" for a line end.
_NOT_DTRACK_TEXT = re.compile(r"[^\x20-\x7e\r\n]")


def _lines(payload: bytes) -> Iterator[str]:
    end = payload.find(b"\0")
    body = payload if end < 0 else payload[:end]
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError as exc:
        raise DTrackDecodeError(f"not ASCII at byte {exc.start}") from None
    control = _NOT_DTRACK_TEXT.search(text)
    if control is not None:
        raise DTrackDecodeError(
            f"control character {control.group()!r} at byte {control.start()} (DTrack writes "
            "printable ASCII separated by spaces)"
        )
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
# "-0.000" after rounding: DTrack never prints a negative zero. (The "-" comes first so that
# the regex engine can jump from one "-" to the next; the look-behind then looks at the
# character before it.)
_NEGATIVE_ZERO = re.compile(r"-(?<![\d.]-)(0\.0+)(?![\d.])")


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
        joints = None if f.exact else _fixed_joints(h.joints)
        if joints is None:
            joints = "".join(
                f"[{j.id} {f.num(j.quality, 3)}]{f.pose((*j.position, *j.angles), j.rotation)}"
                for j in h.joints
            )
        parts.append(f"[{h.id} {len(h.joints)}]{joints}")
    return " ".join(parts)


# One format call per joint: the same "{}" and "{:.Nf}" conversions as the general code.
_FIXED_JOINT = "[{} {:.3f}][" + " ".join(["{:.3f}"] * 6) + "][" + " ".join(["{:.6f}"] * 9) + "]"


def _fixed_joints(joints: tuple[HumanJoint, ...]) -> str | None:
    """The joints' blocks at DTrack precision; None when a joint does not have 3 + 3 + 9
    values (the general code then writes whatever it holds)."""
    values = [(j.id, j.quality, *j.position, *j.angles, *j.rotation) for j in joints]
    if any(len(v) != 17 for v in values):
        return None
    return "".join([_FIXED_JOINT.format(*v) for v in values])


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
