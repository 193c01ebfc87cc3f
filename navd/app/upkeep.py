"""The daemon's upkeep between frames: GNSS fixes onto the CAN stream's time, a stepped wall
clock said, a stalled estimator seen, the origin and the learned parameters saved."""

from __future__ import annotations

import logging
import math
import queue
from typing import Any

from navd.app.statustext import _alert_detail, _hms

log = logging.getLogger("navd.daemon")

MAX_PENDING_FIXES = 1000  # fixes held back while the loop catches up with the bus (100 s at 10 Hz)
#: s without a state while the car's inputs decode: the loop cannot produce states; the
#: watchdog is not fed (systemd restarts navd after WatchdogSec) and the status says so
STALL_S = 2.0


class DaemonUpkeep:
    """The ``Daemon``'s methods for what its loop does besides the bus (a class of its own so
    that each file reads by job)."""

    config: Any
    pipeline: Any
    counters: Any
    timebase: Any
    clock: Any
    gnss_queue: queue.Queue
    gnss_clock: Any
    _pending_fixes: Any
    _alert_lines: list
    _steps_seen: int
    _stalled: bool
    _last_state_m: float
    _origin_saved: Any
    _emit: Any
    _event: Any

    def _clock_stepped(self) -> None:
        """The wall clock stepped (``TimeBase.steps``): say it, in the log and on the terminal;
        navd's own clock did not move."""
        tb = self.timebase
        for t, delta in tb.steps[self._steps_seen:]:
            self.counters["clock_steps"] += 1
            text = (f"system clock stepped by {delta:+.3f} s; navd's clock is monotonic and did not: "
                    f"the wall clock is now {tb.wall_minus_navd():+.3f} s from it")
            log.warning("%s", text)
            self._alert_lines.append(f"{_hms(t)} CLOCK {text}")
            self._event("warning", text, name="navd.clock", t=t)
        self._steps_seen = len(tb.steps)

    def _check_stall(self, now_m: float) -> bool:
        """True while the loop cannot produce states: the car's inputs decode (steering and
        wheel speeds valid), a state went out before, and none for STALL_S."""
        pipe = self.pipeline
        stalled = False
        if pipe.last_state is not None and now_m - self._last_state_m > STALL_S:
            valid = pipe.decoder.status(pipe.t_last if pipe.t_last is not None else self.clock()).valid
            stalled = bool(valid.get("steering") and valid.get("wheel_speeds"))
        if stalled != self._stalled:
            self._stalled = stalled
            if stalled:
                log.error("no state for %.1f s while the inputs decode: the watchdog is not fed",
                          now_m - self._last_state_m)
            else:
                log.warning("states again: the watchdog is fed")
        return stalled

    def _drain_gnss(self, idle: bool) -> None:
        """Take the sources' fixes, map their times onto navd's clock, and hand each to the
        pipeline once the CAN stream has reached its time of validity (in real time that is at
        once: a fix arrives ~latency after its time; when the loop is behind on the bus, the
        fix waits for the frames before it, so that the filter never runs ahead of its inputs).
        ``idle``: the bus had nothing; then navd's clock stands in for the CAN stream's."""
        pipe = self.pipeline
        pending = self._pending_fixes
        q = self.gnss_queue
        # ``q.queue`` is the Queue's deque, its length read without the Queue's lock: taking
        # that lock reads the clock (strace in UML: one clock_gettime per get_nowait), and this
        # runs once per received frame while a fix comes 10 times a second
        while q.queue:
            try:
                fix = q.get_nowait()
            except queue.Empty:
                break
            arrival = fix.extra.get("t_arrival", math.nan) if fix.extra else math.nan
            if not math.isfinite(arrival):
                arrival = self.clock()
            pending.append(self.gnss_clock.map_fix(fix, arrival))
            if len(pending) > MAX_PENDING_FIXES:
                pending.popleft()
                self.counters["fixes_dropped_pending"] += 1
        if pending:
            ref = pipe.t_last if pipe.t_last is not None and not idle else max(self.clock(), pipe.t_last or 0.0)
            while pending and pending[0].t <= ref:
                fix = pending.popleft()
                self._emit(pipe.on_fix(fix, None, t_now=max(ref if pipe.t_last is None else pipe.t_last, fix.t)))

    def _alerts_changed(self, out) -> None:
        t = out.state["t"] if out.state else self.clock()
        for name, active, level in out.alert_changes:
            self.counters["alert_changes"] += 1
            self._alert_lines.append(f"{_hms(t)} ALERT {name} {'ON' if active else 'off'} (level {level})"
                                     + _alert_detail(name, out.state if active else None,
                                                     self.pipeline.estimator.alerts.degraded_reasons))

    def _maybe_save_origin(self) -> None:
        frame = self.pipeline.estimator.frame  # a new one after the first fix, and when it moves
        if frame is None or frame is self._origin_saved:
            return
        from navd.app.origin import save_origin

        try:
            save_origin(self.config.state_dir, frame)
            log.info("GNSS origin saved in %s", self.config.state_dir)
        except OSError as exc:
            log.warning("%s: cannot save the GNSS origin: %s", self.config.state_dir, exc)
        self._origin_saved = frame

    def _save_learned(self) -> None:
        from navd.app.persist import save_learned

        est = self.pipeline.estimator
        if est.t is None:
            return  # nothing learned: keep what is on disk
        try:
            save_learned(self.config.state_dir, self.config, est.learned())
            self.counters["learned_saves"] += 1
        except OSError as exc:
            self.counters["learned_save_failures"] += 1
            log.warning("%s: cannot save the learned parameters: %s", self.config.state_dir, exc)
