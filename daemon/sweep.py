"""A parameter sweep: every chosen session scored again with every named parameter set.

``mocapbench rescore --where QUERY --sweep FILE [--executor local|dask://HOST:PORT]``. Each
(session, parameter set) is one task, a plain picklable function of its arguments
(``run_sweep_task``): it opens the database itself, scores the session's frames file and stores
a score set of origin ``sweep`` carrying the hash of its parameters. That hash, the session and
the origin are the set's identity, unique in the database (revision 0005), so

* a sweep started again plans only the (session, set) pairs not stored yet, and
* a task run twice (a cluster re-runs the tasks of a worker it lost) stores one set: the second
  finds it, or loses the insert race on the unique index and returns the first's id.

The local executor is a process pool of this machine; ``dask://`` hands the same tasks to the
scheduler of an existing Dask distributed cluster (its workers must reach the frames files at
the paths stored in the database, and the database at the URL given). After the tasks, the
sweep is summed up as the stability of the ranking: per parameter set, systems (or sessions,
when only one system is chosen) ranked by PCA efficiency and by entropy, and how far each
ranking is from the baseline set's (Kendall's tau, positions moved).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
import tomllib
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from multiprocessing import forkserver, get_context
from multiprocessing.context import BaseContext
from pathlib import Path
from typing import Any

from mocapbench.motion import MocapbenchError
from mocapbench.scoring.params import ScoringParameters

from .score_overrides import parameters_from_dict, parse_overrides
from .storage import Database
from .storage.selection import Condition

logger = logging.getLogger(__name__)

ORIGIN = "sweep"
#: the measures a sweep's ranking is summed up by, and whether higher is better
RANK_MEASURES = {"pca_efficiency": True, "entropy_bits": False}
_SET_NAME = "a set's name is letters, digits, '.', '_' or '-'"
#: times a local pool is started again after one of its processes died (the tasks it held
#: are run again; their identity keeps that from storing any set twice)
LOCAL_POOL_RESTARTS = 3
#: thread-count variables of the BLAS libraries (a user's own setting is kept)
_ONE_THREAD = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def params_hash(params: ScoringParameters) -> str:
    """SHA-256 of the parameters' canonical JSON: the same content, the same hash, whatever
    the set is called or in what order its keys were written."""
    text = json.dumps(params.as_dict(), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


# -- the sweep file ----------------------------------------------------------------------------


@dataclass(frozen=True)
class ParameterSet:
    name: str
    params: ScoringParameters
    params_hash: str
    #: the overrides as written (KEY=VALUE texts), for the operator
    overrides: tuple[str, ...] = ()


@dataclass(frozen=True)
class Sweep:
    sets: tuple[ParameterSet, ...]
    baseline: str

    def by_name(self, name: str) -> ParameterSet:
        return next(s for s in self.sets if s.name == name)


def _override_text(key: str, value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float | str):
        return str(value)
    if isinstance(value, list) and all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in value
    ):
        return ",".join(str(v) for v in value)
    raise MocapbenchError(f"{key}: expected a number, text, true/false or a list of numbers")


def _overrides(table: dict[str, Any]) -> list[str]:
    items: list[str] = []
    for key, value in table.items():
        if key == "joints" and isinstance(value, dict):  # [sets.NAME.joints] left_foot = ...
            items += [f"joints.{k}={_override_text(f'joints.{k}', v)}" for k, v in value.items()]
        else:
            items.append(f"{key}={_override_text(key, value)}")
    return items


def parse_sweep(text: str, source: str = "sweep file") -> Sweep:
    """A sweep file's text -> its parameter sets, each checked by the ``--param`` parser;
    a bad key or value is an error naming the set and the key."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MocapbenchError(f"{source}: not TOML: {exc}") from None
    unknown = set(data) - {"sets", "baseline"}
    if unknown:
        raise MocapbenchError(
            f"{source}: unknown key(s) {', '.join(sorted(unknown))}: a sweep file holds "
            "[sets.NAME] tables and an optional baseline = NAME"
        )
    tables = data.get("sets")
    if not isinstance(tables, dict) or not tables:
        raise MocapbenchError(f"{source}: no parameter set: add [sets.NAME] tables")
    sets: list[ParameterSet] = []
    seen: dict[str, str] = {}
    for name, table in tables.items():
        if not isinstance(table, dict):
            raise MocapbenchError(f"{source}: sets.{name} must be a table ([sets.{name}])")
        if not all(c.isalnum() or c in "._-" for c in name):
            raise MocapbenchError(f"{source}: set {name!r}: {_SET_NAME}")
        try:
            items = _overrides(table)
            params = parse_overrides(items)
        except MocapbenchError as exc:
            detail = str(exc).removeprefix("--param ")
            raise MocapbenchError(f"{source}: set {name!r}: {detail}") from None
        digest = params_hash(params)
        if digest in seen:
            raise MocapbenchError(
                f"{source}: sets {seen[digest]!r} and {name!r} have the same parameters"
            )
        seen[digest] = name
        sets.append(ParameterSet(name, params, digest, tuple(items)))
    baseline = data.get("baseline", sets[0].name)
    if not isinstance(baseline, str) or baseline not in tables:
        raise MocapbenchError(
            f"{source}: baseline {baseline!r} is not one of the sets ({', '.join(tables)})"
        )
    return Sweep(tuple(sets), baseline)


