"""The soak (``make soak``; ``SOAK_MINUTES``, default 120): sessions back to back through
``mocapbench serve``, one serve per source (a serve holds one source), the sources at their
top rates, for as long as asked once each serve answers, while the resident size, open file
descriptors and threads of every serve process (station and HTTP) are sampled; then a plot and
the figures.

Also the codecs' mutation fuzz runs (``benchmarks/<codec>.py`` ``fuzz(cases)``), each in a
process of its own beside the sessions, with ``--fuzz-cases`` per codec (0: none).

    python tests/soak.py --minutes 120 --systems optitrack,art,vicon,captury --out DIR

Writes DIR/samples.csv, DIR/sessions.csv, DIR/summary.json and DIR/soak.png; exits 1 when a
session did not end ``done`` and scored, or lost frames the source sent.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))

from api_testing import (
    DaemonProcess,
    Operator,
    daemon_process,
    emulated_station,
    lab_profile,
    wait_for_stream,
)

CODECS = ("natnet", "vicon", "qualisys", "captury", "dtrack")
SESSION_TIMEOUT_S = 900.0


@dataclass
class Sample:
    minute: float
    system: str
    process: str  # station | http
    pid: int
    rss_mb: float
    fds: int
    threads: int


@dataclass
class SessionResult:
    system: str
    session: int
    state: str
    reason: str
    scored: bool
    frames: int
    #: gaps in the server's frame numbers (the emulated OptiTrack skips 0.2 % on purpose)
    dropped: int
    lost: int  # frames the source sent that this host discarded (buffers, queue, too late)
    ended_minute: float


def proc_figures(pid: int) -> tuple[float, int, int] | None:
    """(RSS in MB, open descriptors, threads) of a process, from Linux's /proc."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    return int(fields["VmRSS"].split()[0]) / 1024.0, fds, int(fields["Threads"])


def lost_frames(health: dict[str, Any]) -> int:
    """Frames that reached this host and were not recorded, as the source counted them (gaps
    in the server's numbering are ``dropped``, counted apart)."""
    keys = ("socket_overflows", "queue_overflows", "late")
    return sum(int(health.get(key) or 0) for key in keys)


