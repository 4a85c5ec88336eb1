"""The ZeroMQ frame bus on loopback TCP: FramePublisher -> ZmqSource, real sockets throughout."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest
import zmq
import zmq.asyncio
from natnet_testing import toy_frames, toy_skeleton

from mocapbench.adapters.mocap.source import HealthSnapshot, SourceError, open_source
from mocapbench.adapters.mocap.zmq import (
    BusError,
    FramePublisher,
    ZmqSource,
    parse_zmq_url,
    skeleton_id,
)
from mocapbench.daemon.hardware import open_mocap_source
from mocapbench.daemon.settings import load_settings
from mocapbench.motion import Frame, Skeleton

T = TypeVar("T")


def run(coro: Awaitable[T], timeout: float = 60) -> T:
    async def bounded() -> T:
        return await asyncio.wait_for(coro, timeout)

    return asyncio.run(bounded())


def chain_skeleton(n_joints: int) -> Skeleton:
    rows = [("j0", None, [0.0, 0.0, 1.0])]
    rows += [(f"j{k}", f"j{k - 1}", [0.0, 0.01 * k, 0.05]) for k in range(1, n_joints)]
    return Skeleton.from_edges(rows)


def url_of(publisher: FramePublisher, source: str | None = "toy") -> str:
    address = publisher.endpoint.removeprefix("tcp://")
    return f"zmq://{address}/{source}" if source else f"zmq://{address}"


async def connect_while(
    source: ZmqSource, keep_publishing: Callable[[], Awaitable[None]], period_s: float = 0.01
) -> None:
    """Enter ``source`` while the publisher keeps working, as a live publisher does."""
    entering = asyncio.ensure_future(source.__aenter__())
    while not entering.done():
        await keep_publishing()
        await asyncio.sleep(period_s)
    await entering


async def next_frames(source: ZmqSource, n: int) -> list[Frame]:
    out: list[Frame] = []
    async for frame in source.frames():
        out.append(frame)
        if len(out) == n:
            break
    return out


def test_frames_survive_the_round_trip_exactly_with_sequence_numbers_from_zero():
    skeleton = toy_skeleton()
    sent = [f for f, _ in zip(toy_frames(), range(200), strict=False)]

    async def scenario() -> tuple[list[Frame], ZmqSource, HealthSnapshot]:
        publisher = FramePublisher("tcp://127.0.0.1:*", hwm=5000)
        await publisher.publish_skeleton("toy", skeleton, rate_hz=120.0, info={"lab": "A"})
        source = open_source(url_of(publisher))
        assert isinstance(source, ZmqSource)
        await connect_while(source, lambda: publisher.publish_status("toy", {"state": "idle"}))
        try:
            for frame in sent:
                await publisher.publish_frame("toy", frame)
            received = await next_frames(source, len(sent))
            return received, source, source.health.snapshot()
        finally:
            await source.__aexit__(None, None, None)
            publisher.close()

    received, source, health = run(scenario())
    assert source.skeleton is not None
    assert source.skeleton.names == skeleton.names
    assert source.skeleton.parents == skeleton.parents
    assert np.array_equal(source.skeleton.offsets, skeleton.offsets)
    assert source.rate_hz == 120.0 and source.skeleton_info == {"lab": "A"}
    assert source.remote_status == {"state": "idle"}
    assert len(received) == 200
    for mine, theirs in zip(sent, received, strict=True):
        assert theirs.frame_number == mine.frame_number
        assert theirs.source_time == mine.source_time
        assert np.array_equal(theirs.position, mine.position)  # bit-identical float64
        assert np.array_equal(theirs.orientation, mine.orientation)
        assert np.array_equal(theirs.valid, mine.valid) and theirs.valid.dtype == bool
        assert theirs.host_time_ns > 0  # this host's receive time, not the sender's
    assert source.last_sequence == 199
    assert health.frames == 200 and health.dropped == 0 and health.malformed == 0
    assert health.latency_s is not None and health.latency_s >= 0


def test_a_late_subscriber_learns_the_skeleton_when_it_joins_not_only_periodically():
    skeleton = toy_skeleton()
    frames = toy_frames()

    async def scenario() -> tuple[float, ZmqSource, list[Frame]]:
        # periodic re-publication off: only the join (XPUB subscription) can deliver it
        publisher = FramePublisher("tcp://127.0.0.1:*", skeleton_every_s=3600.0)
        await publisher.publish_skeleton("toy", skeleton)
        for _ in range(100):  # a stream nobody listened to
            await publisher.publish_frame("toy", next(frames))
        source = ZmqSource(publisher.endpoint, "toy", connect_timeout_s=20.0)
        started = time.monotonic()
        try:
            await connect_while(source, lambda: publisher.publish_frame("toy", next(frames)))
            waited = time.monotonic() - started
            got: list[Frame] = []
            for _ in range(2):
                for _ in range(20):
                    await publisher.publish_frame("toy", next(frames))
                got += await next_frames(source, 20)
            return waited, source, got
        finally:
            await source.__aexit__(None, None, None)
            publisher.close()

    waited, source, got = run(scenario())
    assert source.skeleton is not None and source.skeleton.names == skeleton.names
    assert waited < 15.0  # generous bound; the point is it arrived at all without a period
    assert len(got) == 40
    numbers = [f.frame_number for f in got]
    assert numbers == list(range(numbers[0], numbers[0] + 40))
    assert numbers[0] >= 100  # joined late: the first 100 frames went to nobody
    assert source.health.snapshot().dropped == 0  # counting starts at the first frame heard


def test_a_changed_skeleton_is_republished_and_followed_without_drops():
    first, second = toy_skeleton(), chain_skeleton(6)
    frames = toy_frames()

    async def scenario() -> tuple[ZmqSource, list[Frame]]:
        publisher = FramePublisher("tcp://127.0.0.1:*")
        await publisher.publish_skeleton("toy", first)
        source = ZmqSource(publisher.endpoint, "toy")
        try:
            await connect_while(source, lambda: publisher.publish_frame("toy", next(frames)))
            for _ in range(5):
                await publisher.publish_frame("toy", next(frames))
            got = await next_frames(source, 5)
            await publisher.publish_skeleton("toy", second)
            for _ in range(5):
                await publisher.publish_frame("toy", next(frames))
            got += await next_frames(source, 5)
            return source, got
        finally:
            await source.__aexit__(None, None, None)
            publisher.close()

    source, got = run(scenario())
    assert source.skeleton is not None and source.skeleton.names == second.names
    assert source.skeleton_id == skeleton_id(second) != skeleton_id(first)
    assert source.skeleton_changes == 1 and source.awaiting_skeleton == 0
    assert len(got) == 10 and source.health.snapshot().dropped == 0


def test_sequence_gaps_are_dropped_frames_and_source_frame_gaps_are_not():
    skeleton = toy_skeleton()
    frames = toy_frames()

    async def scenario() -> tuple[ZmqSource, list[Frame]]:
        publisher = FramePublisher("tcp://127.0.0.1:*")
        await publisher.publish_skeleton("toy", skeleton)
        source = ZmqSource(publisher.endpoint, "toy")
        try:
            await connect_while(source, lambda: publisher.publish_status("toy", {}))
            for _ in range(10):
                await publisher.publish_frame("toy", next(frames))
            publisher.skip_sequence_numbers("toy", 7)  # lost on the bus
            for _ in range(10):
                await publisher.publish_frame("toy", next(frames))
            skipped = next(iter(toy_frames(first=1000)))  # the mocap system skipped frames
            await publisher.publish_frame("toy", skipped)
            return source, await next_frames(source, 21)
        finally:
            await source.__aexit__(None, None, None)
            publisher.close()

    source, got = run(scenario())
    health = source.health.snapshot()
    assert health.dropped == 7 and health.frames == 21
    assert source.last_sequence == 27
    # the Frames keep the source's own numbers: continuous over the bus gap, 1000 at the end
    assert [f.frame_number for f in got[:20]] == list(range(20))
    assert got[20].frame_number == 1000


def test_a_stalled_subscriber_overflowing_its_high_water_mark_counts_every_lost_frame():
    skeleton = chain_skeleton(60)  # 3.4 kB per frame: the blast outgrows the kernel buffers
    rng = np.random.default_rng(1)
    position, orientation = rng.normal(size=(60, 3)), rng.normal(size=(60, 4))
    valid = np.ones(60, bool)
    blast = 20_000

    def frame(k: int) -> Frame:
        return Frame(k, k / 250.0, time.monotonic_ns(), position, orientation, valid)

    async def scenario() -> tuple[ZmqSource, int, int]:
        publisher = FramePublisher("tcp://127.0.0.1:*", hwm=4)
        await publisher.publish_skeleton("big", skeleton)
        source = ZmqSource(publisher.endpoint, "big", hwm=4, silence_s=30.0)
        try:
            await connect_while(source, lambda: publisher.publish_status("big", {}))
            for k in range(blast):  # the subscriber does not read meanwhile
                await publisher.publish_frame("big", frame(k))
            received, first = 0, None
            k = blast
            while source.last_sequence is None or source.last_sequence < blast:
                await publisher.publish_frame("big", frame(k))  # slowly now: these arrive
                k += 1
                async for _ in source.frames():
                    received += 1
                    first = source.last_sequence if first is None else first
                    break
            return source, received, first if first is not None else -1
        finally:
            await source.__aexit__(None, None, None)
            publisher.close()

    source, received, first = run(scenario(), timeout=120)
    health = source.health.snapshot()
    assert source.last_sequence is not None
    assert health.dropped > 0  # the HWM overflowed: real loss on the bus
    # every sequence number from the first heard to the last is either a frame or a drop
    assert health.frames + health.dropped == source.last_sequence - first + 1
    assert health.frames == received


def test_silence_raises_source_error_after_the_configured_wall_time_despite_status_messages():
    skeleton = toy_skeleton()
    frames = toy_frames()

    async def scenario() -> tuple[float, str]:
        publisher = FramePublisher("tcp://127.0.0.1:*")
        await publisher.publish_skeleton("toy", skeleton)
        source = ZmqSource(publisher.endpoint, "toy", silence_s=0.5)
        stop = asyncio.Event()

        async def status_only() -> None:  # the adapter lives, its mocap source went quiet
            while not stop.is_set():
                await publisher.publish_status("toy", {"state": "streaming"})
                await asyncio.sleep(0.05)

        try:
            await connect_while(source, lambda: publisher.publish_frame("toy", next(frames)))
            keeper = asyncio.create_task(status_only())
            started = time.monotonic()
            with pytest.raises(SourceError) as raised:
                async for _ in source.frames():
                    pass
            stop.set()
            await keeper
            return time.monotonic() - started, str(raised.value)
        finally:
            await source.__aexit__(None, None, None)
            publisher.close()

    elapsed, message = run(scenario())
    assert "went silent" in message and "0.5 s" in message
    assert 0.45 <= elapsed < 10.0


def test_the_first_frame_may_come_later_than_the_silence_limit_but_within_the_connect_timeout():
    """A publisher that is up before its vendor server streams (both starting on a busy PC):
    the silence limit counts only once frames flow; with no frame at all, the error says so."""
    skeleton = toy_skeleton()
    frames = toy_frames()

    async def scenario() -> tuple[int, str]:
        publisher = FramePublisher("tcp://127.0.0.1:*")
        source = ZmqSource(publisher.endpoint, "toy", silence_s=0.3, connect_timeout_s=3.0)
        quiet = ZmqSource(publisher.endpoint, "toy", silence_s=0.3, connect_timeout_s=0.8)
        try:
            await connect_while(source, lambda: publisher.publish_skeleton("toy", skeleton))
            await connect_while(quiet, lambda: publisher.publish_skeleton("toy", skeleton))
            with pytest.raises(SourceError) as raised:
                async for _ in quiet.frames():
                    pass
            await asyncio.sleep(0.2)  # 1.0 s without a frame since connecting: > silence_s
            for _ in range(5):
                await publisher.publish_frame("toy", next(frames))
            received = await asyncio.wait_for(next_frames(source, 5), 5)
            return len(received), str(raised.value)
        finally:
            await source.__aexit__(None, None, None)
            await quiet.__aexit__(None, None, None)
            publisher.close()

    received, message = run(scenario())
    assert received == 5
    assert "no frame within 0.8 s" in message and "went silent" not in message


def test_a_source_ended_event_from_the_publisher_ends_the_stream():
    skeleton = toy_skeleton()
    frames = toy_frames()

    async def scenario() -> list[Frame]:
        publisher = FramePublisher("tcp://127.0.0.1:*")
        await publisher.publish_skeleton("toy", skeleton)
        source = ZmqSource(publisher.endpoint, "toy", silence_s=30.0)
        try:
            await connect_while(source, lambda: publisher.publish_status("toy", {}))
            for _ in range(3):
                await publisher.publish_frame("toy", next(frames))
            await publisher.publish_event({"kind": "source_ended", "source": "other"})
            await publisher.publish_event({"kind": "source_ended", "source": "toy"})
            return [f async for f in source.frames()]
        finally:
            await source.__aexit__(None, None, None)
            publisher.close()

    assert len(run(scenario())) == 3


async def bind_again(endpoint: str) -> FramePublisher:
    """A new publisher on ``endpoint`` once the closed one's listener is gone (ZeroMQ closes
    sockets in its I/O thread, a moment after ``close``)."""
    deadline = time.monotonic() + 20.0
    while True:
        try:
            return FramePublisher(endpoint)
        except BusError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.05)


def test_a_restarted_publisher_starts_a_new_sequence_without_false_drops():
    skeleton = toy_skeleton()
    frames = toy_frames()

    async def scenario() -> tuple[ZmqSource, list[Frame]]:
        first = FramePublisher("tcp://127.0.0.1:*")
        endpoint = first.endpoint
        await first.publish_skeleton("toy", skeleton)
        source = ZmqSource(endpoint, "toy", silence_s=30.0)
        try:
            await connect_while(source, lambda: first.publish_status("toy", {}))
            for _ in range(50):
                await first.publish_frame("toy", next(frames))
            got = await next_frames(source, 50)
            first.close()
            second = await bind_again(endpoint)  # the same port; ZeroMQ reconnects by itself
            try:
                await second.publish_skeleton("toy", skeleton)
                task = asyncio.ensure_future(next_frames(source, 5))
                while not task.done():
                    await second.publish_frame("toy", next(frames))
                    await asyncio.sleep(0.01)
                got += task.result()
            finally:
                second.close()
            return source, got
        finally:
            await source.__aexit__(None, None, None)

    source, got = run(scenario())
    health = source.health.snapshot()
    assert len(got) == 55 and source.publisher_restarts == 1
    assert health.out_of_order == 0 and health.duplicates == 0 and health.dropped == 0


def raw_frame_parts(seq: int, skeleton: Skeleton, **overrides: Any) -> list[bytes]:
    j = skeleton.n_joints
    header = {
        "v": 1,
        "kind": "frame",
        "source": "raw",
        "publisher": "cafe",
        "seq": seq,
        "frame_number": 10 + seq,
        "source_time": seq / 100,
        "host_time_ns": 0,
        "publish_time_ns": time.time_ns(),
        "age_ns": None,
        "skeleton": skeleton_id(skeleton),
        "arrays": [
            {"name": "position", "shape": [j, 3], "dtype": "<f8"},
            {"name": "orientation", "shape": [j, 4], "dtype": "<f8"},
            {"name": "valid", "shape": [j], "dtype": "|u1"},
        ],
    } | overrides
    return [
        b"frames.raw",
        json.dumps(header).encode(),
        np.full((j, 3), float(seq)).tobytes(),
        np.tile([0.0, 0.0, 0.0, 1.0], (j, 1)).tobytes(),
        np.ones(j, np.uint8).tobytes(),
    ]


def test_malformed_messages_are_counted_and_skipped_and_a_hand_built_stream_is_read():
    skeleton = toy_skeleton()
    document = {"v": 1, "kind": "skeleton", "source": "raw", "skeleton": skeleton_id(skeleton)}
    skeleton_parts = [b"skeleton.raw", json.dumps(document | skeleton.to_dict()).encode()]

    async def scenario_with_sends() -> tuple[ZmqSource, list[Frame]]:
        pub = zmq.Context.instance().socket(zmq.PUB)
        pub.bind("tcp://127.0.0.1:*")
        endpoint = pub.getsockopt_string(zmq.LAST_ENDPOINT)
        source = ZmqSource(endpoint, "raw", silence_s=30.0)

        async def skeleton_again() -> None:
            pub.send_multipart(skeleton_parts)

        try:
            await connect_while(source, skeleton_again)
            pub.send_multipart(raw_frame_parts(0, skeleton))
            pub.send_multipart([b"frames.raw", b"{not json"])  # 2 parts, bad JSON
            pub.send_multipart(raw_frame_parts(1, skeleton)[:4])  # a part missing
            pub.send_multipart(raw_frame_parts(2, skeleton, v=99))  # a future schema
            bad_shape = raw_frame_parts(3, skeleton)
            bad_shape[2] = bad_shape[2][:-8]  # a truncated array
            pub.send_multipart(bad_shape)
            pub.send_multipart([b"frames.rawish", b"{}"])  # another source sharing the prefix
            pub.send_multipart(raw_frame_parts(4, skeleton))
            return source, await next_frames(source, 2)
        finally:
            await source.__aexit__(None, None, None)
            pub.close(0)

    source, got = run(scenario_with_sends())
    health = source.health.snapshot()
    assert [f.frame_number for f in got] == [10, 14]
    assert np.array_equal(got[1].position, np.full((6, 3), 4.0))
    assert health.malformed == 4
    assert health.dropped == 3  # sequence numbers 1..3 never became frames


def test_connecting_to_nobody_fails_clearly_within_the_timeout():
    async def scenario() -> str:
        source = ZmqSource("tcp://127.0.0.1:9", "toy", connect_timeout_s=0.3)
        with pytest.raises(SourceError) as raised:
            await source.__aenter__()
        return str(raised.value)

    message = run(scenario())
    assert "no skeleton for source 'toy' from tcp://127.0.0.1:9 within 0.3 s" in message


def test_without_a_source_name_the_first_source_heard_is_followed():
    skeleton = toy_skeleton()
    frames = toy_frames()

    async def scenario() -> tuple[ZmqSource, list[Frame]]:
        publisher = FramePublisher("tcp://127.0.0.1:*")
        await publisher.publish_skeleton("only", skeleton)
        source = open_source(url_of(publisher, None))
        assert isinstance(source, ZmqSource)
        try:
            await connect_while(source, lambda: publisher.publish_frame("only", next(frames)))
            for _ in range(3):
                await publisher.publish_frame("only", next(frames))
            return source, await next_frames(source, 3)
        finally:
            await source.__aexit__(None, None, None)
            publisher.close()

    source, got = run(scenario())
    assert source.source == "only" and len(got) == 3


def test_zmq_urls_parse_and_everything_else_is_refused_clearly():
    assert parse_zmq_url("zmq://10.0.0.7:5556") == ("tcp://10.0.0.7:5556", None)
    assert parse_zmq_url("zmq://mocap-pc:5556/dtrack") == ("tcp://mocap-pc:5556", "dtrack")
    assert parse_zmq_url("zmq://[::1]:5556/a") == ("tcp://[::1]:5556", "a")
    made = open_source("zmq://mocap-pc:5556/natnet", silence_s=3.0)
    assert isinstance(made, ZmqSource) and made.silence_s == 3.0 and made.source == "natnet"
    for bad, says in [
        ("zmq://mocap-pc", "expected zmq://HOST:PORT"),
        ("zmq://mocap-pc:99999", "not a number from 0 to 65535"),
        ("zmq://h:1/bad name", "source name"),
        ("http://h:1", "unknown mocap source 'http'"),
    ]:
        with pytest.raises((SourceError, BusError), match=says):
            open_source(bad)
    with pytest.raises(SourceError, match="cannot be given as a URL"):
        open_source("dtrack://0.0.0.0:5000")


def test_a_lab_profiles_zmq_source_takes_the_bus_silence_and_hwm(tmp_path: Path) -> None:
    profile = tmp_path / "lab.toml"
    profile.write_text(
        '[source]\nname = "zmq://mocap-pc:5556/natnet"\n[bus]\nsilence_s = 0.5\nhwm = 50\n'
    )
    source = open_mocap_source(load_settings(profile).source)
    assert isinstance(source, ZmqSource) and source.endpoint == "tcp://mocap-pc:5556"
    assert (source.silence_s, source.hwm, source.source) == (0.5, 50, "natnet")
    # the source's own options win over [bus]; a registry source gets nothing of the bus
    with profile.open("a") as lab:
        lab.write("[source.options]\nsilence_s = 3.0\n")
    source = open_mocap_source(load_settings(profile).source)
    assert isinstance(source, ZmqSource) and (source.silence_s, source.hwm) == (3.0, 50)
    profile.write_text('[source]\nname = "natnet"\n[bus]\nsilence_s = 0.5\n')
    assert load_settings(profile).source.options == {}


def test_the_publisher_refuses_what_it_cannot_send_in_one_clear_error():
    skeleton = toy_skeleton()
    frame = next(toy_frames())

    async def scenario() -> None:
        publisher = FramePublisher("tcp://127.0.0.1:*")
        try:
            with pytest.raises(BusError, match="Address already in use"):
                FramePublisher(publisher.endpoint)
            with pytest.raises(BusError, match="before its frames"):
                await publisher.publish_frame("toy", frame)
            with pytest.raises(BusError, match="source name"):
                await publisher.publish_skeleton("a.b", skeleton)
            await publisher.publish_skeleton("wide", chain_skeleton(7))
            with pytest.raises(BusError, match="does not fit its 7-joint skeleton"):
                await publisher.publish_frame("wide", frame)
            with pytest.raises(BusError, match="cannot encode"):
                await publisher.publish_status("wide", {"x": object()})
        finally:
            publisher.close()

    run(scenario())


def test_status_and_events_arrive_as_json_for_a_plain_subscriber():
    skeleton = toy_skeleton()

    async def scenario() -> list[list[bytes]]:
        publisher = FramePublisher("tcp://127.0.0.1:*")
        ctx = zmq.asyncio.Context.instance()
        sub = ctx.socket(zmq.SUB)
        sub.connect(publisher.endpoint)
        for prefix in (b"status.", b"events", b"skeleton."):
            sub.setsockopt(zmq.SUBSCRIBE, prefix)
        try:
            await publisher.publish_skeleton("toy", skeleton)
            snapshot = HealthSnapshot(5, 1, 0, 0, 0, np.float64(250.0), None)  # type: ignore[arg-type]
            got: list[list[bytes]] = []
            while len(got) < 3:
                await publisher.publish_status("toy", {"health": snapshot, "n": np.int64(3)})
                await publisher.publish_event({"kind": "transition", "target": "ready"})
                while await sub.poll(50):
                    got.append(list(await sub.recv_multipart()))
            return got
        finally:
            sub.close(0)
            publisher.close()

    got = run(scenario())
    by_topic = {parts[0]: json.loads(parts[1]) for parts in got}
    assert by_topic[b"skeleton.toy"]["names"] == list(toy_skeleton().names)
    status = by_topic[b"status.toy"]
    assert status["v"] == 1 and status["source"] == "toy"
    assert status["status"] == {
        "health": {
            "frames": 5,
            "dropped": 1,
            "duplicates": 0,
            "out_of_order": 0,
            "malformed": 0,
            "rate_hz": 250.0,
            "latency_s": None,
            "late": 0,
            "queue_overflows": 0,
            "socket_overflows": 0,
            "segments": 0,
            "last_frame_number": None,
            "last_source_time": None,
            "last_host_ns": None,
            "rate_clock": "source",
        },
        "n": 3,
    }
    assert by_topic[b"events"]["event"] == {"kind": "transition", "target": "ready"}