def load_sweep(path: Path) -> Sweep:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise MocapbenchError(f"sweep file {path}: {exc.strerror or exc}") from None
    return parse_sweep(text, source=str(path))


# -- one task ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepTask:
    """One session scored with one parameter set: all a worker needs, picklable."""

    session_id: int
    set_name: str
    parameters: dict[str, Any]
    params_hash: str
    #: the database URL as the worker opens it (password included: workers need it)
    url: str

    @property
    def key(self) -> str:
        """A name unique to the task's identity (a Dask key: the scheduler runs it once)."""
        return f"mocapbench-sweep-{self.session_id}-{self.params_hash[:16]}"


@dataclass(frozen=True)
class TaskOutcome:
    session_id: int
    set_name: str
    params_hash: str
    score_set_id: int | None
    #: True: this run stored the set; False: it was there (stored before, or by a twin task)
    added: bool
    error: str | None = None
    seconds: float = 0.0
    pid: int = 0
    #: CPU seconds of the worker process on this task (what it costs, whatever the load)
    cpu_seconds: float = 0.0


_DATABASES: dict[str, Database] = {}


def _database(url: str) -> Database:
    """One Database per URL per worker process (opening one costs a connection)."""
    db = _DATABASES.get(url)
    if db is None:
        db = _DATABASES[url] = Database.from_url(url)
    return db


def run_sweep_task(task: SweepTask) -> TaskOutcome:
    """Score ``task``'s session from its frames file with its parameters and store the set
    (origin ``sweep``) unless it is stored: what every executor runs, in a worker process."""
    from .salvage import _stage_ids, score_session
    from .session_scores import store_session_scores_once

    started, cpu_started = time.perf_counter(), time.process_time()

    def outcome(set_id: int | None, added: bool, error: str | None = None) -> TaskOutcome:
        return TaskOutcome(
            task.session_id,
            task.set_name,
            task.params_hash,
            set_id,
            added,
            error,
            time.perf_counter() - started,
            os.getpid(),
            time.process_time() - cpu_started,
        )

    try:
        db = _database(task.url)
        existing = db.find_score_set(task.session_id, origin=ORIGIN, params_hash=task.params_hash)
        if existing is not None:
            return outcome(existing, False)
        params = parameters_from_dict(task.parameters)
        detail, stages, pooled, per_stage = score_session(db, task.session_id, params)
        set_id, added = store_session_scores_once(
            db,
            task.session_id,
            (pooled, per_stage),
            stages,
            _stage_ids(detail),
            ORIGIN,
            task.params_hash,
        )
        return outcome(set_id, added)
    except MocapbenchError as exc:
        return outcome(None, False, str(exc))


