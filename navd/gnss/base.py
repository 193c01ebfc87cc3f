"""The base of navd's threaded GNSS sources: a thread that pushes ``GnssFix`` into a queue.

The daemon's main loop drains the queue; ``stop()`` returns promptly because every blocking
call in a source times out within ``POLL_S``. Its own module, apart from the factory
(``navd.gnss.factory``), so that the sources import it and the factory imports them: no circle.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

from navd.estimator.inputs import GnssFix

log = logging.getLogger("navd.gnss")

#: connecting: never connected yet; connected: up, no report yet; no-fix: reports without a
#: fix; fix: the last report had one; lost: the connection or the reports went away;
#: eof: a file source read to its end; stopped: stop() was called
STATES = ("connecting", "connected", "no-fix", "fix", "lost", "eof", "stopped")

POLL_S = 0.2  # s: the longest a source thread blocks without looking at its stop flag


class ThreadSource:
    """Base of the threaded sources: the thread, the queue, the state and the counters."""

    name = "gnss"

    def __init__(
        self,
        out: queue.Queue | None = None,
        *,
        clock: Callable[[], float] = time.time,
        reconnect_min_s: float = 0.1,
        reconnect_max_s: float = 5.0,
        lost_after_s: float = 2.0,
    ):
        self.queue: queue.Queue = out if out is not None else queue.Queue(maxsize=1000)
        self.clock = clock
        self.reconnect_min_s = float(reconnect_min_s)
        self.reconnect_max_s = float(reconnect_max_s)
        self.lost_after_s = float(lost_after_s)
        self.counters: Counter[str] = Counter()
        self._state = "connecting"
        self._state_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.last_error: str | None = None
        self.last_report_time: float | None = None  # clock() of the last report

    # -- life cycle --------------------------------------------------------------------------

    def start(self) -> "ThreadSource":
        if self._thread is not None and self._thread.is_alive():
            return self
        self._stop.clear()
        self._thread = threading.Thread(target=self._run_guarded, name=f"navd-{self.name}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        self._close()
        if self._thread is not None:
            self._thread.join(timeout)
        self._set_state("stopped")

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def state(self) -> str:
        """The source's state (one of ``STATES``); 'lost' too when connected but silent for
        longer than ``lost_after_s``."""
        with self._state_lock:
            st = self._state
        if st in ("fix", "no-fix", "connected") and self.last_report_time is not None:
            if self.clock() - self.last_report_time > self.lost_after_s:
                return "lost"
        return st

    def status(self) -> dict[str, Any]:
        """State and counters, for navd's status message and logs."""
        return {"source": self.name, "state": self.state, "last_error": self.last_error, **self.counters}

    # -- for subclasses -----------------------------------------------------------------------

    def _run(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _close(self) -> None:
        """Close the connection (called from stop(), from another thread)."""

    def _set_state(self, st: str) -> None:
        with self._state_lock:
            if self._state != st:
                log.debug("%s: %s -> %s", self.name, self._state, st)
            self._state = st

    def _push(self, fix: GnssFix) -> None:
        self.counters["fixes"] += 1
        try:
            self.queue.put_nowait(fix)
        except queue.Full:
            # the main loop is behind: dropping the newest keeps the source thread alive
            self.counters["queue_full"] += 1

    def _backoff(self, attempt: int) -> bool:
        """Sleep before reconnect attempt ``attempt`` (0-based); False when stopping."""
        delay = min(self.reconnect_max_s, self.reconnect_min_s * (2.0 ** min(attempt, 30)))
        return not self._stop.wait(delay)

    def _run_guarded(self) -> None:
        try:
            self._run()
        except Exception as exc:  # a bug must not kill the daemon silently
            log.exception("%s: source thread failed", self.name)
            self.last_error = f"{type(exc).__name__}: {exc}"
            self.counters["crashes"] += 1
            self._set_state("lost")
