"""The same sweep on a Dask distributed cluster (a LocalCluster of two worker processes, a
real scheduler on loopback, addressed as ``dask://HOST:PORT``): exactly the local executor's
stored results; a worker killed mid-sweep loses no result and duplicates none."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session
from storage_testing import database_url
from sweep_testing import SWEEP_TOML, Recorded, store_sessions

from mocapbench.daemon.storage import Database
from mocapbench.daemon.storage.models import ScoreSet
from mocapbench.daemon.storage.selection import parse_selection
from mocapbench.daemon.sweep import ORIGIN, TaskOutcome, execute, parse_sweep, plan_sweep

distributed = pytest.importorskip("distributed")

SWEEP = parse_sweep(SWEEP_TOML)


@pytest.fixture
def cluster() -> Iterator[Any]:
    with distributed.LocalCluster(
        n_workers=2,
        processes=True,
        threads_per_worker=1,
        dashboard_address=":0",  # any free port: 8787 may be taken on a shared machine
        host="127.0.0.1",
    ) as local:
        yield local


def _address(cluster: Any) -> str:
    return "dask://" + str(cluster.scheduler_address).removeprefix("tcp://")


def _migrated(url: str, recordings: list[Recorded]) -> Database:
    db = Database.from_url(url)
    db.upgrade()
    store_sessions(db, recordings)
    return db


def _stored(db: Database) -> dict[tuple[int, str], dict[str, Any]]:
    """Per (session, parameters hash): the set's score rows and document, as stored."""
    with Session(db.engine) as session:
        sets = session.execute(
            select(ScoreSet.id, ScoreSet.session_id, ScoreSet.params_hash).where(
                ScoreSet.origin == ORIGIN
            )
        ).all()
    out: dict[tuple[int, str], dict[str, Any]] = {}
    details = {sid: db.session_detail(sid) for sid in {s for _, s, _ in sets}}
    for set_id, sid, digest in sets:
        key = (int(sid), str(digest))
        assert key not in out, f"a second set of {key}"
        (entry,) = [s for s in details[sid]["score_sets"] if s["id"] == set_id]
        rows = sorted(
            (
                r["measure"],
                r["side"] or "",
                r["stage_index"] if r["stage_index"] is not None else -1,
                r["value"],
                r["low"],
                r["high"],
            )
            for r in entry["scores"]
        )
        out[key] = {"rows": rows, "document": db.score_document(set_id)}
    return out


def test_a_dask_cluster_gives_exactly_the_local_results(
    db_url: str, tmp_path: Path, recordings: list[Recorded], cluster: Any
) -> None:
    backend = "sqlite" if db_url.startswith("sqlite") else "postgresql"
    with database_url(backend, tmp_path / "dask") as dask_url:
        local_db = _migrated(db_url, recordings)
        dask_db = _migrated(dask_url, recordings)
        query = parse_selection("id>=1")
        local_run = execute(plan_sweep(local_db, db_url, query, SWEEP), "local", workers=2)
        dask_run = execute(plan_sweep(dask_db, dask_url, query, SWEEP), _address(cluster))
        assert not local_run.failed and not dask_run.failed
        assert local_run.added == dask_run.added == 24
        with distributed.Client(cluster) as client:
            worker_pids = set(client.run(os.getpid).values())
        assert {o.pid for o in dask_run.outcomes} <= worker_pids  # scored on the cluster
        local, remote = _stored(local_db), _stored(dask_db)
        assert len(local) == 24
        assert local == remote  # every value, interval and document, exactly
        local_db.close()
        dask_db.close()


def test_a_worker_killed_mid_sweep_loses_no_result_and_duplicates_none(
    db_url: str, recordings: list[Recorded], cluster: Any
) -> None:
    db = _migrated(db_url, recordings)
    plan = plan_sweep(db, db_url, parse_selection("id>=1"), SWEEP)
    killed: list[tuple[int, list[str]]] = []
    with distributed.Client(cluster) as client:

        def kill_a_busy_worker(outcome: TaskOutcome) -> None:
            if killed:
                return
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:  # a worker in the middle of a task
                busy = {w: keys for w, keys in client.processing().items() if keys}
                if busy:
                    address, keys = next(iter(busy.items()))
                    pid = client.run(os.getpid, workers=[address])[address]
                    os.kill(pid, signal.SIGKILL)
                    killed.append((pid, [str(k) for k in keys]))
                    return
                time.sleep(0.02)

        run = execute(plan, _address(cluster), on_outcome=kill_a_busy_worker)
    assert killed, "no worker was busy to kill"
    pid, lost_keys = killed[0]
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # it is dead
    assert lost_keys  # it held a task when it died
    assert not run.failed, [o.error for o in run.failed]
    assert len(run.outcomes) == 24  # every task answered once to the driver
    stored = _stored(db)  # raises on a second set of one identity
    assert set(stored) == {(t.session_id, t.params_hash) for t in plan.tasks}
    db.close()
