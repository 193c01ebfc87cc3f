"""The common shape of navd's GNSS sources, and building them from configuration.

Every source runs in its own daemon thread and pushes ``GnssFix`` objects into a
``queue.Queue`` the caller owns; the daemon's main loop drains it. ``start()`` starts the
thread, ``stop()`` asks it to finish and joins it (promptly: every blocking call in a source
has a timeout of at most ``POLL_S``). ``state`` is one of ``STATES``; ``counters`` a dict of
ints for navd's status.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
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


def _get(cfg: Any, key: str, default: Any = None) -> Any:
    if cfg is None:
        return default
    if isinstance(cfg, Mapping):
        return cfg.get(key, default)
    return getattr(cfg, key, default)


def make_sources(gnss_cfg: Any, out: queue.Queue, *, stamp_latency_s: float = 0.0,
                 clock: Callable[[], float] = time.time) -> list[ThreadSource]:
    """Build the threaded sources of navd's ``gnss`` config section (a mapping or object with
    ``sources: [{type: gpsd|nmea, host, port, device, baudrate, path, pace}]`` and the keys
    ``uere_m``, ``default_std_m``, ``lost_after_s``). ``stamp_latency_s``: how much later than
    its time of validity the receiver stamps a fix (the car profile's
    ``gnss_antenna.stamp_latency_s``), taken off once, here, never again downstream. ``type:
    can`` is skipped here: CAN fixes come through the CAN decoder."""
    from navd.gnss.gpsd import GpsdSource
    from navd.gnss.stream import NmeaStreamSource

    common = {
        "uere_m": float(_get(gnss_cfg, "uere_m", 3.0)),
        "default_std_m": float(_get(gnss_cfg, "default_std_m", 2.5)),
        "stamp_latency_s": float(stamp_latency_s),
        "lost_after_s": float(_get(gnss_cfg, "lost_after_s", 2.0)),
        "clock": clock,
    }
    built: list[ThreadSource] = []
    for i, src in enumerate(_get(gnss_cfg, "sources", None) or []):
        kind = _get(src, "type")
        if kind == "gpsd":
            built.append(GpsdSource(_get(src, "host", "127.0.0.1") or "127.0.0.1",
                                    int(_get(src, "port", 2947) or 2947), out, **common))
        elif kind == "nmea":
            path = _get(src, "device") or _get(src, "path")
            if not path:
                from navd.errors import ConfigError

                raise ConfigError("an nmea source needs 'device' or 'path'", key=f"gnss.sources[{i}]")
            built.append(NmeaStreamSource(path, out, baudrate=_get(src, "baudrate", None),
                                          pace=bool(_get(src, "pace", False)), **common))
        elif kind == "can":
            continue
        else:
            from navd.errors import ConfigError

            raise ConfigError(f"unknown source type {kind!r} (gpsd, nmea or can)", key=f"gnss.sources[{i}].type")
    return built
