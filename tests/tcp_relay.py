"""A TCP relay on loopback that a test can make fail: the network between a station and its
database server, in threads of its own (the session's event loop must not carry it).

``relay.hang()`` keeps every connection open but forwards nothing (a server that stopped
answering); ``relay.cut()`` closes every connection and refuses new ones (a server that went
away); ``relay.garble()`` forwards requests but replaces every reply byte with seeded random
bytes (a server answering garbage); ``relay.restore()`` forwards again.
"""

from __future__ import annotations

import contextlib
import random
import select
import socket
import threading
from types import TracebackType


class TcpRelay:
    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self._server = socket.create_server(("127.0.0.1", 0))
        self._server.settimeout(0.05)
        self.port: int = self._server.getsockname()[1]
        self._forwarding = threading.Event()
        self._forwarding.set()
        self._refusing = False
        self._garbage: random.Random | None = None
        self._stopped = threading.Event()
        self._lock = threading.Lock()
        self._pairs: list[tuple[socket.socket, socket.socket]] = []
        self._thread = threading.Thread(target=self._accept, name="tcp-relay", daemon=True)

    def __enter__(self) -> TcpRelay:
        self._thread.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._stopped.set()
        self._forwarding.set()
        self._thread.join(timeout=2.0)
        self._close_all()
        self._server.close()

    def hang(self) -> None:
        self._forwarding.clear()

    def cut(self) -> None:
        self._refusing = True
        self._close_all()

    def garble(self, seed: int = 14) -> None:
        self._garbage = random.Random(seed)

    def restore(self) -> None:
        self._refusing = False
        self._garbage = None
        self._forwarding.set()

    def _close_all(self) -> None:
        with self._lock:
            pairs, self._pairs = self._pairs, []
        for a, b in pairs:
            for sock in (a, b):
                with contextlib.suppress(OSError):
                    sock.shutdown(socket.SHUT_RDWR)
                sock.close()

    def _accept(self) -> None:
        while not self._stopped.is_set():
            try:
                client, _ = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if self._refusing:
                client.close()
                continue
            try:
                upstream = socket.create_connection(self.target, timeout=2.0)
            except OSError:
                client.close()
                continue
            with self._lock:
                self._pairs.append((client, upstream))
            threading.Thread(
                target=self._pump, args=(client, upstream), name="tcp-relay-pump", daemon=True
            ).start()

    def _pump(self, a: socket.socket, b: socket.socket) -> None:
        peers = {a: b, b: a}
        try:
            while not self._stopped.is_set():
                if not self._forwarding.wait(0.05):
                    continue
                readable, _, _ = select.select([a, b], [], [], 0.05)
                for sock in readable:
                    if not self._forwarding.is_set():
                        break  # hung since select returned: keep the bytes in the kernel
                    data = sock.recv(65536)
                    if not data:
                        return
                    garbage = self._garbage
                    if garbage is not None and sock is b:  # a reply from the server
                        data = garbage.randbytes(len(data))
                    peers[sock].sendall(data)
        except (OSError, ValueError):
            return
        finally:
            for sock in (a, b):
                with contextlib.suppress(OSError):
                    sock.close()
