"""The link between serve's station process and its HTTP process, over real loopback ZeroMQ
sockets: the secret, events crossing with the station's own timestamps, commands answered
with a fresh snapshot, malformed input, and a station that goes away (503, never a hang)."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zmq
import zmq.asyncio
from link_testing import LinkedStation

from mocapbench.daemon.api import Daemon
from mocapbench.daemon.api.errors import ApiError, Conflict, NotFound, Unavailable
from mocapbench.daemon.emulated import free_port
from mocapbench.daemon.settings import Settings, SourceSettings, StorageSettings, TreadmillSettings
from mocapbench.daemon.storage import Database


@pytest.fixture
def linked(tmp_path: Path) -> Iterator[LinkedStation]:
    settings = Settings(
        data_dir=tmp_path / "data",
        storage=StorageSettings(url=f"sqlite:///{tmp_path / 'link.db'}"),
        source=SourceSettings(
            name="natnet", options={"server": "127.0.0.1", "command_port": free_port()}
        ),
        treadmill=TreadmillSettings(driver="sim"),
    )
    db = Database.from_url(settings.storage.url)
    db.upgrade()
    station = LinkedStation(Daemon(settings, db, token="t" * 32, source_retry_s=0.2))
    yield station
    station.stop()
    db.close()


def test_a_wrong_secret_is_refused(linked: LinkedStation) -> None:
    remote = linked.start(secret="not-the-secret")

    async def go() -> None:
        with pytest.raises(ApiError, match="wrong secret") as refused:
            await remote.start()
        assert refused.value.status == 403
        await remote.stop()

    asyncio.run(go())
    remote.db.close()


def test_commands_answer_with_the_stations_errors_and_a_fresh_snapshot(
    linked: LinkedStation,
) -> None:
    remote = linked.start()

    async def go() -> None:
        await remote.start()
        try:
            assert remote.active_id() is None
            assert remote.treadmill_status()["driver"] == "sim"
            created = await remote.create_session("S01", "op", None, "short")
            # read-your-writes: the reply carried the snapshot taken after the command
            assert remote.active_id() == created.id and created.state == "idle"
            with pytest.raises(Conflict, match="not started"):
                await remote.confirm_session(created.id)
            aborted = await remote.abort_session(created.id, "operator abort: test")
            assert aborted.state == "aborted" and remote.active_id() is None
            with pytest.raises(NotFound, match="no protocol"):
                await remote.create_session("S02", "op", None, "no-such-protocol")
            assert remote.stored_detail(created.id)["state"] == "aborted"
        finally:
            await remote.stop()

    asyncio.run(go())
    remote.db.close()


def test_events_cross_with_the_stations_timestamp(linked: LinkedStation) -> None:
    remote = linked.start()

    async def go() -> None:
        await remote.start()
        try:
            subscription = remote.bus.subscribe(["session"])
            sent: list[dict[str, object]] = []
            linked.daemon.bus.add_relay(sent.append)  # what the station published, as made
            revision = remote.bus.revision
            linked.loop.call_soon_threadsafe(
                linked.daemon.bus.publish, "session", {"id": 7, "event": "created"}, 7
            )
            message = await asyncio.wait_for(subscription.next(), 10)
            while not sent:  # the station thread appends after its own relay sent it
                await asyncio.sleep(0.01)
            assert message == sent[0]  # the station's "at", not the time it crossed
            assert message is not None and message["data"] == {"id": 7, "event": "created"}
            assert remote.bus.revision == revision + 1  # stored kinds refresh cached details
        finally:
            await remote.stop()

    asyncio.run(go())
    remote.db.close()


def test_malformed_commands_are_refused_and_the_link_goes_on(linked: LinkedStation) -> None:
    remote = linked.start()

    async def go() -> None:
        await remote.start()
        context = zmq.asyncio.Context()
        raw = context.socket(zmq.DEALER)
        raw.connect(linked.server.commands_endpoint)
        try:
            await raw.send_multipart([b"just one frame, ignored", b"x", b"y"])
            await raw.send_multipart([b"1", b"{not json"])
            _, body = await asyncio.wait_for(raw.recv_multipart(), 10)
            assert json.loads(body)["error"] == "malformed command"
            unknown = {"secret": linked.server.secret, "method": "format_disk", "args": {}}
            await raw.send_multipart([b"2", json.dumps(unknown).encode()])
            _, body = await asyncio.wait_for(raw.recv_multipart(), 10)
            reply = json.loads(body)
            assert reply["status"] == 400 and "unknown command" in reply["error"]
            created = await remote.create_session("S01", "op", None, None)
            assert created.state == "idle"
        finally:
            raw.close(linger=0)
            context.term()
            await remote.stop()

    asyncio.run(go())
    remote.db.close()


def test_a_station_that_goes_away_gets_503_not_a_hang(linked: LinkedStation) -> None:
    remote = linked.start(call_timeout_s=0.5, stale_s=0.5)

    async def go() -> None:
        await remote.start()
        try:
            remote.ensure_alive()  # snapshots arrive ten times a second
            await asyncio.to_thread(linked.stop)
            await asyncio.sleep(0.8)
            with pytest.raises(Unavailable, match="has not answered"):
                remote.ensure_alive()
            started = time.monotonic()
            with pytest.raises(Unavailable, match="did not answer create_session"):
                await remote.create_session("S01", "op", None, None)
            assert time.monotonic() - started < 5.0
        finally:
            await remote.stop()

    asyncio.run(go())
    remote.db.close()