class Soak:
    def __init__(self, minutes: float, out: Path, env: dict[str, str] | None = None) -> None:
        self.env = env or {}
        self.minutes = minutes
        self.started = time.monotonic()
        self.out = out
        self.samples: list[Sample] = []
        self.sessions: list[SessionResult] = []
        self.daemons: dict[str, DaemonProcess] = {}
        self.errors: list[str] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()

    def minute(self) -> float:
        return (time.monotonic() - self.started) / 60.0

    def sample_forever(self, period_s: float = 5.0) -> None:
        while not self._stop.wait(period_s):
            for system, daemon in list(self.daemons.items()):
                pids = [("station", daemon.proc.pid)] + [("http", p) for p in daemon.children()]
                for process, pid in pids:
                    figures = proc_figures(pid)
                    if figures is not None:
                        with self._lock:
                            self.samples.append(
                                Sample(self.minute(), system, process, pid, *figures)
                            )

    def run_sessions(self, system: str, time_scale: float) -> None:
        """Sessions until the deadline; ``system`` may carry serve's environment for this one
        station as ``optitrack+MALLOC_ARENA_MAX=2`` (a variant beside the plain one)."""
        try:
            self._run_sessions(system, time_scale)
        except Exception as exc:  # reported in the summary: a soak says what ended it
            self.errors.append(f"{system}: {exc!r}"[:2000])

    def _run_sessions(self, system: str, time_scale: float) -> None:
        key, *assignments = system.split("+")
        env = {**self.env, **dict(a.split("=", 1) for a in assignments)}
        with (
            tempfile.TemporaryDirectory(prefix=f"soak-{key}-") as tmp,
            self._serve(system, key, Path(tmp), time_scale, env) as daemon,
        ):
            operator = self._operator(system, daemon)
            # the minutes count from a serve that answers: start-up on a loaded machine is slow
            deadline = time.monotonic() + self.minutes * 60.0
            while time.monotonic() < deadline:
                try:
                    self.sessions.append(self._one_session(system, operator))
                except httpx.HTTPError as exc:  # the API too slow to answer: say so, go on
                    self.errors.append(f"{system} at {self.minute():.1f} min: {exc!r}")
                    time.sleep(5.0)
                    # a lease that lapsed meanwhile is never renewed: take control again
                    operator = self._operator(system, daemon)
                    continue
                print(
                    f"[{self.minute():6.1f} min] {system}: {asdict(self.sessions[-1])}", flush=True
                )

    @contextlib.contextmanager
    def _serve(
        self, system: str, key: str, tmp: Path, time_scale: float, env: dict[str, str]
    ) -> Iterator[DaemonProcess]:
        with emulated_station(key, time_scale=time_scale) as station:
            lab = lab_profile(tmp, station)
            text = lab.read_text().replace("time_scale = 4.0", f"time_scale = {time_scale}")
            lab.write_text(text)
            # a soak is not a test of start-up time: four serves start on a loaded machine
            with daemon_process(lab, tmp, env=env, start_timeout_s=600.0) as daemon:
                wait_for_stream(daemon, 120.0)
                self.daemons[system] = daemon
                try:
                    yield daemon
                finally:
                    self.daemons.pop(system, None)

    @staticmethod
    def _operator(system: str, daemon: DaemonProcess) -> Operator:
        operator = Operator(daemon, f"soak {system}")
        operator.http.timeout = httpx.Timeout(120.0)  # a loaded machine's niced HTTP process
        return operator

    def _one_session(self, system: str, operator: Operator) -> SessionResult:
        session = operator.create_and_start()
        ready = operator.wait_state(session, {"ready"}, 180)
        if ready["state"] == "ready":
            operator.post(f"/api/v1/sessions/{session}/confirm").raise_for_status()
        detail = operator.wait_state(session, {"done", "aborted"}, SESSION_TIMEOUT_S)
        deadline = time.monotonic() + 40.0  # "done" shows before the writer stored the scores
        while detail["state"] == "done" and not detail["score_sets"]:
            if time.monotonic() > deadline:
                break
            time.sleep(0.5)
            detail = operator.detail(session)
        mcf = next((r for r in detail["recordings"] if r["format"] == "mcf"), {})
        return SessionResult(
            system,
            session,
            detail["state"],
            detail["journal"][-1]["reason"] if detail["journal"] else "",
            bool(detail["score_sets"]),
            int(mcf.get("frames") or 0),
            int((mcf.get("health") or {}).get("dropped") or 0),
            lost_frames(mcf.get("health") or {}),
            self.minute(),
        )

    def stop(self) -> None:
        self._stop.set()


def run_fuzz(codecs: tuple[str, ...], cases: int, out: Path) -> list[subprocess.Popen[bytes]]:
    """Each codec's fuzz in a process of its own; its output in DIR/fuzz-<codec>.txt."""
    root = Path(__file__).resolve().parent.parent
    procs = []
    for codec in codecs:
        code = f"from benchmarks.{codec} import fuzz; r = fuzz({cases}); r and print(r)"
        log = (out / f"fuzz-{codec}.txt").open("wb")
        procs.append(
            subprocess.Popen([sys.executable, "-c", code], cwd=root, stdout=log, stderr=log)
        )
    return procs