# -- executors ---------------------------------------------------------------------------------

OnOutcome = Callable[[TaskOutcome], None]


def _failed(task: SweepTask, exc: BaseException) -> TaskOutcome:
    error = f"{type(exc).__name__}: {exc}"
    return TaskOutcome(task.session_id, task.set_name, task.params_hash, None, False, error)


def _preload() -> None:
    """A pool process imports the scorer once, before its first task."""
    from . import salvage  # noqa: F401


def _pool_context() -> BaseContext:
    """Pool processes forked from a fork server that imported the scorer once: a new pool
    (a restart, the next sweep of this process) starts in a fraction of a second instead of
    importing SciPy and SQLAlchemy again, and inherits nothing of this process (its threads,
    its database connections), which a plain fork would."""
    context = get_context("forkserver")
    context.set_forkserver_preload(["mocapbench.daemon.salvage", "mocapbench.daemon.sweep"])
    # One BLAS thread per process (N processes share N cores), as Dask's nanny sets for its
    # workers: the fork server is started with that environment, this process keeps its own.
    saved = {name: os.environ.get(name) for name in _ONE_THREAD}
    os.environ.update({name: value or "1" for name, value in saved.items()})
    try:
        forkserver.ensure_running()
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
    return context


def run_local(tasks: Sequence[SweepTask], workers: int, on_outcome: OnOutcome) -> None:
    """The tasks on a pool of ``workers`` processes of this machine. A pool whose process
    died is started again for the tasks it had not finished."""
    pending = {task.key: task for task in tasks}
    for attempt in range(LOCAL_POOL_RESTARTS + 1):
        if not pending:
            return
        broken = False
        pool = ProcessPoolExecutor(
            max_workers=max(1, min(workers, len(pending))),
            mp_context=_pool_context(),
            initializer=_preload,
        )
        try:
            futures: dict[Future[TaskOutcome], SweepTask] = {
                pool.submit(run_sweep_task, task): task for task in pending.values()
            }
            for future in as_completed(futures):
                task = futures[future]
                try:
                    result = future.result()
                except BrokenProcessPool:
                    broken = True  # left pending: run again by the next pool
                    continue
                except Exception as exc:  # a bug in a task: report it, go on with the others
                    result = _failed(task, exc)
                del pending[task.key]
                on_outcome(result)
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
        if broken and pending and attempt < LOCAL_POOL_RESTARTS:
            logger.warning("a pool process died: %d task(s) run again", len(pending))
    for task in pending.values():
        on_outcome(_failed(task, MocapbenchError("the pool's processes kept dying")))


def run_dask(tasks: Sequence[SweepTask], address: str, on_outcome: OnOutcome) -> None:
    """The tasks on the Dask distributed cluster whose scheduler is at ``address``
    (``dask://HOST:PORT`` or ``tcp://HOST:PORT``). Each task's key is its identity, so the
    scheduler holds it once; a task of a worker that died is run again by the scheduler (and
    by ``retries``), and finds its set stored when the first run got that far."""
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError:
        raise MocapbenchError(
            "--executor dask:// needs dask and distributed: pip install 'mocapbench[dask]'"
        ) from None
    scheduler = "tcp://" + address.removeprefix("dask://").removeprefix("tcp://")
    try:
        client = Client(scheduler, timeout=20)
    except (OSError, TimeoutError) as exc:
        raise MocapbenchError(f"no Dask scheduler at {scheduler}: {exc}") from None
    try:
        futures = {
            client.submit(run_sweep_task, task, key=task.key, retries=2): task for task in tasks
        }
        try:
            for future in dask_completed(list(futures)):
                task = futures[future]
                try:
                    result = future.result()
                except Exception as exc:  # KilledWorker after the scheduler's own retries
                    result = _failed(task, exc)
                on_outcome(result)
        except BaseException:
            client.cancel(list(futures))
            raise
    finally:
        client.close()


# -- the whole sweep ---------------------------------------------------------------------------


