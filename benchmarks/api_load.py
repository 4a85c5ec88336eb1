"""API latency under load, and the session's timing under that load.

A real daemon (``mocapbench serve``) and an emulated station (``mocapbench emulate station``,
OptiTrack/NatNet + Modbus TCP, short protocol, time scale 4), each a process of its own:

1. a session with no API load: its live step events are the timing baseline;
2. 50 concurrent readers of ``GET /api/v1/sessions/{id}`` with no session running;
3. the same 50 readers while a second session runs: latency p50/p99 side by side with (2),
   and the second session's step events against the baseline.

Step timing: every ``step`` event carries the toe-off's session time (``stop_s``) and the
daemon's wall-clock publish time (``at``), stamped in the daemon, so the listener's own delay
does not count. ``at - stop_s / k`` is the step's detection delay plus a constant offset; the
offset is removed with the session's smallest value, leaving the extra delay of each step.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import sys
import time
from collections.abc import AsyncIterator
from datetime import datetime
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

CLI = (sys.executable, "-c", "from mocapbench.daemon.cli import main; main()")
TIME_SCALE = 4.0


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def _lab(tmp: Path, source: Any, treadmill: Any, system: dict[str, Any]) -> Path:
    def toml(value: Any) -> str:
        if isinstance(value, dict):
            return "{ " + ", ".join(f"{k} = {toml(v)}" for k, v in value.items()) + " }"
        return json.dumps(value)

    lines = [
        f"data_dir = {toml(str(tmp / 'data'))}",
        'log_level = "WARNING"',
        "[storage]",
        f"url = {toml(f'sqlite:///{tmp}/bench.db')}",
        "[system]",
        *(f"{k} = {toml(v)}" for k, v in system.items() if v is not None),
        "[source]",
        f"name = {toml(source.name)}",
        f"options = {toml(source.options)}",
        "[treadmill]",
        f"driver = {toml(treadmill.driver)}",
        f"profile = {toml(treadmill.profile)}",
        f"connection = {toml(treadmill.connection)}",
        "[bus]",
        'serve_publish = ""',  # the frame bus is measured on its own (zmq_latency)
        "[session]",
        'protocol = "short"',
        f"time_scale = {TIME_SCALE}",
        "rate_tolerance = 0.25",
    ]
    path = tmp / "lab.toml"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


@contextlib.asynccontextmanager
async def _daemon(
    lab: Path, tmp: Path, *serve_args: str
) -> AsyncIterator[tuple[str, dict[str, str]]]:
    import httpx

    from mocapbench.daemon.emulated import free_port

    port = free_port()
    proc = await asyncio.create_subprocess_exec(
        *CLI, "--config", str(lab), "serve", "--port", str(port), *serve_args,
        stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.DEVNULL,
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        async with httpx.AsyncClient(base_url=url) as http:
            deadline = time.monotonic() + 60
            while True:
                with contextlib.suppress(httpx.HTTPError):
                    if (await http.get("/api/v1/health")).status_code == 200:
                        break
                if time.monotonic() > deadline or proc.returncode is not None:
                    raise RuntimeError("the daemon did not start")
                await asyncio.sleep(0.2)
            while not ((await http.get("/api/v1/sources")).json()[0]["health"] or {}).get("frames"):
                await asyncio.sleep(0.2)
        token = (tmp / "data" / "api-token").read_text().strip()
        yield url, {"Authorization": f"Bearer {token}"}
    finally:
        proc.terminate()
        await proc.wait()


async def _session(
    url: str, auth: dict[str, str], created: asyncio.Future[int] | None = None
) -> tuple[int, list[float], str]:
    """One whole session driven over the API; (id, extra step delays in ms wall, end state)."""
    import httpx
    import websockets

    async with httpx.AsyncClient(base_url=url, timeout=60) as http:
        lease = (await http.post("/api/v1/control", json={"client": "bench"}, headers=auth)).json()
        headers = {**auth, "X-Control-Lease": lease["lease"]}
        ws_url = url.replace("http", "ws", 1) + "/api/v1/events?kinds=step,transition,session"
        offsets: list[float] = []
        async with websockets.connect(ws_url, max_queue=None) as ws:
            response = await http.post(
                "/api/v1/sessions", json={"subject": "B01", "operator": "bench"}, headers=headers
            )
            session = int(response.json()["id"])
            if created is not None:
                created.set_result(session)
            await http.post(f"/api/v1/sessions/{session}/start", headers=headers)
            state = "checking"
            while True:
                message = json.loads(await asyncio.wait_for(ws.recv(), 120))
                await http.post("/api/v1/control/renew", headers=headers)
                data = message["data"]
                if message["kind"] == "transition" and data["target"] == "ready":
                    await http.post(f"/api/v1/sessions/{session}/confirm", headers=headers)
                elif message["kind"] == "step":
                    at = datetime.fromisoformat(message["at"]).timestamp()
                    offsets.append(at - data["stop_s"] / TIME_SCALE)
                elif message["kind"] == "session" and data.get("event") == "finished":
                    state = data["state"]
                    if state != "done":
                        state += f" ({data.get('reason')})"
                    break
        await http.delete("/api/v1/control", headers=headers)
    low = min(offsets) if offsets else 0.0
    return session, [1000.0 * (o - low) for o in offsets], state


async def _readers(
    url: str, path: str, clients: int, period_s: float, stop: asyncio.Event, min_s: float = 0.0
) -> tuple[list[float], float, list[str]]:
    """``clients`` concurrent readers of ``path``, each one request per ``period_s`` (0: back to
    back), until ``stop``; (latencies in ms of the answered requests, seconds, failures)."""
    import httpx

    latencies: list[float] = []
    failures: list[str] = []
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    started = time.perf_counter()

    async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits) as http:

        async def reader() -> None:
            while not stop.is_set() or time.perf_counter() - started < min_s:
                t0 = time.perf_counter()
                try:
                    response = await http.get(path)
                    response.raise_for_status()
                except httpx.HTTPError as exc:  # counted, not fatal: what a client would see
                    failures.append(type(exc).__name__)
                else:
                    latencies.append(1000.0 * (time.perf_counter() - t0))
                await asyncio.sleep(max(0.0, period_s - (time.perf_counter() - t0)))

        await asyncio.gather(*(reader() for _ in range(clients)))
    return latencies, time.perf_counter() - started, failures


#: how ``serve`` runs: its default (the API in a process of its own) and the one-process peer
MODES = {"two processes (default)": (), "one process (--single-process)": ("--single-process",)}


async def run(clients: int, period_s: float, idle_s: float, busy: int) -> dict[str, dict[str, Any]]:
    async with _busy(busy):
        return {
            mode: await run_mode(clients, period_s, idle_s, serve_args)
            for mode, serve_args in MODES.items()
        }


@contextlib.asynccontextmanager
async def _busy(count: int) -> AsyncIterator[None]:
    """``count`` CPU-bound processes for the whole run: a station PC that also runs other
    work (the vendor's software, say), as the shared machine of these measurements often is."""
    hogs = [
        await asyncio.create_subprocess_exec(sys.executable, "-c", "while True: pass")
        for _ in range(count)
    ]
    try:
        yield
    finally:
        for hog in hogs:
            hog.kill()
            await hog.wait()


async def run_mode(
    clients: int, period_s: float, idle_s: float, serve_args: tuple[str, ...]
) -> dict[str, Any]:
    from mocapbench.daemon.emulated import PAPER_SYSTEMS
    from mocapbench.daemon.live_demo import station_process

    out: dict[str, Any] = {}
    with TemporaryDirectory() as folder:
        tmp = Path(folder)
        async with station_process("optitrack", belt_kind="modbus-tcp", time_scale=TIME_SCALE) as (
            source,
            treadmill,
            _,
        ):
            system = PAPER_SYSTEMS["optitrack"].system.model_dump(mode="json")
            lab = _lab(tmp, source, treadmill, system)
            async with _daemon(lab, tmp, *serve_args) as (url, auth):
                first, baseline, state = await _session(url, auth)
                out["baseline"] = (baseline, state)
                stop = asyncio.Event()
                task = asyncio.create_task(
                    _readers(url, f"/api/v1/sessions/{first}", clients, period_s, stop, idle_s)
                )
                stop.set()
                out["idle"] = await task
                stop = asyncio.Event()
                created: asyncio.Future[int] = asyncio.get_running_loop().create_future()
                session = asyncio.create_task(_session(url, auth, created))
                second = await created
                task = asyncio.create_task(
                    _readers(url, f"/api/v1/sessions/{second}", clients, period_s, stop)
                )
                _, loaded, state = await session
                stop.set()
                out["loaded"] = (loaded, state)
                out["busy"] = await task
    return out


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(prog="benchmarks.api_load")
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--idle-s", type=float, default=15.0)
    parser.add_argument(
        "--period-s", type=float, default=0.5, help="each reader's poll period (0: no pause)"
    )
    parser.add_argument(
        "--busy", type=int, default=0, help="CPU-bound processes running beside (other work)"
    )
    args = parser.parse_args(argv)
    results = asyncio.run(run(args.clients, args.period_s, args.idle_s, args.busy))
    print(
        f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}, "
        f"{args.busy} CPU-bound processes beside\n"
    )
    every = f"every {args.period_s:g} s" if args.period_s > 0 else "back to back"
    print(f"| GET /api/v1/sessions/{{id}}, {args.clients} readers {every} | answered | failed "
          "| req/s | p50 (ms) | p99 (ms) |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for mode, result in results.items():
        for label, key in (("no session running", "idle"), ("a session running", "busy")):
            latencies, seconds, failures = result[key]
            print(
                f"| {mode}, {label} | {len(latencies)} | {len(failures)} "
                f"| {len(latencies) / seconds:.0f} "
                f"| {_pct(latencies, 0.5):.1f} | {_pct(latencies, 0.99):.1f} |"
            )
    print("\n| session | end state | steps | extra step delay p50 / p95 / max (ms wall) |")
    print("|---|---|---|---|")
    worst: dict[str, tuple[float, float]] = {}
    for mode, result in results.items():
        for label, key in (("no API load", "baseline"), (f"{args.clients} readers", "loaded")):
            delays, state = result[key]
            print(
                f"| {mode}, {label} | {state} | {len(delays)} | {_pct(delays, 0.5):.1f} / "
                f"{_pct(delays, 0.95):.1f} / {max(delays) if delays else float('nan'):.1f} |"
            )
        worst[mode] = (_pct(result["loaded"][0], 0.5), _pct(result["loaded"][0], 0.95))
    two, one = worst.values()
    print(
        "\nthe session under API load, extra step delay, one process / two processes: "
        f"p50 {one[0] / two[0]:.1f}, p95 {one[1] / two[1]:.1f}"
    )


if __name__ == "__main__":
    main(sys.argv[1:])
