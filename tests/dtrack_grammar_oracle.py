"""An independent reader of A.R.T.'s DTrack ASCII output, for testing our codec against.

Written from the documented line grammar (../shared/research/protocols.md §2, taken from
A.R.T.'s DTrackSDK: ``6d <n> ([id qu][sx sy sz eta theta phi][b0 … b8]) × n`` and so on) and
the SDK's reading rules, *not* from adapters/mocap/dtrack/codec.py: the grammar is data (the
``GRAMMAR`` table below, one entry per line identifier, close to the documented notation) and
one small interpreter walks a tokenised line through it. It shares no code and no data classes
with the codec; it returns plain nested tuples of the values the grammar defines, block by
block, and ``Rejected`` for anything outside the grammar.

The rules, as documented for DTrack's output and A.R.T.'s parser:

* a datagram is printable ASCII lines ending in CR and/or LF, terminated by NUL (what follows
  the NUL is not part of it); words are separated by spaces;
* a line is an identifier, then its counts, then ``[...]`` blocks of numbers; unknown
  identifiers are skipped whole (forward compatibility); a known one twice is an error;
* a block holds at least the values the grammar defines; further values in it are ignored,
  and so are further blocks after the last one the counts announce; between blocks there is
  nothing but spaces; the vendor parser skips to the first ``[``, so words after the counts
  are ignored, and so are words after the values of a line without blocks (``fr 7 …``);
* integers are decimal (``[+-]?digits``), counts are integers >= 0, reals are C decimal
  floating-point text (as ``strtod`` reads it, ``nan``/``inf`` included).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

Number = int | float
Block = tuple[Number, ...]


class Rejected(Exception):
    """The datagram is not DTrack output by the grammar."""


# -- values -------------------------------------------------------------------------------------

_INTEGER = re.compile(r"[+-]?[0-9]+")
_REAL = re.compile(
    r"[+-]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|inf|infinity|nan)", re.IGNORECASE
)


_SHAPE_OF = {"i": _INTEGER, "u": _INTEGER, "r": _REAL}


def _value(word: str, kind: str) -> Number:
    """``word`` read as kind i (integer), u (count: integer >= 0) or r (real)."""
    if not _SHAPE_OF[kind].fullmatch(word):
        raise Rejected(f"{word!r} is not of kind {kind}")
    if kind == "r":
        return float(word)
    number = int(word)
    if kind == "u" and number < 0:
        raise Rejected(f"negative count: {word!r}")
    return number


# -- the grammar as data ------------------------------------------------------------------------


@dataclass(frozen=True)
class Values:
    """One ``[...]`` block: ``"name:type ..."`` (types i integer, u count, r real; no type = r);
    ``optional`` names values read only when the block holds all of them."""

    spec: str
    optional: str = ""

    def fields(self) -> list[tuple[str, str]]:
        return [_field(f) for f in self.spec.split()]

    def optional_fields(self) -> list[tuple[str, str]]:
        return [_field(f) for f in self.optional.split()]


def _field(text: str) -> tuple[str, str]:
    name, _, kind = text.partition(":")
    return name, kind or "r"


@dataclass(frozen=True)
class Repeat:
    """``( ... ) × name``: the parts, as many times as the value ``name`` read before."""

    times: str
    parts: tuple[Values | Repeat | Inputs, ...]


@dataclass(frozen=True)
class Inputs:
    """The Flystick input block: ``ceil(nbt / 32)`` button words, then ``nct`` controllers."""

    buttons: str
    controllers: str


@dataclass(frozen=True)
class ItemLine:
    """``keyword <counts> (item) × <last count>``."""

    counts: tuple[str, ...]
    item: tuple[Values | Repeat | Inputs, ...]


@dataclass(frozen=True)
class PlainLine:
    """``keyword <value> ...`` without blocks."""

    spec: str


LOCATION = Values("sx sy sz")
ROTATION = Values("b0 b1 b2 b3 b4 b5 b6 b7 b8")

GRAMMAR: dict[str, ItemLine | PlainLine] = {
    "fr": PlainLine("frameCounter:u"),
    "ts": PlainLine("seconds:r"),
    "ts2": PlainLine("seconds:u microseconds:u latency:u"),
    "6dcal": PlainLine("calibrated:u"),
    "glcal": PlainLine("calibrated:u"),
    "6d": ItemLine(
        ("n",), (Values("id:i qu"), Values("sx sy sz", optional="eta theta phi"), ROTATION)
    ),
    "6df2": ItemLine(
        ("calibrated", "n"),
        (Values("id:i qu nbt:u nct:u"), LOCATION, ROTATION, Inputs("nbt", "nct")),
    ),
    "6dmt": ItemLine(("n",), (Values("id:i qu bt:i"), LOCATION, ROTATION)),
    "gl": ItemLine(
        ("n",),
        (
            Values("id:i qu lr:i nf:u"),
            LOCATION,
            ROTATION,
            Repeat("nf", (LOCATION, ROTATION, Values("ro lo alphaoi lm alphami li"))),
        ),
    ),
    "6dj": ItemLine(
        ("calibrated", "n"),
        (
            Values("id:i nJoints:u"),
            Repeat("nJoints", (Values("jid:i qu"), Values("sx sy sz ang0 ang1 ang2"), ROTATION)),
        ),
    ),
    "6di": ItemLine(("n",), (Values("id:i st:i err"), LOCATION, ROTATION)),
    "3d": ItemLine(("n",), (Values("id:i qu"), LOCATION)),
}


# -- tokens -------------------------------------------------------------------------------------

_OUTSIDE_THE_CHARSET = re.compile(r"[^\x20-\x7e\r\n]")
_TOKEN = re.compile(r"\[|\]|[^ \[\]]+")


def _tokens(text: str) -> list[str]:
    """``[``, ``]`` and words; spaces only separate."""
    return _TOKEN.findall(text)


def _blocks(text: str) -> list[list[str]]:
    """The words of each block of ``text``, which must be blocks and spaces only."""
    blocks: list[list[str]] = []
    current: list[str] | None = None
    for token in _tokens(text):
        if token == "[":
            if current is not None:
                raise Rejected("'[' inside a block")
            current = []
        elif token == "]":
            if current is None:
                raise Rejected("']' outside a block")
            blocks.append(current)
            current = None
        elif current is None:
            raise Rejected(f"word outside a block: {token!r}")
        else:
            current.append(token)
    if current is not None:
        raise Rejected("block not closed")
    return blocks


# -- the interpreter ----------------------------------------------------------------------------


class _Walk:
    """Reads one line's blocks through its grammar, keeping the values named so far."""

    def __init__(self, blocks: list[list[str]]) -> None:
        self.blocks = blocks
        self.at = 0
        self.named: dict[str, Number] = {}

    def next_block(self) -> list[str]:
        if self.at == len(self.blocks):
            raise Rejected("the counts announce more blocks than the line has")
        self.at += 1
        return self.blocks[self.at - 1]

    def read(self, part: Values | Repeat | Inputs) -> list[Block]:
        if isinstance(part, Repeat):
            out: list[Block] = []
            for _ in range(int(self.named[part.times])):
                for inner in part.parts:
                    out += self.read(inner)
            return out
        if isinstance(part, Inputs):
            n_words = (int(self.named[part.buttons]) + 31) // 32
            fields = [("bt", "i")] * n_words + [("ct", "r")] * int(self.named[part.controllers])
            return [self._values(fields, [])]
        return [self._values(part.fields(), part.optional_fields())]

    def _values(self, fields: list[tuple[str, str]], optional: list[tuple[str, str]]) -> Block:
        words = self.next_block()
        if len(words) < len(fields):
            raise Rejected(f"block of {len(words)} values where {len(fields)} are defined")
        present = (fields + optional)[: len(words)]
        values = [_value(word, kind) for (_, kind), word in zip(present, words, strict=False)]
        self.named.update((name, v) for (name, _), v in zip(present, values, strict=False))
        complete = len(present) == len(fields) + len(optional)
        return tuple(values if complete else values[: len(fields)])


