"""Sweep throughput: scorings per second with 1 and 2 worker processes, side by side, on the
local executor (a process pool) and on a Dask LocalCluster, and the cost of one scoring in a
sweep against one ``rescore SESSION``.

Input: ``--sessions=N`` recorded sessions (default 8) of the synthetic walker (the real
frames-file writer; one completed 4 km/h stage of ``--seconds=S``, default 30, at 60 Hz, the
four systems' profiles), swept with two parameter sets of default parameters (100 resamples)
but the low-pass (6 and 8 Hz): 2N scorings per run, each run into a fresh SQLite database.
The pools and the cluster are warmed first (their processes import the scorer once), so a run
measures what a long sweep does per scoring; rounds interleave the cases, best of them.
"""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mocapbench.adapters.capture.framefile import FrameFileWriter
from mocapbench.daemon.salvage import rescore_session
from mocapbench.daemon.session_scores import STAGE_END, STAGE_START
from mocapbench.daemon.storage import Database, MocapSystemInfo
from mocapbench.daemon.storage.selection import parse_selection
from mocapbench.daemon.sweep import execute, parse_sweep, plan_sweep
from mocapbench.motion.skeletons import skeleton_template
from mocapbench.motion.walker import stream_frames

SYSTEMS = {"ART": "art", "Vicon": "vicon", "OptiTrack": "optitrack", "Captury": "captury"}
SWEEP = parse_sweep("[sets.default]\n[sets.lp8]\nlowpass_hz = 8\n")
RATE = 60.0


def _option(argv: list[str], name: str, default: str) -> str:
    for arg in argv:
        if arg.startswith(f"--{name}="):
            return arg.split("=", 1)[1]
    return default


def write_recordings(folder: Path, count: int, seconds: float) -> list[tuple[str, Path]]:
    out = []
    for number in range(count):
        system = list(SYSTEMS)[number % len(SYSTEMS)]
        path = folder / f"{number + 1:06d}" / "frames.mcf"
        path.parent.mkdir(parents=True)
        frames = stream_frames(
            4.0, skeleton="optitrack", rate_hz=RATE, seed=number, profile=SYSTEMS[system]
        )
        with FrameFileWriter(path, skeleton_template("optitrack"), meta={"system": system}) as out_:
            out_.mark(STAGE_START, index=0, name="4kmh", speed_kmh=4.0, attempt=1)
            for frame in itertools.islice(frames, round(seconds * RATE)):
                out_.write(frame)
            out_.mark(STAGE_END, index=0, attempt=1, completed=True)
        out.append((system, path))
    return out


def fresh_database(folder: Path, recordings: list[tuple[str, Path]]) -> tuple[str, list[int]]:
    folder.mkdir(parents=True, exist_ok=True)
    url = f"sqlite:///{folder / f'bench-{time.monotonic_ns()}.db'}"
    with Database.from_url(url) as db:
        db.upgrade()
        station = db.ensure_station("bench")
        ids = []
        for system, path in recordings:
            sid = db.create_session(
                station_id=station,
                system_id=db.ensure_mocap_system(MocapSystemInfo(system, system)),
                subject_id=db.ensure_subject("S01"),
                operator="bench",
                protocol={"name": "bench"},
                config={},
                software_version="bench",
            )
            db.add_stage(sid, 0, "4kmh", 4.0, 10)
            db.add_recording(sid, path=str(path), format="mcf")
            db.set_session_state(sid, "done", ended=True)
            ids.append(sid)
    return url, ids


def sweep_seconds(url: str, executor: str, workers: int | None) -> tuple[float, int, float]:
    """Wall time of planning, running and storing the whole sweep; the tasks run; the
    workers' CPU seconds per task (mean)."""
    started = time.perf_counter()
    with Database.from_url(url) as db:
        plan = plan_sweep(db, url, parse_selection("id>=1"), SWEEP)
        run = execute(plan, executor, workers=workers)
    assert not run.failed, [o.error for o in run.failed]
    cpu = sum(o.cpu_seconds for o in run.outcomes) / max(1, len(run.outcomes))
    return time.perf_counter() - started, len(run.outcomes), cpu


