"""Side-by-side benchmarks against peers; ``make bench`` runs them all (``python -m benchmarks``).

Each module here has a ``main(argv: list[str]) -> None`` that prints its own table; results and
the command that produced them are recorded in docs/benchmarks.md.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any


def best_of(repeats: int, work: Callable[[], Any]) -> float:
    """The shortest wall time of ``repeats`` runs of ``work`` (the least disturbed run)."""
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        work()
        times.append(time.perf_counter() - started)
    return min(times)