def plot(samples: list[Sample], sessions: list[SessionResult], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    series: dict[tuple[str, str], list[Sample]] = {}
    for s in samples:
        series.setdefault((s.system, s.process), []).append(s)
    for (system, process), points in sorted(series.items()):
        label = f"{system} {process}"
        style = "-" if process == "station" else "--"
        for ax, field in zip(axes, ("rss_mb", "fds", "threads"), strict=True):
            ax.plot([p.minute for p in points], [getattr(p, field) for p in points], style,
                    label=label)  # fmt: skip
    for ax, name in zip(axes, ("resident size (MB)", "open descriptors", "threads"), strict=True):
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
        for result in sessions:
            ax.axvline(result.ended_minute, color="0.85", lw=0.6, zorder=0)
    axes[0].legend(fontsize=7, ncol=2)
    axes[-1].set_xlabel("minutes (grey lines: a session ended)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def summarise(soak: Soak, fuzz: dict[str, str]) -> dict[str, Any]:
    per_process: dict[str, dict[str, float]] = {}
    for key in sorted({(s.system, s.process) for s in soak.samples}):
        points = [s for s in soak.samples if (s.system, s.process) == key]
        first, last = points[0], points[-1]
        per_process[" ".join(key)] = {
            "rss_mb_first": round(first.rss_mb, 1),
            "rss_mb_max": round(max(p.rss_mb for p in points), 1),
            "rss_mb_last": round(last.rss_mb, 1),
            "fds_first": first.fds,
            "fds_max": max(p.fds for p in points),
            "fds_last": last.fds,
            "threads_first": first.threads,
            "threads_max": max(p.threads for p in points),
            "threads_last": last.threads,
        }
    return {
        "minutes": round(soak.minute(), 1),
        "sessions": len(soak.sessions),
        "done_and_scored": sum(r.state == "done" and r.scored for r in soak.sessions),
        "frames": sum(r.frames for r in soak.sessions),
        "frames_lost": sum(r.lost for r in soak.sessions),
        "not_done": [asdict(r) for r in soak.sessions if r.state != "done" or not r.scored],
        "processes": per_process,
        "fuzz": fuzz,
        "errors": soak.errors,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=float(os.environ.get("SOAK_MINUTES", 120)))
    parser.add_argument("--systems", default="optitrack,art,vicon,captury")
    parser.add_argument("--time-scale", type=float, default=1.0)
    parser.add_argument("--fuzz-cases", type=int, default=1_000_000)
    parser.add_argument("--out", type=Path, default=Path("soak-out"))
    parser.add_argument(
        "--env", action="append", default=[], help="KEY=VALUE for serve (e.g. MALLOC_ARENA_MAX=2)"
    )
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    soak = Soak(args.minutes, args.out, dict(item.split("=", 1) for item in args.env))
    fuzzers = run_fuzz(CODECS, args.fuzz_cases, args.out) if args.fuzz_cases else []
    sampler = threading.Thread(target=soak.sample_forever, daemon=True)
    sampler.start()
    systems = [s for s in args.systems.split(",") if s]
    workers = [
        threading.Thread(target=soak.run_sessions, args=(s, args.time_scale)) for s in systems
    ]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()
    soak.stop()
    fuzz = {}
    for codec, proc in zip(CODECS, fuzzers, strict=False):
        proc.wait()
        fuzz[codec] = (args.out / f"fuzz-{codec}.txt").read_text().strip()[-400:]
    summary = summarise(soak, fuzz)
    with (args.out / "samples.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(Sample.__dataclass_fields__))
        writer.writeheader()
        writer.writerows(asdict(s) for s in soak.samples)
    with (args.out / "sessions.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(SessionResult.__dataclass_fields__))
        writer.writeheader()
        writer.writerows(asdict(r) for r in soak.sessions)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    title = (
        f"soak: {summary['minutes']} min, {summary['sessions']} sessions "
        f"({', '.join(systems)}, time scale {args.time_scale:g}), {time.strftime('%Y-%m-%d')}"
    )
    plot(soak.samples, soak.sessions, args.out / "soak.png", title)
    print(json.dumps(summary, indent=2))
    ok = summary["done_and_scored"] == summary["sessions"] and summary["frames_lost"] == 0
    return 0 if ok and summary["sessions"] and not soak.errors else 1


if __name__ == "__main__":
    raise SystemExit(main())
