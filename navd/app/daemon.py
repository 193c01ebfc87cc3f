"""The navd daemon: ``navd.app.pipeline.Pipeline`` plus the sockets (CAN, GNSS, systemd).

One main thread does everything that touches the estimator (openpilot's and uvicorn's
shape: no python-can Notifier, whose thread can die silently or spin on a failed socket)::

    loop, at least every LOOP_S (25 Hz) even when the bus is silent:
        msg = bus.recv(LOOP_S)       kernel filters: only the car's input ids (and error frames)
        out = pipeline.on_frame(msg) -> frames to send (navd's own ids only), log records
        _emit(out, msg)              the frames on the bus, then the records to the log's queue
        drain the GNSS queue         fix time mapped onto navd's clock (navd.gnss.clock)
        pipeline.tick(now)           status even without inputs
        timers                       human status line, sd_notify STATUS/WATCHDOG, learned params

The log's queue (``_emit``): every record joins it, in order, and ``_write_log`` writes it
whole after a frame whose step sent nothing, after a receive that timed out, with an event, or
once it holds MAX_DEFERRED_LOG records: so no state frame waits for the log.

Time: navd's clock is monotonic (``navd.app.loopclock.TimeBase``: the monotonic clock in UTC
seconds as of the start), for the frames, the ticks, the GNSS arrivals and the log. The kernel
stamps received frames with the wall clock: the stamps are mapped onto navd's clock, and a step
of the wall clock (NTP, ``date -s``) is seen as a jump of its offset from the monotonic clock:
logged (an event ``navd.clock``) and shown in the status line, nothing else moves with it.
The bus (``navd.app.bus``): closed and re-opened with back-off on any failure.

Signals (flags checked by the loop): SIGTERM/SIGINT -> ordered shutdown: stop receiving, stop
the GNSS sources, send a final NAVD_STATUS, save the learned parameters, close the log. With
``NAVD_TEST_HOOKS=1`` in the environment SIGUSR2 makes the loop hang (no more watchdog pings:
the systemd watchdog test); otherwise SIGUSR2 is ignored.

systemd (``navd.app.notify``): READY=1 once the bus is open and the pipeline built; STATUS= every
status period; WATCHDOG=1 from this loop only, so a hung loop stops feeding the watchdog, and
only while it can produce states: not when the car's inputs decode but no state went out for
STALL_S (the estimator cannot use them).
"""

from __future__ import annotations

import logging
import math
import os
import queue
import signal
import sys
import time
from collections import Counter, deque
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, TextIO

import can

from navd.app.bus import LINK_CHECK_S, LINK_POLL_S, LOOP_S, DaemonBus, _describe
from navd.app.loopclock import READ_EVERY, LoopClock, TimeBase
from navd.app.notify import Notifier
from navd.app.pipeline import Outputs, Pipeline
from navd.app.statustext import DaemonText
from navd.app.upkeep import DaemonUpkeep
from navd.app.warmup import warm_up_estimator
from navd.config import Config
from navd.errors import BusError, LogError
from navd.gnss.clock import GnssClock
from navd.log.records import Record


log = logging.getLogger("navd.daemon")

#: log records that may wait in the log's queue for a frame that sends nothing, or a quiet bus
#: (``Daemon._emit``): a few steps' worth, for a car whose every frame is an output step
MAX_DEFERRED_LOG = 64
SAVE_EVERY_S = 60.0  # s between two saves of the learned parameters
IDLE_GAP_S = 0.5  # s on navd's clock without a frame before ticks run on the clock, not the frames

def apply_overrides(config: Config, *, interface: str | None = None, channel: str | None = None,
                    log_dir: str | os.PathLike | None = None, state_dir: str | os.PathLike | None = None) -> Config:
    """The config with the command line's overrides (the flags win over the file)."""
    can_cfg = config.can
    if interface is not None:
        can_cfg = replace(can_cfg, interface=interface)
    if channel is not None:
        can_cfg = replace(can_cfg, channel=channel)
    kw: dict[str, Any] = {"can": can_cfg}
    if log_dir is not None:
        kw["log"] = replace(config.log, dir=Path(log_dir).expanduser().resolve())
    if state_dir is not None:
        kw["state_dir"] = Path(state_dir).expanduser().resolve()
    return replace(config, **kw)