def _item_line(grammar: ItemLine, rest: str) -> tuple[Block, tuple[tuple[Block, ...], ...]]:
    head, bracket, tail = rest.partition("[")
    words = head.split(" ")
    words = [w for w in words if w]
    if len(words) < len(grammar.counts):
        raise Rejected(f"{len(grammar.counts)} count(s) expected before the blocks")
    counts = tuple(_value(w, "u") for w in words[: len(grammar.counts)])
    walk = _Walk(_blocks(bracket + tail))
    items = []
    for _ in range(counts[-1]):
        walk.named = {}
        blocks: list[Block] = []
        for part in grammar.item:
            blocks += walk.read(part)
        items.append(tuple(blocks))
    return counts, tuple(items)


def _plain_line(grammar: PlainLine, rest: str) -> Block:
    words = [w for w in rest.split(" ") if w]
    fields = [_field(f) for f in grammar.spec.split()]
    if len(words) < len(fields):
        raise Rejected(f"{len(fields)} value(s) expected")
    return tuple(_value(word, kind) for (_, kind), word in zip(fields, words, strict=False))


@dataclass(frozen=True)
class Datagram:
    """The known lines by identifier (plain lines: their values; item lines: ``(counts,
    items)``, an item being its blocks in wire order) and the unknown identifiers seen."""

    lines: dict[str, object]
    unknown: tuple[str, ...]


def read(payload: bytes) -> Datagram:
    """The datagram by the grammar; :class:`Rejected` when it is not DTrack output."""
    text_bytes = payload.split(b"\0", 1)[0]
    try:
        text = text_bytes.decode("ascii")
    except UnicodeDecodeError:
        raise Rejected("not ASCII") from None
    bad = _OUTSIDE_THE_CHARSET.search(text)
    if bad:
        raise Rejected(f"character {bad.group()!r} is not printable ASCII")
    lines: dict[str, object] = {}
    unknown: list[str] = []
    for raw in re.split(r"[\r\n]", text):
        line = raw.strip(" ")
        if not line:
            continue
        keyword, _, rest = line.partition(" ")
        grammar = GRAMMAR.get(keyword)
        if grammar is None:
            unknown.append(keyword)
        elif keyword in lines:
            raise Rejected(f"{keyword} twice")
        elif isinstance(grammar, PlainLine):
            lines[keyword] = _plain_line(grammar, rest)
        else:
            lines[keyword] = _item_line(grammar, rest)
    return Datagram(lines, tuple(unknown))
