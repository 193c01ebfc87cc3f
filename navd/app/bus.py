"""The daemon's CAN bus: opened with back-off, its link watched, error frames read, frames sent.

Bus failures (measured in tests/test_harness_uml.py on a real vcan0): link down -> recv raises
``CanOperationError`` (errno ENETDOWN) once, then only times out, send raises every time;
interface deleted -> ENODEV once, and the socket never works again, even when the interface
comes back; opening a missing interface raises a plain ``OSError`` (ENODEV). So on any error
the bus is closed and re-opened with exponential back-off (``can.reconnect_min_s`` ..
``reconnect_max_s``); for socketcan the interface's IFF_UP flag is read at each open and once
a second (the one-shot ENETDOWN is easy to miss). Error frames are counted; bus-off
(CAN_ERR_BUSOFF) closes and re-opens the bus like a failure. The estimator is kept across an
outage: predictions resume with the inputs, and the decoder's timeouts flag the gap.
"""

from __future__ import annotations

import errno
import logging
import os
import time
from pathlib import Path
from typing import Any

import can

from navd.errors import BusError
from navd.io.can.rawio import RawSocketIO, send_each

log = logging.getLogger("navd.daemon")

LOOP_S = 0.04  # s: the longest the loop blocks (timers, GNSS queue and signals at >= 25 Hz)
LINK_CHECK_S = 1.0  # s between two reads of the interface's IFF_UP flag (socketcan)
LINK_POLL_S = 0.05  # s between two reads of IFF_UP while waiting for a downed link to come back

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


class DaemonBus:
    """The ``Daemon``'s methods on its bus (a class of its own so that each file reads by job):
    they use the daemon's ``config``, ``counters``, ``pipeline`` and ``_event`` (to the log)."""

    config: Any
    counters: Any
    pipeline: Any
    bus_factory: Any
    bus_kwargs: dict
    bus: can.BusABC | None
    _raw: RawSocketIO | None
    _event: Any

    def _init_bus(self, bus_kwargs: dict | None, bus_factory: Any) -> None:
        self.bus_kwargs = dict(bus_kwargs or {})
        self.bus_factory = bus_factory
        self.bus = None
        self._raw = None
        self.own_ids = set(self.config.output.frame_ids.values())
        #: bus state for the status: "ok", "down (reason)", "bus-off", "error-passive", ...
        self.bus_state = "connecting"
        self.open_attempts: list[float] = []  # monotonic times of the bus open attempts
        self._attempt = 0
        self._next_open = 0.0
        # the bus went down because the interface did (IFF_UP clear or gone): waiting for it
        # to come back is a cheap flag read, so it is polled and the bus re-opened at once
        self._wait_link = False
        self._next_link_poll = 0.0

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
        self._event("error", f"bus down: {reason}", name="navd.bus")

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

