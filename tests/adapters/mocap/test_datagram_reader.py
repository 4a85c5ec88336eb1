"""DatagramReader on a real loopback socket: a backlog of datagrams that are expensive to
decode is read in slices, so the loop's other tasks (the treadmill's heartbeat) keep running,
and nothing is lost."""

from __future__ import annotations

import asyncio
import socket
import time

from mocapbench.adapters.mocap.udp_source import DatagramReader

DATAGRAMS = 300
DECODE_S = 0.001  # a DTrack datagram on a busy PC costs about this much to decode


def _expensive_decode() -> None:
    until = time.perf_counter() + DECODE_S
    while time.perf_counter() < until:
        pass


def test_a_backlog_of_slow_datagrams_is_read_in_slices_and_none_is_lost() -> None:
    async def scenario() -> tuple[list[int], list[bytes]]:
        receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        receiver.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        receiver.bind(("127.0.0.1", 0))
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for i in range(DATAGRAMS):  # the backlog a starved process finds when it wakes up
            sender.sendto(i.to_bytes(4, "big"), receiver.getsockname())
        received: list[bytes] = []

        def on_datagram(data: bytes, address: object, host_ns: int) -> None:
            _expensive_decode()
            received.append(data)

        # datagrams handled between two turns of another task (the heartbeat's place)
        handled_per_turn: list[int] = []
        reader = DatagramReader(receiver, on_datagram, "test")
        reader.start()
        seen = 0
        try:
            while len(received) < DATAGRAMS:
                await asyncio.sleep(0)
                handled_per_turn.append(len(received) - seen)
                seen = len(received)
        finally:
            reader.close()
            sender.close()
        return handled_per_turn, received

    handled_per_turn, received = asyncio.run(asyncio.wait_for(scenario(), 60))
    assert [int.from_bytes(d, "big") for d in received] == list(range(DATAGRAMS))
    # 20 ms of decoding per turn at most (about 20 of these): the other task ran every 20 ms,
    # not once after the whole backlog (300 ms; 0.5-1.5 s on a busy PC)
    assert max(handled_per_turn) <= 40, max(handled_per_turn)
    assert sum(1 for n in handled_per_turn if n) >= DATAGRAMS // 40