class Daemon(DaemonBus, DaemonText, DaemonUpkeep):
    """``navd run``: see the module docstring.

    config: the loaded configuration (overrides applied); logging: False for ``--no-log``;
    status_every: s between human status lines (None: 1 s on a TTY, else 10 s); quiet: no
    lines on ``out``; max_seconds: ordered shutdown after this long (s, None = never);
    exit_on_bus_error: raise BusError (exit 69) when the bus cannot be opened at start;
    clock: navd's clock for ticks and GNSS arrivals, on which the frames are stamped (the
    demo runs a faster one); default (None) ``timebase``'s monotonic clock, the frames' wall
    clock stamps mapped onto it; timebase: that ``TimeBase`` (default: of the system's
    clocks); bus_kwargs: extra ``can.Bus`` arguments; bus_factory: ``() -> can.BusABC``
    instead of ``can.Bus(...)`` (tests); notifier: a ``navd.app.notify.Notifier`` (default: from
    the environment); test_hooks: enable SIGUSR2 (default: ``NAVD_TEST_HOOKS=1``);
    time_scale: how much faster than the wall clock ``clock`` runs (the demo's ``--speed``):
    the tolerances on navd's clock (GNSS sync error, bus idle gap) grow by as much, since a
    thread descheduled for 50 ms is 1 s late at 20x; warm_up: run ``warm_up_estimator``
    before the bus is opened (default True).
    """

    def __init__(self, config: Config, *, logging_enabled: bool = True, status_every: float | None = None,
                 quiet: bool = False, max_seconds: float | None = None, exit_on_bus_error: bool = False,
                 out: TextIO | None = None, clock: Callable[[], float] | None = None,
                 bus_kwargs: dict | None = None, bus_factory: Callable[[], can.BusABC] | None = None,
                 notifier: Notifier | None = None, test_hooks: bool | None = None,
                 time_scale: float = 1.0, warm_up: bool = True, timebase: TimeBase | None = None):
        self.config = config
        self.warm_up = warm_up
        self.logging_enabled = logging_enabled
        self.out = out if out is not None else sys.stdout
        if status_every is None:
            status_every = 1.0 if getattr(self.out, "isatty", lambda: False)() else 10.0
        self.status_every = float(status_every)
        self.quiet = quiet
        self.max_seconds = max_seconds
        self.exit_on_bus_error = exit_on_bus_error
        #: the wall clock's stamps mapped onto a monotonic clock (None: ``clock`` stamps them)
        self.timebase = (timebase or TimeBase()) if clock is None else None
        self.clock = self.timebase.now if clock is None else clock
        self._steps_seen = 0
        self._last_state_m = -math.inf  # loop time of the last output state
        self._stalled = False
        self._init_bus(bus_kwargs, bus_factory)
        self.notifier = notifier if notifier is not None else Notifier()
        self.test_hooks = (os.environ.get("NAVD_TEST_HOOKS") == "1") if test_hooks is None else test_hooks

        self.pipeline: Pipeline | None = None
        self.navlog: Any = None
        self.sources: list = []
        self.gnss_queue: queue.Queue = queue.Queue(maxsize=1000)
        self.time_scale = float(time_scale)
        # the loop's monotonic time, mostly from the frames' receive stamps (navd.app.loopclock);
        # not when the stamps run on a scaled clock (the demo's): the clock is read each time
        self.loop_clock = LoopClock(self.timebase.sample if self.timebase is not None else time.monotonic,
                                    read_every=READ_EVERY if self.time_scale == 1.0 else 0)
        # a fix's time is its validity (the receiver's stamp less stamp_latency_s); it arrives
        # stamp_latency_s + gnss.latency_s after it (as navd.replay.inputs.read_nmea has it): an
        # unsynced clock's offset taken with gnss.latency_s alone put every RAV4 fix 0.1 s late
        self.gnss_clock = GnssClock(config.gnss.latency_s + config.car.gnss_antenna.stamp_latency_s,
                                    max_sync_error_s=1.0 * max(1.0, self.time_scale))
        self.idle_gap_s = IDLE_GAP_S * max(1.0, self.time_scale)
        self._pending_fixes: deque = deque()
        #: the log's queue: records waiting to be written, in order (``_emit``)
        self.log_waiting: list[Record] = []
        self.counters: Counter[str] = Counter()
        self.iterations = 0
        self.ready_sent = False
        self.stop_reason: str | None = None
        self._signals = 0
        self._hang = False
        self._origin_saved = False
        self._now_m = -math.inf  # the loop's time in this iteration
        self._alert_lines: list[str] = []
        self.final_status: dict | None = None

    # ------------------------------------------------------------------ signals
    def request_stop(self, reason: str = "requested") -> None:
        """Ask the loop to shut down (thread-safe; also what the signal handlers do)."""
        if self.stop_reason is None:
            self.stop_reason = reason

    def install_signal_handlers(self) -> None:
        """SIGTERM/SIGINT -> ordered shutdown; SIGUSR2 -> hang (test hook) or ignored."""

        def on_stop(signum, frame):
            self._signals += 1
            self.request_stop(signal.Signals(signum).name)

        signal.signal(signal.SIGTERM, on_stop)
        signal.signal(signal.SIGINT, on_stop)
        if self.test_hooks:
            signal.signal(signal.SIGUSR2, lambda s, f: setattr(self, "_hang", True))
        else:
            signal.signal(signal.SIGUSR2, signal.SIG_IGN)

    # ------------------------------------------------------------------ set-up
    def _open_log(self) -> None:
        cfg = self.config
        d = Path(cfg.log.dir)
        try:
            from navd.log import NavLog, find_unfinished, repair

            for p in find_unfinished(d):
                try:
                    rep = repair(p)
                    log.warning("%s: unfinished log %s (%d messages kept)", p, rep.action, rep.messages)
                except LogError as exc:
                    log.error("%s: cannot repair: %s", p, exc)
            from navd.log.config_files import config_attachment_name, log_attachments

            # as the replay attaches them ("<role>/<file name>"), so that ``navd replay LOG``
            # rebuilds this configuration from the log alone
            files = log_attachments(cfg)
            cname = config_attachment_name(files)
            self.navlog = NavLog(
                d, config_files=files, compression=cfg.log.compression,
                metadata={"car": cfg.car.name, "config_hash": cfg.hash,
                          "config_file": str(cfg.file) if cfg.file else ""},
                max_file_bytes=int(cfg.log.max_file_mb * 1e6), max_file_s=cfg.log.max_file_s,
                retention_bytes=int(cfg.log.retention_mb * 1e6),
                config_name=cname)
            log.info("logging to %s", d)
        except LogError as exc:
            # no log is no reason to stop navigating
            log.error("no MCAP log: %s", exc)
            self.navlog = None
            self.counters["log_open_failed"] += 1

    def _build(self) -> None:
        from navd.app.origin import resolve_origin
        from navd.gnss.factory import make_sources
        from navd.app.persist import load_learned

        cfg = self.config
        if self.warm_up:
            t0 = time.monotonic()
            warm_up_estimator(cfg)
            from navd.estimator.backends.select import get_kernels

            log.info("estimator warmed up in %.2f s (kernels: %s)", time.monotonic() - t0,
                     get_kernels(cfg.filter.backend).name)
        if self.logging_enabled:
            self._open_log()
        learned = load_learned(cfg.state_dir, cfg)
        frame = resolve_origin(cfg.gnss.origin, cfg.state_dir)
        self._origin_saved = frame  # the origin on disk (or configured): saved again once it moves
        # defer_controls: the input frames that make no output only go into the history, and
        # the next output step applies them in one compiled call; the same numbers, and on the
        # reference car's drive 7 % fewer instructions a frame (callgrind; see the commit)
        self.pipeline = Pipeline(cfg, frame=frame, learned=learned, defer_controls=True)
        if self.time_scale > 1.0:
            # "stale" is arrival minus time of validity on navd's clock: scaled as well
            self.pipeline.sanity.max_age_s *= self.time_scale
        self.learned_loaded = learned
        self.sources = make_sources(cfg.gnss, self.gnss_queue, clock=self.clock,
                                    stamp_latency_s=cfg.car.gnss_antenna.stamp_latency_s)
        for s in self.sources:
            s.start()
        self.pipeline.gnss_source_state = self._gnss_sources_text
        if not self.sources and not any(s.type == "can" for s in cfg.gnss.sources):
            log.warning("no GNSS source configured: dead reckoning only")

    # ------------------------------------------------------------------ the loop
    def run(self) -> int:
        """Run until a signal, ``request_stop`` or ``max_seconds``; returns the exit status (0).
        Raises BusError when the bus cannot be opened at start and ``exit_on_bus_error``."""
        self._build()
        t0m = time.monotonic()
        try:
            if self._try_open(t0m):
                self._on_bus_open()
            elif self.exit_on_bus_error:
                raise BusError(f"{self.config.can.interface} {self.config.can.channel}: cannot open the bus: "
                               f"{self.bus_state}")
            self._loop(t0m)
        finally:
            self._shutdown()
        return 0

    def _loop(self, t0m: float) -> None:
        cfg = self.config
        next_status_m = t0m + self.status_every
        next_notify_m = t0m
        wd = self.notifier.watchdog_interval()
        next_wd_m = t0m
        next_save_m = t0m + SAVE_EVERY_S
        self._next_tick_m = t0m
        self._next_link_check = t0m + LINK_CHECK_S
        deadline_m = t0m + self.max_seconds if self.max_seconds is not None else math.inf
        status_period = 1.0 / cfg.output.status_hz
        clock = self.loop_clock
        tb = self.timebase
        while self.stop_reason is None:
            self.iterations += 1
            if self._hang:
                log.warning("SIGUSR2 with NAVD_TEST_HOOKS=1: the main loop hangs now")
                while True:  # the test hook: no more iterations, no more watchdog pings
                    time.sleep(1.0)
            now_m = self._now_m = clock.now()
            if now_m >= deadline_m:
                self.request_stop("max-seconds")
                break
            idle = self._can_step(now_m)  # 1. CAN
            if tb is not None and len(tb.steps) != self._steps_seen:
                self._clock_stepped()
            # 2. GNSS
            self._drain_gnss(idle)
            # 3. timers (after a frame the time taken at the top is current: the receive did
            # not wait; only a receive that timed out waited, up to LOOP_S)
            if idle:
                now_m = clock.read()
            if idle or now_m >= self._next_tick_m + 1.0:
                self._tick(now_m, idle)
            if now_m >= next_status_m:
                next_status_m = now_m + self.status_every
                self._print(self.status_line())
            if self._alert_lines:
                for line in self._alert_lines:
                    self._print(line)
                self._alert_lines.clear()
            if now_m >= next_notify_m:
                next_notify_m = now_m + status_period
                self.notifier.status(self.notify_text())
                self._maybe_save_origin()
            if wd is not None and now_m >= next_wd_m:
                # only here, in the loop: a hung loop must stop feeding the watchdog, and so
                # must one that cannot produce states
                next_wd_m = now_m + wd
                if self._check_stall(now_m):
                    self.counters["watchdog_withheld"] += 1
                else:
                    self.notifier.watchdog()
                    self.counters["watchdog_pings"] += 1
            if now_m >= next_save_m:
                next_save_m = now_m + SAVE_EVERY_S
                self._save_learned()

    def _can_step(self, now_m: float) -> bool:
        """The loop's CAN part: a frame received and handled, or the bus re-opened; True
        when no frame came (the bus was quiet, or is down)."""
        if self.bus is None:
            if self._wait_link and now_m < self._next_open and now_m >= self._next_link_poll:
                # the back-off is for opens that fail; a link coming back up is seen here
                # within LINK_POLL_S instead of up to reconnect_max_s later
                self._next_link_poll = now_m + LINK_POLL_S
                if self._link_down_reason() is None:
                    self._next_open = now_m
            if now_m >= self._next_open and self._try_open(now_m):
                self._on_bus_open()
            else:
                time.sleep(max(0.0, min(LINK_POLL_S if self._wait_link else LOOP_S, self._next_open - now_m)))
            return True
        idle = True
        try:
            msg = self._recv()
        except (can.CanError, OSError, ValueError) as exc:
            self._bus_failed(_describe(exc))
            msg = None
        if msg is not None:
            idle = False
            if self.timebase is not None:
                msg.timestamp = self.timebase.map(msg.timestamp)
            self.loop_clock.frame(msg.timestamp)
            if msg.is_error_frame:
                self._error_frame(msg)
            else:
                self._emit(self.pipeline.on_frame(msg), msg)
        if self.bus is not None and now_m >= self._next_link_check:
            self._next_link_check = now_m + LINK_CHECK_S
            down = self._link_down_reason()
            if down is not None:
                self._bus_failed(down)
        return idle

    def _tick(self, now_m: float, idle: bool) -> None:
        """Status goes out even without inputs. While frames flow (the last one less than
        idle_gap_s ago) their stamps are the time, so that the schedule never sees two clocks;
        only a quiet bus hands the time over to navd's clock."""
        pipe = self.pipeline
        self._next_tick_m = now_m + LOOP_S
        t_clk = self.clock()
        if idle and (pipe.t_last is None or t_clk - pipe.t_last > self.idle_gap_s):
            t_tick = max(t_clk, pipe.t_last or t_clk)
        else:
            t_tick = pipe.t_last
        self._emit(pipe.tick(t_tick))

    def _on_bus_open(self) -> None:
        if not self.ready_sent:
            self.ready_sent = True
            self.notifier.ready()
            self.notifier.status(self.notify_text())
        self._event("info", f"bus {self.config.can.channel} open", name="navd.bus")

    def _recv(self) -> can.Message | None:
        """The next frame, or None after LOOP_S without one; then the log's queue is written."""
        raw = self._raw
        msg = raw.recv() if raw is not None else self.bus.recv(LOOP_S)
        if msg is None:
            self._write_log()
        return msg

    # ------------------------------------------------------------------ the log
    def _emit(self, out: Outputs, received: can.Message | None = None) -> None:
        """A step's outputs (``received``: the frame it was given): its frames on the bus first,
        then the frame's record and the step's join the log's queue, written now unless the
        step sent frames: then they wait for a frame that sends nothing (written after its
        own), a receive that times out (``_recv``), an event, or MAX_DEFERRED_LOG records. So
        the log's ~0.2 ms of Python runs when navd has just handled a frame that sent nothing,
        never between an input and its state frame nor while a receiver of navd's frames that
        shares its CPU could be running, and costs no wake of its own."""
        if out.state is not None:
            self._last_state_m = self._now_m
        if out.frames:
            self._send(out.frames)
        if self.navlog is not None:
            waiting = self.log_waiting
            if received is not None and math.isfinite(received.timestamp):
                waiting.append(("can_rx", (received,)))
            waiting += out.records
            if not out.frames or len(waiting) > MAX_DEFERRED_LOG:
                self._write_log()
        if out.alert_changes:
            self._alerts_changed(out)

    def _event(self, level: str, text: str, name: str, t: float | None = None) -> None:
        """An event (``t``: default now) to the log, after the records waiting."""
        if self.navlog is not None:
            self.log_waiting.append(("event", (self.clock() if t is None else t, level, text, name)))
            self._write_log()

    def _write_log(self) -> None:
        """The log's queue, written: the one place the daemon writes its log."""
        if self.log_waiting:
            records, self.log_waiting = self.log_waiting, []
            self.navlog.write(records)

    # ------------------------------------------------------------------ shutdown
    def _shutdown(self) -> None:
        """Ordered: stop receiving, stop GNSS, final status on the bus, save, close the log."""
        log.info("shutting down (%s)", self.stop_reason or "error")
        self.notifier.stopping()
        for s in self.sources:
            try:
                s.stop()
            except Exception as exc:
                log.warning("stopping %s: %s", s, exc)
        pipe = self.pipeline
        if pipe is not None:
            now = max(self.clock(), pipe.t_last or 0.0)
            status = pipe.status(now)
            status["stopping"] = True
            self.final_status = status
            frames = pipe.encoder.encode_status(status, now) if self.config.output.enabled else []
            if self.navlog is not None:
                self.log_waiting += [("status", (now, status)),
                                     ("event", (now, "info", f"navd stopping ({self.stop_reason})", "navd"))]
                if frames:
                    self.log_waiting.append(("can_tx", (frames,)))
                self._write_log()
            if self.config.output.enabled:
                self._send(frames)
            self._save_learned()
            self._maybe_save_origin()
        self._close_bus()
        if self.navlog is not None:
            try:
                self.navlog.close()
                log.info("log closed: %s", ", ".join(str(p) for p in self.navlog.files))
            except Exception as exc:  # closing must not hide the shutdown
                log.error("closing the log: %s", exc)
        self._print(self.status_line() + " | stopped")
        self.notifier.close()

__all__ = ["Daemon", "apply_overrides", "warm_up_estimator", "LOOP_S"]
