"""Scoring speed: the issue's target case, the share of time warping, and how cost grows.

Target case: 200 steps (100 at 4 km/h, 100 at 6 km/h) of the 22-joint skeleton at 120 Hz, from
a BVH file to the JSON document, (a) as one ``mocapbench score --json`` process (wall time,
including interpreter start-up and imports) and (b) in-process by stage. Then scaling with
steps, frame rate and joints, and the DTW library against dtw-python on the same pairs.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import best_of
from mocapbench.daemon.results import score_document
from mocapbench.motion.bvh import read_bvh, write_bvh
from mocapbench.motion.walker import BeltSchedule, Stage, synthesize
from mocapbench.scoring import pipeline
from mocapbench.scoring.pipeline import score_system


def walk_file(folder: Path, steps: int, rate_hz: float, skeleton: str) -> Path:
    schedule = BeltSchedule((Stage(4.0, steps // 2), Stage(6.0, steps - steps // 2)))
    take = synthesize(schedule, skeleton=skeleton, rate_hz=rate_hz, seed=1, profile="optitrack")
    path = folder / f"walk-{skeleton}-{steps}-{rate_hz:g}.bvh"
    write_bvh(take, path)
    return path


class StageTimer:
    """Wall time spent inside chosen pipeline functions (patched in place for one run)."""

    def __init__(self, targets: dict[str, tuple[Any, str]]) -> None:
        self.totals = dict.fromkeys(targets, 0.0)
        self._targets = targets
        self._originals: dict[str, Any] = {}

    def __enter__(self) -> StageTimer:
        for name, (owner, attribute) in self._targets.items():
            original = getattr(owner, attribute)
            self._originals[name] = original

            def timed(*args: Any, _name: str = name, _f: Any = original, **kw: Any) -> Any:
                started = time.perf_counter()
                try:
                    return _f(*args, **kw)
                finally:
                    self.totals[_name] += time.perf_counter() - started

            setattr(owner, attribute, timed)
        return self

    def __exit__(self, *exc: object) -> None:
        for name, (owner, attribute) in self._targets.items():
            setattr(owner, attribute, self._originals[name])


def in_process(path: Path) -> dict[str, float]:
    targets = {
        "steps (gait events)": (pipeline, "cut_steps"),
        "alignment": (pipeline, "extract_steps"),
        "sign alignment": (pipeline, "align_quaternion_signs"),
        "time warping": (pipeline, "register_steps"),
    }
    started = time.perf_counter()
    take = read_bvh(path)
    read = time.perf_counter() - started
    with StageTimer(targets) as timer:
        started = time.perf_counter()
        score = score_system("bench", [(str(path), take)])
        json.dumps(score_document({"bench": score}))
        total = time.perf_counter() - started
    out = {"read BVH": read, **timer.totals}
    out["measures + JSON"] = total - sum(timer.totals.values())
    out["total"] = read + total
    return out


def interval_cost(path: Path, repeats: int = 5) -> None:
    """Scoring with and without the intervals over steps, side by side (CPU seconds of this
    process, reading included, the best of ``repeats``: the least disturbed on a shared
    machine). BLAS threads should be pinned to 1 (OPENBLAS_NUM_THREADS) so CPU is wall."""
    from mocapbench.scoring.params import ScoringParameters

    default = ScoringParameters()
    cases = {
        "no intervals (bootstrap_resamples=0)": ScoringParameters(bootstrap_resamples=0),
        f"intervals ({default.bootstrap_resamples} resamples, default)": default,
        "intervals (200 resamples)": ScoringParameters(bootstrap_resamples=200),
    }
    best = dict.fromkeys(cases, float("inf"))
    for _ in range(repeats):
        for name, params in cases.items():  # interleaved: load changes hit every case alike
            started = time.process_time()
            score_system("bench", [(str(path), read_bvh(path))], params)
            best[name] = min(best[name], time.process_time() - started)
    base = best["no intervals (bootstrap_resamples=0)"]
    print("\n| scoring (read + score, CPU s, best of 5) | seconds | ratio |\n|---|---|---|")
    for name, seconds in best.items():
        print(f"| {name} | {seconds:.2f} | {seconds / base:.2f} |")


def cli_wall(path: Path) -> float:
    command = [
        sys.executable,
        "-c",
        "from mocapbench.daemon.cli import main; main()",
        "score",
        str(path),
        "--json",
    ]
    return best_of(3, lambda: subprocess.run(command, capture_output=True, check=True))


def dtw_peer() -> None:
    from mocapbench.scoring.warp import dtw_path

    try:
        import dtw as dtw_python
    except ImportError:
        print("dtw-python not installed: peer comparison skipped")
        return
    rng = np.random.default_rng(0)
    pairs = [(rng.normal(size=(66, 66)), rng.normal(size=(60, 66))) for _ in range(200)]
    ours = best_of(3, lambda: [dtw_path(a, b, 10.0, 0.0) for a, b in pairs])
    theirs = best_of(1, lambda: [dtw_python.dtw(a, b, dist_method="sqeuclidean") for a, b in pairs])
    print(
        f"\nDTW, 200 pairs of 66x66-dim steps: dtaidistance (C) {ours * 1e3:.0f} ms, "
        f"dtw-python {theirs * 1e3:.0f} ms: **{theirs / ours:.1f}x**"
    )


def main(argv: list[str]) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        target = walk_file(folder, 200, 120.0, "bandai")
        take = read_bvh(target)
        print(
            f"target: {target.name}: {take.n_frames} frames, {take.skeleton.n_joints} joints, "
            f"{target.stat().st_size / 1e6:.1f} MB"
        )
        interval_cost(target)
        if "--intervals-only" in argv:
            return
        wall = cli_wall(target)
        print(f"`mocapbench score FILE --json`, whole process: **{wall:.2f} s** wall (best of 3)")
        stages = min((in_process(target) for _ in range(3)), key=lambda s: s["total"])
        print("\n| stage (in-process) | seconds | share |\n|---|---|---|")
        for name, seconds in stages.items():
            print(f"| {name} | {seconds:.3f} | {100 * seconds / stages['total']:.0f} % |")
        print("\n| case | frames | joints | in-process total (s) | time warping (s) |")
        print("|---|---|---|---|---|")
        for steps, rate, skeleton in [
            (50, 120.0, "bandai"),
            (100, 120.0, "bandai"),
            (200, 120.0, "bandai"),
            (400, 120.0, "bandai"),
            (200, 60.0, "bandai"),
            (200, 240.0, "bandai"),
            (200, 120.0, "optitrack"),
            (200, 120.0, "captury"),
        ]:
            path = (
                target
                if (steps, rate, skeleton) == (200, 120.0, "bandai")
                else walk_file(folder, steps, rate, skeleton)
            )
            t = in_process(path)
            case = read_bvh(path)
            print(
                f"| {steps} steps, {rate:g} Hz, {skeleton} | {case.n_frames} | "
                f"{case.skeleton.n_joints} | {t['total']:.2f} | {t['time warping']:.2f} |"
            )
    dtw_peer()
