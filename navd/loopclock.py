"""The daemon loop's monotonic time, with few reads of the clock.

The loop needs "now" once per iteration, for its timers (status, watchdog, link checks, saves,
``--max-seconds``), and it iterates once per received frame: about 200 times a second on a car.
Most Linux machines read the clock without a system call (the vDSO); where the clocksource has
no vDSO mode (some ARM timers with errata, a VM's hpet or acpi_pm) and under User-Mode Linux,
where navd's SocketCAN tests run, each read is a system call: a trap to the host of 30-60 µs in
UML, there about 1 % of a core for the time of day alone.

A received frame carries the kernel's receive stamp, and when the loop keeps up with the bus
that stamp is "now" to within the handling of one frame. So between two real reads the time is
the last frame's stamp plus the offset between the two clocks measured at the last read. The
estimate is taken only while it is plausible: after the time last given (the loop's time never
goes back, nor stands still on a stamp that does not move), and not more than ``max_span``
after the last real read; otherwise, after ``read_every`` estimates, and after every iteration
without a frame (a receive that waited), the clock is read.

So a stepped wall clock or a stamp that does not move (an interface that stamps 0) costs reads,
not a wrong time; a stamp of another epoch (a CAN adapter's own clock) works as well as the
system's, the offset being measured. While the loop keeps up, the estimate's error is the
spread of a frame's wait in the socket, well under a millisecond; a loop that falls behind the
bus runs its timers on the stamps of the frames it is handling, late by at most what it falls
behind over ``read_every`` frames; stamps on a clock that runs fast run them early by at most
``max_span`` (the daemon reads the clock every time when its frames carry the demo's scaled
clock: ``read_every=0``). The loop's timers are periods of a second and longer (the systemd
watchdog: WatchdogSec=5, pinged every 2.5 s).
"""

from __future__ import annotations

import math
import time
from typing import Callable

#: s: the longest an estimate runs past the last real read of the clock
MAX_SPAN_S = 0.25
#: estimates between two real reads at most: at 200 frames/s, 12 reads a second instead of 200
READ_EVERY = 16


class LoopClock:
    """``now()`` once per loop iteration, ``frame(stamp)`` for each frame received; ``read()``
    for a real read (after a receive that waited)."""

    __slots__ = ("_mono", "_read_every", "_max_span", "_offset", "_stamp", "_left", "_read_m", "_last",
                 "reads")

    def __init__(self, monotonic: Callable[[], float] = time.monotonic, *, read_every: int = READ_EVERY,
                 max_span: float = MAX_SPAN_S):
        self._mono = monotonic
        self._read_every = int(read_every)
        self._max_span = float(max_span)
        self._offset = math.nan  # monotonic minus the frame stamp, at the last real read
        self._stamp = math.nan  # the stamp of the frame received since the last now()/read()
        self._left = 0  # estimates left before the next real read
        self._read_m = -math.inf  # the last real read
        self._last = -math.inf  # the last time given out
        self.reads = 0  # real reads so far

    def frame(self, stamp: float) -> None:
        """The receive stamp (seconds, the frames' clock) of the frame just received."""
        self._stamp = stamp

    def read(self) -> float:
        """Read the clock (and calibrate on the frame received since the last call, if any)."""
        m = self._mono()
        self.reads += 1
        self._offset = m - self._stamp  # NaN without a frame: no estimate until the next read
        self._stamp = math.nan
        self._read_m = m
        self._left = self._read_every
        if m > self._last:
            self._last = m
        return self._last

    def now(self) -> float:
        """The loop's time: the estimate from the last frame's stamp where it is plausible,
        else a real read. Never less than the time given before."""
        if self._left > 0:
            est = self._stamp + self._offset  # NaN (fails both tests) if either is unknown
            if self._last < est <= self._read_m + self._max_span:
                self._left -= 1
                self._stamp = math.nan
                self._last = est
                return est
        return self.read()
