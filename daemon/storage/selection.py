"""A small, safe language to choose sessions: ``system=art and state=done and id>=10``.

A query is conditions joined by ``and``; each is FIELD OP VALUE. Fields are a fixed list (each
mapped to one column here), values are bound parameters: nothing the user types ever becomes
SQL text. A query that does not parse is a ``MocapbenchError`` of one line naming what is wrong.

==========  =========================  ====================================
field       operators                  value
==========  =========================  ====================================
id          = != < <= > >=             an integer
system      = !=                       a mocap system's name
subject     = !=                       a subject code
station     = !=                       a station's name
state       = !=                       a session state (done, aborted, ...)
operator    = !=                       the operator's name
==========  =========================  ====================================

A value is a bare word (letters, digits, ``._-:/+@``) or quoted with ``"`` or ``'`` (then any
character but that quote).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from mocapbench.motion.errors import MocapbenchError

TEXT_FIELDS = ("system", "subject", "station", "state", "operator")
INTEGER_FIELDS = ("id",)
FIELDS = INTEGER_FIELDS + TEXT_FIELDS
TEXT_OPERATORS = ("=", "!=")
INTEGER_OPERATORS = ("=", "!=", "<", "<=", ">", ">=")
_TOKEN = re.compile(
    r"""\s*(?:
        (?P<op><=|>=|!=|=|<|>)
      | "(?P<dq>[^"]*)"
      | '(?P<sq>[^']*)'
      | (?P<word>[A-Za-z0-9._\-:/+@]+)
    )""",
    re.VERBOSE,
)


@dataclass(frozen=True)
class Condition:
    field: str
    op: str
    value: str | int


def _tokens(query: str) -> list[tuple[str, str]]:
    """(kind, text) pairs: kind op, value (quoted) or word."""
    out: list[tuple[str, str]] = []
    position = 0
    stripped = query.rstrip()
    while position < len(stripped):
        match = _TOKEN.match(stripped, position)
        if match is None or match.end() == position:
            rest = stripped[position:].strip()
            raise MocapbenchError(
                f"--where: cannot read {rest[:20]!r}: a value with spaces or symbols needs quotes"
            )
        if match.group("op") is not None:
            out.append(("op", match.group("op")))
        elif match.group("dq") is not None:
            out.append(("value", match.group("dq")))
        elif match.group("sq") is not None:
            out.append(("value", match.group("sq")))
        else:
            out.append(("word", match.group("word")))
        position = match.end()
    return out


def parse_selection(query: str) -> tuple[Condition, ...]:
    """``"system=art and id>=3"`` -> its conditions; a clear one-line error otherwise."""
    tokens = _tokens(query)
    if not tokens:
        raise MocapbenchError("--where: empty query (e.g. 'state=done', 'id>=1' for all)")
    conditions: list[Condition] = []
    index = 0
    while True:
        if index + 3 > len(tokens):
            raise MocapbenchError(
                "--where: expected FIELD OP VALUE"
                + (f" after {conditions[-1].field}" if conditions else "")
                + f" (fields: {', '.join(FIELDS)})"
            )
        (kind, field), (op_kind, op), (value_kind, value) = tokens[index : index + 3]
        field = field.lower()
        if kind != "word" or field not in FIELDS:
            raise MocapbenchError(f"--where: unknown field {field!r}; fields: {', '.join(FIELDS)}")
        if op_kind != "op":
            raise MocapbenchError(f"--where: {field} needs an operator (=, !=, <, ...)")
        if value_kind == "op":
            raise MocapbenchError(f"--where: {field}{op} needs a value")
        conditions.append(_condition(field, op, value))
        index += 3
        if index == len(tokens):
            return tuple(conditions)
        kind, word = tokens[index]
        if kind != "word" or word.lower() != "and":
            raise MocapbenchError(f"--where: expected 'and' between conditions, not {word!r}")
        index += 1


def _condition(field: str, op: str, value: str) -> Condition:
    if field in INTEGER_FIELDS:
        if op not in INTEGER_OPERATORS:
            raise MocapbenchError(f"--where: {field} takes {' '.join(INTEGER_OPERATORS)}")
        if not re.fullmatch(r"[0-9]{1,18}", value):
            raise MocapbenchError(f"--where: {field}{op}{value}: {field} is a whole number")
        return Condition(field, op, int(value))
    if op not in TEXT_OPERATORS:
        raise MocapbenchError(f"--where: {field} takes = or != (not {op})")
    return Condition(field, op, value)


def compare(column: Any, op: str, value: Any) -> Any:
    """The SQLAlchemy expression ``column OP value`` (value bound as a parameter)."""
    if op == "=":
        return column == value
    if op == "!=":
        return column != value
    if op == "<":
        return column < value
    if op == "<=":
        return column <= value
    if op == ">":
        return column > value
    if op == ">=":
        return column >= value
    raise MocapbenchError(f"unknown operator {op!r}")  # parse_selection never makes one
