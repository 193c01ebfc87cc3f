"""The navd daemon: ``navd.app.pipeline.Pipeline`` plus the sockets (CAN, GNSS, systemd).

One main thread does everything that touches the estimator (openpilot's and uvicorn's
shape: no python-can Notifier, whose thread can die silently or spin on a failed socket)::

    loop, at least every LOOP_S (25 Hz) even when the bus is silent:
        msg = bus.recv(LOOP_S)       kernel filters: only the car's input ids (and error frames)
        pipeline.on_frame(msg)       -> frames to send (navd's own ids only)
        drain the GNSS queue         fix time mapped onto navd's clock (navd.gnss.clock)
        pipeline.tick(now)           status even without inputs
        timers                       human status line, sd_notify STATUS/WATCHDOG, learned params

Time: navd's clock is monotonic (``navd.app.loopclock.TimeBase``: the monotonic clock in UTC
seconds as of the start), for the frames, the ticks, the GNSS arrivals and the log. The
kernel stamps received frames with the wall clock: the stamps are mapped onto navd's clock,
and a step of the wall clock (NTP, chrony, ``date -s``) is seen as a jump of its offset from
the monotonic clock: logged (an event ``navd.clock`` in the MCAP log) and shown in the status
line, but nothing of the estimate, the output or the log's times moves with it.

Bus failures (measured in tests/test_harness_uml.py on a real vcan0): link down -> recv raises
``CanOperationError`` (errno ENETDOWN) once, then only times out, send raises every time;
interface deleted -> ENODEV once, and the socket never works again, even when the interface
comes back; opening a missing interface raises a plain ``OSError`` (ENODEV). So on any error
the bus is closed and re-opened with exponential back-off (``can.reconnect_min_s`` ..
``reconnect_max_s``); for socketcan the interface's IFF_UP flag is read at each open and once
a second (the one-shot ENETDOWN is easy to miss). Error frames are counted; bus-off
(CAN_ERR_BUSOFF) closes and re-opens the bus like a failure. The estimator is kept across an
outage: predictions resume with the inputs, and the decoder's timeouts flag the gap.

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

import errno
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

from navd.io.can.rawio import RawSocketIO, send_each
from navd.config import Config
from navd.errors import BusError, LogError
from navd.gnss.clock import GnssClock
from navd.app.loopclock import READ_EVERY, LoopClock, TimeBase
from navd.app.notify import Notifier
from navd.app.pipeline import GNSS_DEAD_RECKONING, GNSS_LOST, GNSS_NONE, GNSS_OK, Pipeline

log = logging.getLogger("navd.daemon")

LOOP_S = 0.04  # s: the longest the loop blocks (timers, GNSS queue and signals at >= 25 Hz)
#: log records (calls into the log) that output steps may leave waiting for a frame that sends
#: nothing, or a quiet bus (see Daemon._emit): a few steps' worth, for a car whose every frame
#: is an output step
MAX_DEFERRED_LOG = 64
SAVE_EVERY_S = 60.0  # s between two saves of the learned parameters
LINK_CHECK_S = 1.0  # s between two reads of the interface's IFF_UP flag (socketcan)
LINK_POLL_S = 0.05  # s between two reads of IFF_UP while waiting for a downed link to come back
IDLE_GAP_S = 0.5  # s on navd's clock without a frame before ticks run on the clock, not the frames
MAX_PENDING_FIXES = 1000  # fixes held back while the loop catches up with the bus (100 s at 10 Hz)
#: s without a state while the car's inputs decode: the loop cannot produce states; the
#: watchdog is not fed (systemd restarts navd after WatchdogSec) and the status says so
STALL_S = 2.0

# linux/can/error.h: error class bits in the id of an error frame, controller state in data[1]
CAN_ERR_BUSOFF = 0x00000040
CAN_ERR_RESTARTED = 0x00000100
CAN_ERR_CRTL = 0x00000004
CAN_ERR_CRTL_PASSIVE = 0x10 | 0x20  # RX_PASSIVE | TX_PASSIVE
CAN_ERR_CRTL_WARNING = 0x04 | 0x08
CAN_ERR_CRTL_ACTIVE = 0x40
IFF_UP = 0x1
RCVBUF_BYTES = 4 << 20  # the CAN socket's receive queue: seconds of input, not ~1 s (the default)
SO_RCVBUFFORCE = 33  # asm-generic/socket.h: beyond rmem_max, for root (Python has no name)

GNSS_NAMES = {GNSS_NONE: "none", GNSS_LOST: "lost", GNSS_OK: "ok", GNSS_DEAD_RECKONING: "dead reckoning"}

#: errnos of send() that mean "try later", not "the bus is gone" (a full transmit queue)
_TRANSIENT_SEND = {errno.ENOBUFS, errno.EAGAIN}


def _transient_send(exc: BaseException) -> bool:
    """A send that failed for now (a full transmit queue), not because the bus is gone."""
    return _errno_of(exc) in _TRANSIENT_SEND or (isinstance(exc, can.CanOperationError)
                                                 and "timed out" in str(exc).lower())


def _errno_of(exc: BaseException) -> int | None:
    code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
    if code is None and exc.__cause__ is not None:
        code = getattr(exc.__cause__, "errno", None)
    return code if isinstance(code, int) else None


def _describe(exc: BaseException) -> str:
    code = _errno_of(exc)
    name = errno.errorcode.get(code, "") if code else ""
    return f"{name}: {exc}" if name else f"{type(exc).__name__}: {exc}"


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


class Daemon:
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
        self.bus_kwargs = dict(bus_kwargs or {})
        self.bus_factory = bus_factory
        self.notifier = notifier if notifier is not None else Notifier()
        self.test_hooks = (os.environ.get("NAVD_TEST_HOOKS") == "1") if test_hooks is None else test_hooks

        self.bus: can.BusABC | None = None
        self._raw: RawSocketIO | None = None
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
        # stamp_latency_s + gnss.latency_s after it (as navd.replay.run.read_nmea has it): an
        # unsynced clock's offset taken with gnss.latency_s alone put every RAV4 fix 0.1 s late
        self.gnss_clock = GnssClock(config.gnss.latency_s + config.car.gnss_antenna.stamp_latency_s,
                                    max_sync_error_s=1.0 * max(1.0, self.time_scale))
        self.idle_gap_s = IDLE_GAP_S * max(1.0, self.time_scale)
        self._pending_fixes: deque = deque()
        self.own_ids = set(config.output.frame_ids.values())

        #: bus state for the status: "ok", "down (reason)", "bus-off", "error-passive", ...
        self.bus_state = "connecting"
        self.counters: Counter[str] = Counter()
        self.iterations = 0
        self.open_attempts: list[float] = []  # monotonic times of the bus open attempts
        self.ready_sent = False
        self.stop_reason: str | None = None
        self._signals = 0
        self._hang = False
        self._attempt = 0
        self._next_open = 0.0
        # the bus went down because the interface did (IFF_UP clear or gone): waiting for it
        # to come back is a cheap flag read, so it is polled and the bus re-opened at once
        self._wait_link = False
        self._next_link_poll = 0.0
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
            from navd.replay.run import config_attachment_name, log_attachments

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
        from navd.gnss.origin import resolve_origin
        from navd.gnss.sources import make_sources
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
        self.pipeline = Pipeline(cfg, log=self.navlog, frame=frame, learned=learned, defer_log=True,
                                 defer_controls=True)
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

    # ------------------------------------------------------------------ the bus
    def _make_bus(self) -> can.BusABC:
        if self.bus_factory is not None:
            return self.bus_factory()
        c = self.config.can
        kw: dict[str, Any] = {"interface": c.interface, "channel": c.channel,
                              "can_filters": self.pipeline.decoder.can_filters,
                              "receive_own_messages": c.receive_own_messages}
        if c.bitrate is not None:
            kw["bitrate"] = c.bitrate
        kw.update(self.bus_kwargs)
        return can.Bus(**kw)

    def _link_down_reason(self) -> str | None:
        """For socketcan: 'interface down' when IFF_UP is clear, 'no such interface' when it
        is gone; None otherwise (or for other interfaces)."""
        c = self.config.can
        if c.interface != "socketcan" or self.bus_factory is not None:
            return None
        try:
            flags = int(Path(f"/sys/class/net/{c.channel}/flags").read_text(), 16)
        except FileNotFoundError:
            return "ENODEV: no such interface"
        except (OSError, ValueError):
            return None
        return None if flags & IFF_UP else "ENETDOWN: interface down"

    def _try_open(self, now_m: float) -> bool:
        self.open_attempts.append(now_m)
        self.counters["bus_open_attempts"] += 1
        down = None
        try:
            down = self._link_down_reason()
            if down is not None:
                raise BusError(down)
            bus = self._make_bus()
        except (can.CanError, OSError, BusError, ValueError) as exc:
            delay = min(self.config.can.reconnect_max_s, self.config.can.reconnect_min_s * 2.0 ** min(self._attempt, 30))
            self._attempt += 1
            self._wait_link = isinstance(exc, BusError) and down is not None
            self._next_open = now_m + delay
            self._set_bus_state(f"down ({_describe(exc)})")
            if self._attempt == 1 or self._attempt % 10 == 0:
                log.warning("%s %s: cannot open (%s); retrying in %.1f s (attempt %d)",
                            self.config.can.interface, self.config.can.channel, _describe(exc), delay, self._attempt)
            return False
        self._grow_receive_queue(bus)
        self.bus = bus
        # SocketCAN: one system call per output step's frames, one per batch received
        # (navd.io.can.rawio); NAVD_NO_MMSG=1 sends and receives a frame per call, as before
        batch = os.environ.get("NAVD_NO_MMSG", "") in ("", "0")
        self._raw = RawSocketIO(bus, LOOP_S, batch=batch) if RawSocketIO.usable(bus) else None
        self._attempt = 0
        self._wait_link = False
        self.counters["bus_opens"] += 1
        self._next_link_check = now_m + LINK_CHECK_S
        self._set_bus_state("ok")
        log.info("bus %s %s open, receive filters %s, %s", self.config.can.interface, self.config.can.channel,
                 ", ".join(f"0x{f['can_id']:X}" for f in self.pipeline.decoder.can_filters),
                 "python-can I/O" if self._raw is None else
                 "raw socket I/O (recvmmsg, sendmmsg)" if self._raw.batched else "raw socket I/O")
        return True

    def _grow_receive_queue(self, bus: can.BusABC) -> None:
        """A stall of this loop (a log flush, a starved VM) must delay inputs, not lose them:
        the default queue (rmem_default, ~200 KiB) holds ~1.4 s of navd's two 100 Hz inputs
        (measured in UML: 68 frames lost under host load). Root may go beyond rmem_max."""
        sock = getattr(bus, "socket", None)
        if sock is None or not hasattr(sock, "setsockopt"):
            return
        import socket as _s

        for opt in (SO_RCVBUFFORCE, _s.SO_RCVBUF):
            try:
                sock.setsockopt(_s.SOL_SOCKET, opt, RCVBUF_BYTES)
                return
            except OSError:
                continue

    def _bus_failed(self, reason: str) -> None:
        """Close the bus and schedule a re-open (the estimator is kept)."""
        self.counters["bus_failures"] += 1
        log.error("bus %s: %s; closing, re-opening with back-off", self.config.can.channel, reason)
        self._close_bus()
        self._set_bus_state(f"down ({reason})")
        now_m = time.monotonic()
        self._next_open = now_m + self.config.can.reconnect_min_s
        self._attempt = 1
        self._wait_link = self._link_down_reason() is not None
        if self.navlog is not None:
            if self.pipeline is not None:
                self.pipeline.flush_log()  # the step whose send failed goes in the log first
            self.navlog.event(self.clock(), "error", f"bus down: {reason}", name="navd.bus")

    def _close_bus(self) -> None:
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception as exc:  # a failing bus may fail to close too
                log.debug("bus shutdown: %s", exc)
            self.bus = None
            self._raw = None

    def _set_bus_state(self, st: str) -> None:
        if st != self.bus_state:
            log.info("bus %s: %s -> %s", self.config.can.channel, self.bus_state, st)
        self.bus_state = st
        if self.pipeline is not None:
            self.pipeline.bus_state = st

    def _error_frame(self, msg: can.Message) -> None:
        self.counters["error_frames"] += 1
        cls = msg.arbitration_id
        data = bytes(msg.data)
        if cls & CAN_ERR_BUSOFF:
            self.counters["bus_off"] += 1
            self._bus_failed("bus-off")
            return
        if cls & CAN_ERR_RESTARTED:
            self._set_bus_state("ok")
            return
        if cls & CAN_ERR_CRTL and len(data) > 1:
            if data[1] & CAN_ERR_CRTL_PASSIVE:
                self._set_bus_state("error-passive")
            elif data[1] & CAN_ERR_CRTL_WARNING:
                self._set_bus_state("error-warning")
            elif data[1] & CAN_ERR_CRTL_ACTIVE:
                self._set_bus_state("ok")

    def _send(self, frames: list[can.Message]) -> None:
        own = [f for f in frames if f.arbitration_id in self.own_ids]
        # never transmit on an id that is not navd's own (a bug upstream must not reach the car)
        self.counters["tx_refused"] += len(frames) - len(own)
        if self.bus is None:
            self.counters["tx_dropped"] += len(own)
            return
        # SocketCAN: the step's frames in as few system calls as the kernel takes them
        # (navd.io.can.rawio); another bus: python-can's send, frame by frame
        send_many = self._raw.send_many if self._raw is not None else self._bus_send_many
        i = 0
        while i < len(own):
            n, exc = send_many(own[i:])
            self.counters["tx"] += n
            i += n
            if exc is not None:  # own[i] was not sent
                self.counters["tx_dropped"] += 1
                i += 1
                if not _transient_send(exc):
                    self._bus_failed(_describe(exc))
                    return

    def _bus_send_many(self, frames: list[can.Message]) -> tuple[int, Exception | None]:
        """``RawSocketIO.send_many``'s contract on any python-can bus."""
        bus = self.bus
        return send_each(lambda f: bus.send(f, timeout=0.01), frames)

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
        pipe = self.pipeline
        cfg = self.config
        next_status_m = t0m + self.status_every
        next_notify_m = t0m
        wd = self.notifier.watchdog_interval()
        next_wd_m = t0m
        next_save_m = t0m + SAVE_EVERY_S
        next_tick_m = t0m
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
            idle = True
            # 1. CAN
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
                    time.sleep(max(0.0, min(LINK_POLL_S if self._wait_link else LOOP_S,
                                            self._next_open - now_m)))
            else:
                try:
                    msg = self._recv(pipe)
                except (can.CanError, OSError, ValueError) as exc:
                    self._bus_failed(_describe(exc))
                    msg = None
                if msg is not None:
                    idle = False
                    if tb is not None:
                        msg.timestamp = tb.map(msg.timestamp)
                    clock.frame(msg.timestamp)
                    if msg.is_error_frame:
                        self._error_frame(msg)
                    else:
                        self._emit(pipe.on_frame(msg))
                if self.bus is not None and now_m >= self._next_link_check:
                    self._next_link_check = now_m + LINK_CHECK_S
                    down = self._link_down_reason()
                    if down is not None:
                        self._bus_failed(down)
            if tb is not None and len(tb.steps) != self._steps_seen:
                self._clock_stepped()
            # 2. GNSS
            self._drain_gnss(idle)
            # 3. timers (after a frame the time taken at the top is current: the receive did
            # not wait; only a receive that timed out waited, up to LOOP_S)
            if idle:
                now_m = clock.read()
            if idle or now_m >= next_tick_m + 1.0:
                # status goes out even without inputs. While frames flow (the last one less
                # than idle_gap_s ago) their stamps are the time, so that the schedule never
                # sees two clocks; only a quiet bus hands the time over to navd's clock
                next_tick_m = now_m + LOOP_S
                t_clk = self.clock()
                if idle and (pipe.t_last is None or t_clk - pipe.t_last > self.idle_gap_s):
                    t_tick = max(t_clk, pipe.t_last or t_clk)
                else:
                    t_tick = pipe.t_last
                self._emit(pipe.tick(t_tick))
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
            if self.navlog is not None:
                self.pipeline.flush_log()
                self.navlog.event(t, "warning", text, name="navd.clock")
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

    def _on_bus_open(self) -> None:
        if not self.ready_sent:
            self.ready_sent = True
            self.notifier.ready()
            self.notifier.status(self.notify_text())
        if self.navlog is not None:
            if self.pipeline is not None:
                self.pipeline.flush_log()  # the records before the outage go first
            self.navlog.event(self.clock(), "info", f"bus {self.config.can.channel} open", name="navd.bus")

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

    def _recv(self, pipe: Pipeline) -> can.Message | None:
        """The next frame, or None after LOOP_S without one; then the log records still
        waiting (``_emit``) are written."""
        raw = self._raw
        msg = raw.recv() if raw is not None else self.bus.recv(LOOP_S)
        if msg is None:
            pipe.flush_log()
        return msg

    def _emit(self, out) -> None:
        """An output step: its frames on the bus first, then the alert lines for the terminal.
        The log records of a step that sent frames (the pipeline defers them, so that the log
        is not between an input and its state frame) wait for the next frame that sends
        nothing, whose handling writes them after its own (``Pipeline.on_frame`` queues its
        record behind them), or for a receive that times out (``_recv``), or for whatever is
        logged next, which writes them first: the records keep their order. So the log's
        ~0.2 ms of Python runs when navd has just handled a frame that sent nothing, never
        between an input and its state frame nor while a receiver of navd's frames that shares
        its CPU or interpreter could be running, and costs no wake of its own. More than
        MAX_DEFERRED_LOG records waiting (a car whose every frame is an output step) are
        written at once."""
        pipe = self.pipeline
        if out.state is not None:
            self._last_state_m = self._now_m
        if out.frames:
            self._send(out.frames)
            if pipe.log_pending > MAX_DEFERRED_LOG:
                pipe.flush_log()
        else:
            pipe.flush_log()
        if out.alert_changes:
            self._alerts_changed(out)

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
        from navd.gnss.origin import save_origin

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
            pipe.flush_log()
            now = max(self.clock(), pipe.t_last or 0.0)
            status = pipe.status(now)
            status["stopping"] = True
            self.final_status = status
            if self.navlog is not None:
                self.navlog.status(now, status)
                self.navlog.event(now, "info", f"navd stopping ({self.stop_reason})", name="navd")
            if self.config.output.enabled:
                frames = pipe.encoder.encode_status(status, now)
                if self.navlog is not None:
                    self.navlog.can_tx_many(frames)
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

    # ------------------------------------------------------------------ status text
    def _gnss_sources_text(self) -> str:
        """The status's ``gnss_source``: each source's name and state, or "can" / "none"."""
        if self.sources:
            return ",".join(f"{s.name}:{s.state}" for s in self.sources)
        if any(s.type == "can" for s in self.config.gnss.sources):
            return "can"
        return "none"

    def _gnss_text(self) -> str:
        pipe = self.pipeline
        g = GNSS_NAMES.get(pipe.gnss_state(self.clock()), "?")
        src = self._gnss_sources_text()
        if g == "ok":
            return f"GNSS ok ({src})"
        if src == "none":  # no source at all: "none" is never a source's name and state
            return "GNSS none: dead reckoning"
        return f"GNSS {g} ({src}): dead reckoning"

    def _bus_text(self) -> str:
        return f"bus {self.config.can.channel} {self.bus_state}"

    def status_line(self) -> str:
        """One human line: time, bus, GNSS, speed, heading, position std, active alerts."""
        pipe = self.pipeline
        now = self.clock()
        parts = [_hms(now), self._bus_text(), self._gnss_text()]
        s = pipe.last_state if pipe is not None else None
        if s is not None:
            parts.append(f"{s['speed']:5.1f} m/s hdg {math.degrees(s['heading']):6.1f} deg "
                         f"std {max(s['std_x'], s['std_y']):.1f} m")
        else:
            parts.append("no estimate yet")
        active = [n for n, (on, _) in pipe.estimator.alerts.state().items() if on] if pipe else []
        why = pipe.estimator.alerts.degraded_reasons if pipe else ()
        parts.append("alerts: " + (", ".join(f"{n} ({', '.join(why)})" if n == "ESTIMATE_DEGRADED" and why else n
                                             for n in active) if active else "none"))
        parts.extend(self._trouble())
        if self.navlog is not None:
            fl = self.navlog.flags()
            if fl["log_disk_full"] or fl["log_dropped"]:
                parts.append(f"log: disk full, {fl['log_dropped']} dropped" if fl["log_disk_full"]
                             else f"log: {fl['log_dropped']} dropped")
        elif self.logging_enabled:
            parts.append("log: off (cannot open)")
        return " | ".join(parts)

    def notify_text(self) -> str:
        """The sd_notify STATUS= text: bus, GNSS, speed, alerts."""
        pipe = self.pipeline
        s = pipe.last_state
        active = [n for n, (on, _) in pipe.estimator.alerts.state().items() if on]
        speed = f"{s['speed']:.1f} m/s" if s is not None else "no estimate"
        return " | ".join([self._bus_text(), self._gnss_text(), speed,
                           "alerts: " + (", ".join(active) if active else "none"), *self._trouble()])

    def _trouble(self) -> list[str]:
        """The status's words for a stalled estimator and a stepped wall clock."""
        out = []
        if self._stalled:
            out.append("STALLED: no state while the inputs decode")
        tb = self.timebase
        if tb is not None and tb.steps:
            out.append(f"clock: stepped {len(tb.steps)}x, wall {tb.wall_minus_navd():+.3f} s from navd's")
        return out

    def _print(self, line: str) -> None:
        if self.quiet:
            return
        try:
            print(line, file=self.out, flush=True)
        except (OSError, ValueError):
            pass  # a closed terminal must not stop navd