def _load() -> str:
    one, five, _ = os.getloadavg()
    return f"{one:.1f} (5 min {five:.1f})"


def main(argv: list[str]) -> None:
    count = int(_option(argv, "sessions", "8"))
    seconds = float(_option(argv, "seconds", "30"))
    rounds = int(_option(argv, "rounds", "2"))
    with_dask = "--no-dask" not in argv
    print(f"load average at start: {_load()} on {os.cpu_count()} CPUs")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        recordings = write_recordings(root / "recordings", count, seconds)
        tasks = count * len(SWEEP.sets)

        # one rescore SESSION: in-process (warm), and as the command (interpreter and imports)
        url, ids = fresh_database(root / "db", recordings)
        with Database.from_url(url) as db:
            rescore_session(db, ids[0], SWEEP.sets[0].params)  # warm-up
            started, cpu_started = time.perf_counter(), time.process_time()
            for sid in ids:
                rescore_session(db, sid, SWEEP.sets[0].params)
            in_process = (time.perf_counter() - started) / len(ids)
            in_process_cpu = (time.process_time() - cpu_started) / len(ids)
        command = min(
            _timed(
                lambda: subprocess.run(
                    [
                        sys.executable,
                        "-m",
                        "mocapbench.daemon.cli",
                        "rescore",
                        str(ids[1]),
                        "--url",
                        url,
                    ],
                    check=True,
                    capture_output=True,
                )
            )
            for _ in range(3)
        )

        cases: dict[str, Callable[[str], tuple[float, int, float]]] = {
            "local, 1 process": lambda u: sweep_seconds(u, "local", 1),
            "local, 2 processes": lambda u: sweep_seconds(u, "local", 2),
        }
        clusters: list[Any] = []
        if with_dask:
            from distributed import LocalCluster

            for n in (1, 2):
                cluster = LocalCluster(
                    n_workers=n, processes=True, threads_per_worker=1, dashboard_address=":0"
                )
                clusters.append(cluster)
                address = "dask://" + str(cluster.scheduler_address).removeprefix("tcp://")
                cases[f"Dask LocalCluster, {n} worker{'s' if n > 1 else ''}"] = (
                    lambda u, a=address: sweep_seconds(u, a, None)
                )
        try:
            # warm-up: the fork server and the cluster workers import the scorer once
            warm = write_recordings(root / "warm", 1, seconds)
            for run_case in cases.values():
                warm_url, _ = fresh_database(root / "db", warm)
                run_case(warm_url)
            best: dict[str, float] = {}
            cpu: dict[str, float] = {}
            for _ in range(rounds):
                for name, run_case in cases.items():
                    case_url, _ = fresh_database(root / "db", recordings)
                    wall, ran, task_cpu = run_case(case_url)
                    assert ran == tasks
                    best[name] = min(best.get(name, float("inf")), wall)
                    cpu[name] = min(cpu.get(name, float("inf")), task_cpu)
        finally:
            for cluster in clusters:
                cluster.close()

    print(
        f"\n{count} sessions x {len(SWEEP.sets)} parameter sets = {tasks} scorings per run "
        f"({seconds:g} s of walking each), best of {rounds}\n"
    )
    print(
        "| executor | wall s | scorings/s | vs 1 process | wall s per scoring | CPU s per scoring |"
    )
    print("|---|---|---|---|---|---|")
    base = tasks / best["local, 1 process"]
    for name, wall in best.items():
        rate = tasks / wall
        print(
            f"| {name} | {wall:.2f} | {rate:.2f} | {rate / base:.2f}x | {wall / tasks:.3f} "
            f"| {cpu[name]:.3f} |"
        )
    print()
    print("| single-session rescore | wall s per scoring | CPU s per scoring |")
    print("|---|---|---|")
    print(f"| `rescore_session` in-process (warm) | {in_process:.3f} | {in_process_cpu:.3f} |")
    print(f"| `mocapbench rescore SESSION` (the whole process, best of 3) | {command:.3f} | - |")
    print(f"\nload average at end: {_load()}")


def _timed(work: Callable[[], Any]) -> float:
    started = time.perf_counter()
    work()
    return time.perf_counter() - started


if __name__ == "__main__":
    main(sys.argv[1:])
