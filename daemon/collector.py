"""The garbage collector kept off the session's critical path.

CPython's full (generation 2) collection stops every thread of the process while it walks every
tracked object, so its pause grows with the heap: about 0.1 s of CPU for a station's 125 000
objects, 0.3 s for 3 million (measured in docs/reliability.md, "Pauses of the collector"), and
two or three times that on a PC whose CPUs the vendor's software keeps busy. The treadmill's
heartbeat stops with it. What is alive when a session starts (modules, the scoring stack,
earlier sessions' caches) lives on, so walking it again during the session only costs pause:
:func:`long_lived_heap_frozen` moves it out of the collector's reach (:func:`gc.freeze`) until
the session ends, so a collection during the session walks only what the session allocated.
The freeze is preceded by one full collection, while the belt is still stopped: garbage frozen
with the rest would be out of reach for the whole session, and with sessions back to back
(each freezing what the last one left) it would never be collected. That was measured: 60
sessions through one `serve`, the station's resident size 142 -> 1186 MB without the
collection before the freeze.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import threading
import time
from collections.abc import Iterator

logger = logging.getLogger(__name__)

_lock = threading.Lock()
_sessions = 0  # sessions of this process inside long_lived_heap_frozen


@contextlib.contextmanager
def long_lived_heap_frozen() -> Iterator[None]:
    """Collect, then freeze what survived, for the duration of the block (call it while the
    belt is stopped; nestable: the heap is unfrozen when the last session leaves)."""
    global _sessions
    with _lock:
        _sessions += 1
        if _sessions == 1:
            started = time.perf_counter()
            gc.collect()
            gc.freeze()
            logger.debug(
                "%d objects frozen for the session (collected first in %.0f ms)",
                gc.get_freeze_count(),
                (time.perf_counter() - started) * 1e3,
            )
    try:
        yield
    finally:
        with _lock:
            _sessions -= 1
            if _sessions == 0:
                gc.unfreeze()
