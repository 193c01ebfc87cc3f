"""A GNSS source reading NMEA 0183 from a serial device, a pty, a pipe or a plain file, in a
thread: a tty through pyserial (baud rate, raw mode), anything else through ``os.open``. A file
is read to its end (``eof``), at its own pace on request; a device that goes away is re-opened
with back-off. Parsing, and counting the lines it drops, is ``NmeaParser``'s.
"""

from __future__ import annotations

import errno
import os
import select
import stat
import threading

from navd.estimator.inputs import DEFAULT_FIX_STD_M
from navd.gnss.base import POLL_S, ThreadSource
from navd.gnss.nmea import NmeaParser, split_lines
from navd.gnss.sentences import time_of_day

MAX_LINE = 4096  # bytes without a newline: line noise, not NMEA


class NmeaStreamSource(ThreadSource):
    """NMEA from ``path`` (device, pty, FIFO or file), in a thread, into ``out``.

    baudrate: for tty devices (default 9600, NMEA's standard rate); ignored otherwise.
    pace: for regular files: sleep by the sentences' UTC time differences (``speed`` times
    faster when ``speed`` > 1). Parser options (``uere_m``, ``default_std_m``,
    ``stamp_latency_s``, ``expected``) pass to ``NmeaParser``.
    Counters: ``opens``, ``open_failures``, ``lines``, ``fixes``, ``overlong``, ``queue_full``;
    the parser's own in ``self.parser``.
    """

    name = "nmea"

    def __init__(
        self,
        path: str | os.PathLike,
        out=None,
        *,
        baudrate: int | None = None,
        pace: bool = False,
        speed: float = 1.0,
        uere_m: float = 3.0,
        default_std_m: float = DEFAULT_FIX_STD_M,
        stamp_latency_s: float = 0.0,
        expected=None,
        **kw,
    ):
        super().__init__(out, **kw)
        self.path = os.fspath(path)
        self.baudrate = int(baudrate) if baudrate else 9600
        self.pace = pace
        self.speed = float(speed)
        self.parser = NmeaParser(
            uere_m=uere_m, default_std_m=default_std_m, stamp_latency_s=stamp_latency_s,
            expected=expected, source=f"nmea:{self.path}",
        )
        self._fd: int | None = None
        self._serial = None
        self._io_lock = threading.Lock()
        self._pace_ref: tuple[float, float] | None = None  # (sentence tod, clock) at start

    def __repr__(self) -> str:
        return f"NmeaStreamSource({self.path!r})"

    def status(self):
        st = super().status()
        st.update({f"dropped_{k}": v for k, v in self.parser.counts.items()})
        st["dropped"] = self.parser.dropped
        return st

    # -- opening -----------------------------------------------------------------------------

    def _open(self) -> bool:
        """Open the device/file; returns True when it is a regular file."""
        st = os.stat(self.path)
        regular = stat.S_ISREG(st.st_mode)
        fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
        ser = None
        if not regular and os.isatty(fd):
            os.close(fd)
            try:
                import serial  # pyserial: baud rate, raw mode, no echo
            except ImportError as exc:  # a dependency of navd: say so rather than die silently
                raise OSError(f"{self.path} is a tty and reading it needs pyserial (pip install pyserial)") from exc

            ser = serial.Serial(self.path, self.baudrate, timeout=0, exclusive=False)
            fd = ser.fileno()
        with self._io_lock:
            self._fd, self._serial = fd, ser
        return regular

    def _close(self) -> None:
        with self._io_lock:
            fd, ser = self._fd, self._serial
            self._fd = self._serial = None
        try:
            if ser is not None:
                ser.close()
            elif fd is not None:
                os.close(fd)
        except OSError:
            pass

    # -- the thread --------------------------------------------------------------------------

    def _run(self) -> None:
        attempt = 0
        ever = False
        while not self._stop.is_set():
            try:
                regular = self._open()
            except (OSError, ValueError) as exc:  # pyserial raises SerialException(OSError)
                self.counters["open_failures"] += 1
                self.last_error = f"{self.path}: {exc}"
                self._set_state("lost" if ever else "connecting")
                if not self._backoff(attempt):
                    break
                attempt += 1
                continue
            ever = True
            attempt = 0
            self.counters["opens"] += 1
            self._set_state("connected")
            self.last_report_time = self.clock()
            ended = self._read(regular)
            for fix in self.parser.flush():
                self._deliver(fix)
            self._close()
            if self._stop.is_set():
                break
            if regular and ended:
                self._set_state("eof")
                return
            self._set_state("lost")
            if not self._backoff(attempt):
                break
            attempt += 1

    def _read(self, regular: bool) -> bool:
        """Read lines until EOF/error/stop; True at the end of a regular file."""
        buf = b""
        while not self._stop.is_set():
            fd = self._fd
            if fd is None:
                return False
            try:
                if not regular:
                    r, _, _ = select.select([fd], [], [], POLL_S)
                    if not r:
                        continue
                chunk = os.read(fd, 4096)
            except (OSError, ValueError) as exc:
                if isinstance(exc, OSError) and exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    continue
                # EIO: the other side of a pty closed; ENODEV/ENXIO: device unplugged
                self.last_error = f"{self.path}: {exc}"
                return False
            if not chunk:
                if regular:
                    return True
                # a FIFO whose writer went away (or a pty hang-up): re-open to wait for the next
                self.last_error = f"{self.path}: end of stream"
                return False
            buf += chunk
            lines, buf = split_lines(buf)  # CR, LF or CR LF: receivers send all three
            if len(buf) > MAX_LINE:
                self.counters["overlong"] += 1
                buf = b""
            for line in lines:
                self._line(line)
        return False

    def _line(self, line: bytes) -> None:
        self.counters["lines"] += 1
        if self.pace:
            self._wait_for(line)
            if self._stop.is_set():
                return
        t_arr = self.clock()
        self.last_report_time = t_arr
        for fix in self.parser.feed_line(line, t_arr):
            self._deliver(fix)

    def _deliver(self, fix) -> None:
        self._set_state("fix" if fix.mode >= 2 else "no-fix")
        self._push(fix)

    def _wait_for(self, line: bytes) -> None:
        """Pace a file replay: sleep until the sentence's UTC time, relative to the first."""
        if not (line.startswith(b"$") and line[3:6] in (b"GGA", b"RMC")):
            return
        try:
            tod = time_of_day(line.split(b",", 2)[1].decode("ascii"))
        except Exception:
            return  # the parser counts it
        now = self.clock()
        if self._pace_ref is None:
            self._pace_ref = (tod, now)
            return
        dt = (tod - self._pace_ref[0]) % 86400.0  # across midnight too
        delay = self._pace_ref[1] + dt / self.speed - now
        if delay > 0:
            self._stop.wait(min(delay, 5.0))
