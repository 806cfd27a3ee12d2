"""A TCP proxy on 127.0.0.1 whose link a test can cut and restore.

Why: a robot's link to the trainer fails as a network does, not as a process does: the
connection drops while both services keep running, and whatever the robot tries meanwhile
fails, until the link comes back. Two services that meet only through this proxy see just
that: ``cut()`` closes every live connection (each end reads its end of stream at once) and
closes every new one as soon as it is accepted, until ``restore()``. The listening port
stays bound throughout, so nothing else can take it while the link is down.

Each connection is two threads copying bytes, one per direction; ``stats()`` counts the
connections forwarded and those closed while cut (each a reconnect attempt).
"""

from __future__ import annotations

import contextlib
import socket
import threading
from dataclasses import dataclass
from types import TracebackType
from typing import Self

from tests.hermetic import LOOPBACK

CHUNK = 64 * 1024
ACCEPT_POLL_S = 0.1  # how often the accept loop looks at the stop flag


@dataclass(frozen=True)
class ProxyStats:
    forwarded: int  # connections accepted and joined to the target
    refused: int  # connections accepted while cut and closed at once
    bytes_copied: int  # both directions together
    live: int  # connections open now


class TcpProxy:
    """Forwards ``127.0.0.1:port`` to ``127.0.0.1:target``; use as a context manager."""

    def __init__(self, target: int) -> None:
        self.target = target
        self._listener = socket.create_server((LOOPBACK, 0))
        self._listener.settimeout(ACCEPT_POLL_S)
        self.port: int = self._listener.getsockname()[1]
        self._lock = threading.Lock()
        self._cut = False
        self._stop = threading.Event()
        self._live: set[socket.socket] = set()
        self._forwarded = self._refused = self._bytes = 0
        self._acceptor = threading.Thread(target=self._accept_loop, name="proxy-accept")

    def __enter__(self) -> Self:
        self._acceptor.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def cut(self) -> None:
        """Close every live connection; new ones are closed on arrival until ``restore``."""
        with self._lock:
            self._cut = True
            live, self._live = self._live, set()
        for sock in live:
            _close(sock)

    def restore(self) -> None:
        """Forward new connections again (the cut ones stay closed: the ends reconnect)."""
        with self._lock:
            self._cut = False

    def stats(self) -> ProxyStats:
        with self._lock:
            return ProxyStats(self._forwarded, self._refused, self._bytes, len(self._live) // 2)

    def close(self) -> None:
        self._stop.set()
        if self._acceptor.is_alive():
            self._acceptor.join()
        self._listener.close()
        self.cut()

    # ------------------------------------------------------------ threads

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self._listener.accept()
            except TimeoutError:
                continue
            self._admit(client)

    def _admit(self, client: socket.socket) -> None:
        """Join ``client`` to the target, or close it if the link is cut (or the target is
        down: then the client sees its connection end, as it would have)."""
        with self._lock:
            cut = self._cut
            if cut:
                self._refused += 1
        if cut:
            _close(client)
            return
        try:
            upstream = socket.create_connection((LOOPBACK, self.target))
        except OSError:
            _close(client)
            return
        with self._lock:
            if self._cut:  # cut while we connected
                self._refused += 1
                pair: tuple[socket.socket, ...] = ()
            else:
                self._forwarded += 1
                pair = (client, upstream)
                self._live.update(pair)
        if not pair:
            _close(client)
            _close(upstream)
            return
        for source, sink in ((client, upstream), (upstream, client)):
            threading.Thread(target=self._pump, args=(source, sink), daemon=True).start()

    def _pump(self, source: socket.socket, sink: socket.socket) -> None:
        """Copy ``source`` to ``sink`` until either ends; then both end."""
        try:
            while data := source.recv(CHUNK):
                sink.sendall(data)
                with self._lock:
                    self._bytes += len(data)
        except OSError:
            pass  # closed by cut(), or by the other direction's end
        with self._lock:
            self._live.discard(source)
            self._live.discard(sink)
        _close(source)
        _close(sink)


def _close(sock: socket.socket) -> None:
    """End ``sock`` now: shutdown wakes a thread blocked in its recv, close frees it."""
    with contextlib.suppress(OSError):  # not connected any more
        sock.shutdown(socket.SHUT_RDWR)
    sock.close()
