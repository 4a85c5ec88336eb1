"""Database writes of a running session, off the session's event loop.

The session engine, the treadmill heartbeat and the frame pump share one event loop; a database
call on it (a PostgreSQL server that hangs, an SQLite file another process locked) would stop
them all. So a session never writes directly: it hands each write to a :class:`DatabaseWriter`,
whose one worker thread applies the writes in the order they were submitted. A write that fails
because the database is unreachable is kept and retried (backing off up to ``retry_max_s``), so
an outage delays rows but loses none; a write the database refuses for any other reason is
logged, counted and dropped (retrying it could only fail again).

Writes are callables of the :class:`Database`, so a later write can use what an earlier one
returned (an id) through the caller's own state: the worker runs them strictly in order.
"""

from __future__ import annotations

import concurrent.futures
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, TypeVar

from .database import Database, DatabaseUnreachable, StorageError

logger = logging.getLogger(__name__)

T = TypeVar("T")

#: more writes than a session makes (journal, stages, steps, scores are a few hundred at most)
QUEUE_LIMIT = 100_000


@dataclass(frozen=True)
class WriterStatus:
    """What the operator is shown about the database while a session runs."""

    pending: int
    written: int
    refused: int
    #: the first failed attempt of the current outage (None while the database answers)
    unreachable_since: datetime | None
    last_error: str | None

    @property
    def message(self) -> str:
        if self.unreachable_since is None:
            return "database reachable"
        since = self.unreachable_since.astimezone().strftime("%H:%M:%S")
        return (
            f"database unreachable since {since}, {self.pending} write(s) kept, retrying "
            f"({self.last_error})"
        )


StatusListener = Callable[[WriterStatus], None]


@dataclass
class _Write:
    action: str
    apply: Callable[[Database], Any]
    future: concurrent.futures.Future[Any]


_STOP = object()


class DatabaseWriter:
    """``writer.submit("journal", lambda db: db.add_journal(...))``; ``writer.close()`` at the end.

    ``on_status`` is called (from the worker thread) when the database becomes unreachable and
    when it answers again.
    """

    def __init__(
        self,
        db: Database,
        *,
        name: str = "db-writer",
        retry_initial_s: float = 0.2,
        retry_max_s: float = 5.0,
        on_status: StatusListener | None = None,
    ) -> None:
        self.db = db
        self.retry_initial_s = retry_initial_s
        self.retry_max_s = retry_max_s
        self.on_status = on_status
        self._queue: queue.Queue[_Write | object] = queue.Queue(QUEUE_LIMIT)
        self._lock = threading.Lock()
        self._pending = 0
        self._written = 0
        self._refused = 0
        self._unreachable_since: datetime | None = None
        self._last_error: str | None = None
        self._idle = threading.Condition(self._lock)
        self._closed = False
        self._thread = threading.Thread(target=self._work, name=name, daemon=True)
        self._thread.start()

    # -- the caller's side (any thread, never blocks) ---------------------------------------

    def submit(self, action: str, apply: Callable[[Database], T]) -> concurrent.futures.Future[T]:
        """Queue one write; its future resolves with what ``apply`` returned (or its error)."""
        future: concurrent.futures.Future[T] = concurrent.futures.Future()
        with self._lock:
            if self._closed:
                raise StorageError(f"cannot {action}: the database writer is closed")
            self._pending += 1
        try:
            self._queue.put_nowait(_Write(action, apply, future))
        except queue.Full:
            with self._lock:
                self._pending -= 1
            raise StorageError(
                f"cannot {action}: {QUEUE_LIMIT} database writes already waiting"
            ) from None
        return future

    @property
    def status(self) -> WriterStatus:
        with self._lock:
            return WriterStatus(
                self._pending,
                self._written,
                self._refused,
                self._unreachable_since,
                self._last_error,
            )

    def drain(self, timeout_s: float | None = None) -> bool:
        """Wait until every submitted write was applied (or refused); False on timeout."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._idle:
            while self._pending:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._idle.wait(left)
        return True

    def close(self, timeout_s: float | None = None) -> bool:
        """Take no more writes; wait up to ``timeout_s`` for the queued ones. True when all
        were applied; otherwise the worker goes on retrying in the background for as long
        as this process lives."""
        with self._lock:
            self._closed = True
        drained = self.drain(timeout_s)
        if drained:
            self._queue.put(_STOP)
            self._thread.join(timeout=5.0)
        return drained

    # -- the worker thread ------------------------------------------------------------------

    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            assert isinstance(item, _Write)
            self._apply(item)
            with self._idle:
                self._pending -= 1
                self._idle.notify_all()

    def _apply(self, write: _Write) -> None:
        delay = self.retry_initial_s
        while True:
            try:
                result = write.apply(self.db)
            except DatabaseUnreachable as exc:
                self._unreachable(str(exc))
                time.sleep(delay)
                delay = min(self.retry_max_s, delay * 2)
                continue
            except Exception as exc:  # refused: a retry cannot help; the rest goes on
                logger.error("database write %r refused: %s", write.action, exc)
                with self._lock:
                    self._refused += 1
                write.future.set_exception(exc)
                return
            self._reachable()
            with self._lock:
                self._written += 1
            write.future.set_result(result)
            return

    def _unreachable(self, error: str) -> None:
        with self._lock:
            first = self._unreachable_since is None
            if first:
                self._unreachable_since = datetime.now(UTC)
            self._last_error = error
        if first:
            status = self.status
            logger.warning("%s", status.message)
            self._notify(status)

    def _reachable(self) -> None:
        with self._lock:
            if self._unreachable_since is None:
                return
            since = self._unreachable_since
            self._unreachable_since = None
            self._last_error = None
        status = self.status
        outage = (datetime.now(UTC) - since).total_seconds()
        logger.warning(
            "database reachable again after %.1f s; %d write(s) still queued",
            outage,
            status.pending,
        )
        self._notify(status)

    def _notify(self, status: WriterStatus) -> None:
        if self.on_status is None:
            return
        try:
            self.on_status(status)
        except Exception:
            logger.exception("database status listener failed")