@dataclass
class SweepPlan:
    sweep: Sweep
    sessions: list[dict[str, Any]]
    #: chosen sessions without a frames recording (nothing to score from)
    without_frames: list[int]
    #: (session, set) pairs stored by an earlier run
    stored: int
    tasks: list[SweepTask]

    @property
    def total(self) -> int:
        return self.stored + len(self.tasks)


def plan_sweep(db: Database, url: str, conditions: Sequence[Condition], sweep: Sweep) -> SweepPlan:
    """The tasks still to run: chosen sessions with a frames recording x parameter sets, less
    the pairs already stored."""
    sessions = db.select_sessions(conditions)
    scorable = [s for s in sessions if s["frames_path"]]
    done = db.identified_score_sets([int(s["id"]) for s in scorable], origin=ORIGIN)
    tasks: list[SweepTask] = []
    stored = 0
    for summary in scorable:
        for pset in sweep.sets:
            if (int(summary["id"]), pset.params_hash) in done:
                stored += 1
                continue
            tasks.append(
                SweepTask(
                    int(summary["id"]),
                    pset.name,
                    pset.params.as_dict(),
                    pset.params_hash,
                    url,
                )
            )
    return SweepPlan(
        sweep, scorable, [int(s["id"]) for s in sessions if not s["frames_path"]], stored, tasks
    )


@dataclass
class SweepRun:
    plan: SweepPlan
    outcomes: list[TaskOutcome] = field(default_factory=list)

    @property
    def added(self) -> int:
        return sum(1 for o in self.outcomes if o.added)

    @property
    def failed(self) -> list[TaskOutcome]:
        return [o for o in self.outcomes if o.error is not None]


def worker_url(url: str) -> str:
    """The URL as workers in other processes open it: a relative SQLite path made absolute."""
    from sqlalchemy.engine import make_url

    from .storage import normalise_url

    parsed = make_url(normalise_url(url.strip()))
    if parsed.get_backend_name() == "sqlite" and parsed.database not in (None, "", ":memory:"):
        parsed = parsed.set(database=str(Path(parsed.database).expanduser().resolve()))
    elif parsed.get_backend_name() == "sqlite":
        raise MocapbenchError("a sweep needs a database file or server: not in-memory SQLite")
    return parsed.render_as_string(hide_password=False)


def execute(
    plan: SweepPlan,
    executor: str = "local",
    *,
    workers: int | None = None,
    on_outcome: OnOutcome | None = None,
) -> SweepRun:
    """Run the plan's tasks on ``executor`` (``local`` or ``dask://HOST:PORT``)."""
    run = SweepRun(plan)

    def record(outcome: TaskOutcome) -> None:
        run.outcomes.append(outcome)
        if outcome.error:
            logger.warning(
                "session %d, set %s: not scored: %s",
                outcome.session_id,
                outcome.set_name,
                outcome.error,
            )
        if on_outcome is not None:
            on_outcome(outcome)

    if not plan.tasks:
        return run
    if executor == "local":
        run_local(plan.tasks, workers or os.cpu_count() or 1, record)
    elif executor.startswith(("dask://", "tcp://")):
        run_dask(plan.tasks, executor, record)
    else:
        raise MocapbenchError(f"--executor {executor!r}: use local or dask://HOST:PORT")
    return run


# -- rank stability ----------------------------------------------------------------------------


def ranking(values: dict[str, float], higher_is_better: bool) -> list[str]:
    """Names best first (ties by name, so the order is reproducible)."""
    sign = -1.0 if higher_is_better else 1.0
    return sorted(values, key=lambda name: (sign * values[name], name))


