"""The heap alive before a session is out of the collector's reach during it, and back after."""

from __future__ import annotations

import gc
import time
import weakref

from mocapbench.daemon.collector import long_lived_heap_frozen


class _Node:
    def __init__(self) -> None:
        self.partner: _Node | None = None


def _cycle() -> weakref.ref[_Node]:
    """A reference cycle that only the collector can free; a weak reference to watch it."""
    a, b = _Node(), _Node()
    a.partner, b.partner = b, a
    return weakref.ref(a)


def test_a_full_collection_during_a_session_does_not_walk_the_heap_from_before() -> None:
    heap = [[i] for i in range(300_000)]  # a long-lived heap, as a station's after start-up
    gc.collect()
    before = time.thread_time()
    gc.collect()
    walking_everything = time.thread_time() - before
    with long_lived_heap_frozen():
        assert gc.get_freeze_count() >= len(heap)
        before = time.thread_time()
        gc.collect()
        walking_the_session = time.thread_time() - before
    assert gc.get_freeze_count() == 0
    # the frozen 300 000 lists are not walked: a small fraction of the time, not equal to it
    assert walking_the_session < walking_everything / 3, (walking_the_session, walking_everything)


def test_garbage_from_before_a_session_is_collected_not_frozen() -> None:
    """Back to back, each session would otherwise freeze what the last one left (measured:
    a station's resident size 142 -> 1186 MB over 60 sessions)."""
    cycles = []
    for _ in range(5):  # sessions back to back, each leaving garbage behind
        with long_lived_heap_frozen():
            cycles.append(_cycle())
    with long_lived_heap_frozen():
        assert all(cycle() is None for cycle in cycles)


def test_the_heap_is_unfrozen_only_when_the_last_session_leaves() -> None:
    with long_lived_heap_frozen():
        with long_lived_heap_frozen():
            assert gc.get_freeze_count() > 0
        assert gc.get_freeze_count() > 0
        inner = _cycle()  # made during the session: collectable during it
        gc.collect()
        assert inner() is None
    assert gc.get_freeze_count() == 0
