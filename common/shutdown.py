"""How a service process ends: SIGINT and SIGTERM set a stop event; a worker thread that
dies ends the process with ``EXIT_WORKER_DIED``."""

from __future__ import annotations

import logging
import signal
import threading
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from types import FrameType

_log = logging.getLogger("rangeteach.shutdown")

# The exit status of a service one of whose worker threads raised: not 0, so that its
# supervisor (systemd's Restart=on-failure) starts it again, and not the 1 (cannot start)
# or 2 (bad configuration) that a restart would not mend.
EXIT_WORKER_DIED = 3


@dataclass(frozen=True)
class WorkerDeath:
    """A worker thread that ended by an exception."""

    thread: str
    error: BaseException


class Workers:
    """The worker threads of a service, whose death is the service's.

    Alone, a thread that raises dies quietly and leaves its process up but lame: an edge
    whose source thread died detected nothing more and exited 0. A thread made here that
    raises is logged with its traceback, counted (``deaths``), calls ``on_death`` and sets
    ``died``; its service then stops and exits with ``EXIT_WORKER_DIED``.
    """

    def __init__(
        self,
        logger: logging.Logger,
        on_death: Callable[[WorkerDeath], None] = lambda _: None,
    ) -> None:
        self._logger = logger
        self._on_death = on_death
        self._lock = threading.Lock()
        self._deaths: list[WorkerDeath] = []
        self.died = threading.Event()

    def thread(self, target: Callable[[], None], name: str) -> threading.Thread:
        """A daemon thread (not started) running ``target``, whose exception is a death."""
        return threading.Thread(target=self._run, args=(target, name), name=name, daemon=True)

    @property
    def deaths(self) -> list[WorkerDeath]:
        with self._lock:
            return list(self._deaths)

    def counts(self) -> dict[str, int]:
        """Deaths by thread name."""
        return dict(Counter(d.thread for d in self.deaths))

    def _run(self, target: Callable[[], None], name: str) -> None:
        try:
            target()
        except BaseException as err:  # every way out but returning is a death
            self._logger.critical("thread %s died, so the service stops", name, exc_info=True)
            death = WorkerDeath(name, err)
            with self._lock:
                self._deaths.append(death)
            try:
                self._on_death(death)
            finally:
                self.died.set()


@contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT/SIGTERM set ``stop`` for the block, then the previous handlers come back.

    Only the main thread may install handlers; elsewhere (a test running a service in a
    thread) the block runs without them and ``stop`` is the caller's to set.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handle(signum: int, _frame: FrameType | None) -> None:
        _log.info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    previous = {s: signal.signal(s, handle) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