def compare_rankings(
    baseline: dict[str, float], other: dict[str, float], higher_is_better: bool
) -> dict[str, Any]:
    """How ``other``'s ranking differs from ``baseline``'s, over the names both have:
    Kendall's tau of the values (1: same order; None: fewer than two names, or all tied),
    how many names changed position, and the largest shift."""
    from scipy.stats import kendalltau

    common = sorted(set(baseline) & set(other))
    base_order = ranking({n: baseline[n] for n in common}, higher_is_better)
    other_order = ranking({n: other[n] for n in common}, higher_is_better)
    shifts = {n: other_order.index(n) - base_order.index(n) for n in common}
    tau: float | None = None
    if len(common) >= 2:
        value = float(kendalltau([baseline[n] for n in common], [other[n] for n in common])[0])
        tau = value if math.isfinite(value) else None
    return {
        "kendall_tau": tau,
        "moved": sum(1 for s in shifts.values() if s != 0),
        "max_shift": max((abs(s) for s in shifts.values()), default=0),
        "shifts": shifts,
        "compared": len(common),
    }


def _means(
    sessions: Sequence[dict[str, Any]],
    set_of: dict[int, int],
    values: dict[int, dict[str, float | None]],
    measure: str,
    item_of: Callable[[dict[str, Any]], str],
) -> dict[str, float]:
    grouped: dict[str, list[float]] = {}
    for summary in sessions:
        set_id = set_of.get(int(summary["id"]))
        value = values.get(set_id, {}).get(measure) if set_id is not None else None
        if value is not None and math.isfinite(value):
            grouped.setdefault(item_of(summary), []).append(float(value))
    return {item: sum(v) / len(v) for item, v in grouped.items()}


def rank_stability(db: Database, plan: SweepPlan) -> dict[str, Any]:
    """Per parameter set, the ranking of systems (of sessions when one system is chosen) by
    each measure of ``RANK_MEASURES`` (the whole session's mean side; a system's value is the
    mean over its sessions), against the baseline set's: read from the stored sets."""
    sessions = plan.sessions
    stored = db.identified_score_sets([int(s["id"]) for s in sessions], origin=ORIGIN)
    values = db.session_values(list(stored.values()), RANK_MEASURES)
    by_system = len({s["system"] for s in sessions}) >= 2

    def item_of(summary: dict[str, Any]) -> str:
        return str(summary["system"]) if by_system else f"session {summary['id']}"

    per_set: dict[str, dict[str, dict[str, float]]] = {}
    scored: dict[str, int] = {}
    for pset in plan.sweep.sets:
        set_of = {
            sid: set_id for (sid, digest), set_id in stored.items() if digest == pset.params_hash
        }
        scored[pset.name] = len(set_of)
        per_set[pset.name] = {
            measure: _means(sessions, set_of, values, measure, item_of) for measure in RANK_MEASURES
        }
    baseline = per_set[plan.sweep.baseline]
    sets_out = []
    for pset in plan.sweep.sets:
        measures = {}
        for measure, higher in RANK_MEASURES.items():
            mine = per_set[pset.name][measure]
            measures[measure] = {
                "ranking": ranking(mine, higher),
                "values": mine,
                **compare_rankings(baseline[measure], mine, higher),
            }
        sets_out.append(
            {
                "name": pset.name,
                "params_hash": pset.params_hash,
                "overrides": list(pset.overrides),
                "sessions_scored": scored[pset.name],
                "measures": measures,
            }
        )
    return {
        "rank_by": "system" if by_system else "session",
        "baseline": plan.sweep.baseline,
        "sessions": len(sessions),
        "sets": sets_out,
    }


def sweep_summary(db: Database, run: SweepRun, seconds: float) -> dict[str, Any]:
    """The ``--json`` document of a sweep: what ran, what failed, the rank stability."""
    plan = run.plan
    return {
        "sessions": len(plan.sessions),
        "sessions_without_frames": plan.without_frames,
        "parameter_sets": len(plan.sweep.sets),
        "tasks": plan.total,
        "already_stored": plan.stored,
        "ran": len(run.outcomes),
        "added": run.added,
        "found_stored": sum(1 for o in run.outcomes if not o.added and o.error is None),
        "failed": [
            {"session": o.session_id, "set": o.set_name, "error": o.error} for o in run.failed
        ],
        "seconds": round(seconds, 3),
        "stability": rank_stability(db, plan),
    }
