"""Fixtures for the NatNet tests: the real captures in ../shared/fixtures/natnet."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

FIXTURES = Path(__file__).resolve().parents[4] / ".." / "shared" / "fixtures" / "natnet"


@pytest.fixture
def natnet_packet() -> Callable[[str], bytes]:
    """Bytes of one real NatNet capture from ../shared/fixtures/natnet (skip when absent)."""

    def read(name: str) -> bytes:
        path = FIXTURES / name
        if not path.is_file():
            pytest.skip(f"NatNet fixture {name} not found in {FIXTURES.resolve()}")
        return path.read_bytes()

    return read