def warm_up_estimator(config: Config, seconds: float = 3.0) -> None:
    """Run a throwaway pipeline over a synthetic drive (steering and wheels at 100 Hz, fixes
    with speed, course and heading at 10 Hz, ``seconds`` long, 10 m/s east with a gentle
    weave) so that the filter's compiled kernels are loaded before the first real frame.

    Why: numba loads each kernel from its on-disk cache at its first call (and compiles it
    when the cache does not match). That is ~0.6 s on a PC, ~5 s inside User-Mode Linux from
    a matching cache and ~70 s there without one (measured by the test harness's
    ``warm_numba_cache``), and a daemon that stalls on its first inputs overflows its socket's
    receive queue and then runs seconds behind the bus. Nothing of the throwaway pipeline is
    kept: the real estimator starts fresh."""
    from navd.estimator.geo import LocalFrame
    from navd.estimator.inputs import GnssFix, SteerAngle, WheelSpeeds

    pipe = Pipeline(config, log=None, frame=LocalFrame(48.0, 11.0, 500.0), learned=None,
                    gnss_expected=True)
    est = pipe.estimator
    frame = est.frame
    v, t0 = 10.0, 1.0e9
    n = int(round(seconds * 100))
    for i in range(n + 1):
        t = t0 + 0.01 * i
        delta = 0.03 * math.sin(0.5 * (t - t0))
        est.process(SteerAngle(t, delta))
        est.process(WheelSpeeds(t, v, v, v, v))
        if i % 10 == 0:
            x = v * (t - t0)
            lat, lon, _ = frame.to_wgs84(x, 0.0, 0.0)
            fix = GnssFix(t, lat, lon, 500.0, std_east=1.0, std_north=1.0, speed=v, course=0.0,
                          heading=0.0, std_speed=0.1, std_course=0.05, std_heading=0.05,
                          source="warm-up")
            pipe.on_fix(fix, None, t_now=t)
    pipe.tick(t0 + seconds + 1.0)
    pipe.status(t0 + seconds + 1.0)


def _hms(t: float) -> str:
    if not math.isfinite(t):
        return "--:--:--.-"
    return time.strftime("%H:%M:%S", time.gmtime(t)) + f".{int((t % 1) * 10)}"


def _alert_detail(name: str, s: dict | None, reasons: tuple[str, ...] = ()) -> str:
    if s is None:
        return ""
    if name == "SKID":
        return f": {s['speed']:.1f} m/s, R/nominal {s['R_rel']:.2f}, wheel locked {s['wheel_locked']}"
    if name == "ESTIMATE_DEGRADED" and reasons:
        return f": {', '.join(reasons)}, {s['speed']:.1f} m/s"
    return f": {s['speed']:.1f} m/s"


__all__ = ["Daemon", "apply_overrides", "warm_up_estimator", "LOOP_S"]
