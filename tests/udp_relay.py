"""A UDP relay on loopback that a test can make drop everything: the network between a station
and a mocap server whose stream is unicast UDP (NatNet's command socket carries the frames),
in a thread of its own (the session's event loop must not carry it).

The client sends to ``relay.port``; the relay forwards from a socket of its own to the server,
and what the server sends to that socket goes back to the client (the address of the client's
newest datagram). ``relay.drop()`` discards every datagram both ways (a cable pulled, a switch
rebooting), counting them; ``relay.restore()`` forwards again.
"""

from __future__ import annotations

import select
import socket
import threading
from types import TracebackType


class UdpRelay:
    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self._front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._front.bind(("127.0.0.1", 0))
        self.port: int = self._front.getsockname()[1]
        self._back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._back.bind(("127.0.0.1", 0))
        for sock in (self._front, self._back):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self._client: tuple[str, int] | None = None
        self._dropping = threading.Event()
        self._stopped = threading.Event()
        #: datagrams forwarded / discarded while dropping, per direction
        self.forwarded = {"to_server": 0, "to_client": 0}
        self.dropped = {"to_server": 0, "to_client": 0}
        self._thread = threading.Thread(target=self._pump, name="udp-relay", daemon=True)

    def __enter__(self) -> UdpRelay:
        self._thread.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._stopped.set()
        self._thread.join(timeout=2.0)
        self._front.close()
        self._back.close()

    def drop(self) -> None:
        self._dropping.set()

    def restore(self) -> None:
        self._dropping.clear()

    def _pump(self) -> None:
        while not self._stopped.is_set():
            try:
                readable, _, _ = select.select([self._front, self._back], [], [], 0.05)
                for sock in readable:
                    data, address = sock.recvfrom(65536)
                    if sock is self._front:
                        self._client = address
                        direction, out, to = "to_server", self._back, self.target
                    else:
                        if self._client is None:
                            continue
                        direction, out, to = "to_client", self._front, self._client
                    if self._dropping.is_set():
                        self.dropped[direction] += 1
                        continue
                    out.sendto(data, to)
                    self.forwarded[direction] += 1
            except OSError:
                if self._stopped.is_set():
                    return
