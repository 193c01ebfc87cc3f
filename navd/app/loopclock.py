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


#: s: a change of the wall clock's offset from the monotonic clock beyond this is a step (on
#: Linux the two clocks tick at one rate, NTP's slewing included: only clock_settime, a
#: leap second or adjtimex's ADJ_SETOFFSET move the offset; a pair of reads is good to far
#: better than this)
STEP_S = 0.01
#: s: a step up to this size applies to the frames at once (frames still queued from before it
#: are that much off at most); a larger one waits for the first frame stamped after it
STEP_AT_ONCE_S = 0.05
#: s: a frame stamp mapped this far past the last read of the clocks is checked with a new read
#: (the loop reads them at least every MAX_SPAN_S while frames flow)
AHEAD_S = 0.3
#: s: how far a frame may map before the frame before it (stamps from one socket do not go
#: back; python-can's virtual bus stamps in its senders' threads)
BACK_S = 0.01
#: s: how long before the time read a frame's stamp may map (a frame waits in the socket
#: for as long as the loop is behind the bus: seconds, when a starved machine catches up)
BEHIND_S = 60.0
#: s: how far past the time read a frame's stamp may map (it was stamped before the read)
FUTURE_S = 0.005
#: s: the most two monotonic reads may be apart around the wall clock's read for the pair to
#: measure the offset (a thread descheduled between them measures nothing)
PAIR_S = 0.002


class TimeBase:
    """navd's clock: the monotonic clock, counted in UTC seconds from the wall clock's reading
    at start (``zero``: navd's time = monotonic + zero), and the map of wall-clock stamps (the
    kernel's SocketCAN receive stamps) onto it.

    A stamp s of the wall clock whose offset from the monotonic clock is ``off`` maps to
    ``s - off + zero``. The offset is measured by ``sample()`` (a monotonic, wall, monotonic
    read) and a change beyond ``step_s`` is a step: recorded in ``steps`` as (navd time,
    size in s). The frames queued in the socket from before the step still carry stamps of
    the old offset, so the map keeps that one until a frame's stamp no longer fits it: a
    mapped time before the frame before it (a step back), past the time read or past the
    read that saw the step (a step forward); the new offset must then fit. A stamp that fits
    neither (a clock of another epoch, a stamp of 0) is given the time read, counted in
    ``unmapped``. A step forward smaller than AHEAD_S is seen at the loop's next read, not at
    the first frame after it: the frames between are off by the step at most.

    So the estimator never sees a step: not a gap, not a reversal. Until the first step the
    frames' times are their stamps, exactly. The cost where nothing steps: an add and three
    compares per frame (0.5 us here), and a read of the wall clock beside each read of the
    monotonic clock the loop makes anyway (``LoopClock`` calls ``sample``).
    """

    __slots__ = ("_mono", "_wall", "step_s", "zero", "offset", "_frame_off", "_k", "_last", "_read_t",
                 "_hi", "_seen_t", "steps", "unmapped", "reads")

    def __init__(self, monotonic: Callable[[], float] = time.monotonic, wall: Callable[[], float] = time.time,
                 *, step_s: float = STEP_S):
        self._mono = monotonic
        self._wall = wall
        self.step_s = float(step_s)
        self.reads = 0
        m, off = self._pair()
        while not math.isfinite(off):
            m, off = self._pair()
        #: navd's time minus the monotonic clock (s)
        self.zero = off
        #: the wall clock minus the monotonic clock at the last read (s)
        self.offset = off
        self._frame_off = off  # the offset the frames' stamps are mapped with
        self._k = 0.0  # zero - _frame_off: navd's time minus a frame's stamp
        self._last = -math.inf  # the last frame time given
        self._read_t = m + off  # navd's time at the last read
        self._hi = self._read_t + AHEAD_S  # the latest time a frame maps to unchecked (-inf: check all)
        self._seen_t = math.inf  # navd's time at the read that saw a step the frames wait for
        #: (navd time, s) of every step seen
        self.steps: list[tuple[float, float]] = []
        #: frames whose stamp fitted no offset (given the time read)
        self.unmapped = 0

    def _pair(self) -> tuple[float, float]:
        """(monotonic, wall - monotonic); the offset NaN when the reads were too far apart."""
        m0 = self._mono()
        w = self._wall()
        m1 = self._mono()
        self.reads += 1
        return m1, (w - 0.5 * (m0 + m1) if m1 - m0 <= PAIR_S else math.nan)

    def now(self) -> float:
        """navd's time (s): monotonic, in UTC seconds as of the start."""
        return self._mono() + self.zero

    def wall_minus_navd(self) -> float:
        """How far the wall clock is from navd's time (s): the sum of the steps since the start."""
        return self.offset - self.zero

    def sample(self) -> float:
        """Read the clocks: the monotonic time (s) for the loop, and the wall clock's offset,
        a step recorded when it moved by more than ``step_s``."""
        m, off = self._pair()
        self._read_t = m + self.zero
        self._hi = self._read_t + AHEAD_S if self._frame_off == self.offset else -math.inf
        if off == off and abs(off - self.offset) > self.step_s:
            self.steps.append((self._read_t, off - self.offset))
            self.offset = off
            if abs(off - self._frame_off) <= STEP_AT_ONCE_S:
                self._switch(off)
            else:
                self._hi = -math.inf  # every frame checked until one is stamped after the step
                if self._seen_t == math.inf:
                    self._seen_t = self._read_t
        return m

    def _switch(self, off: float) -> None:
        self._frame_off = off
        self._k = self.zero - off
        self._seen_t = math.inf
        self._hi = self._read_t + AHEAD_S

    def map(self, stamp: float) -> float:
        """navd's time of a frame stamped ``stamp`` on the wall clock (frames in the order
        received)."""
        t = stamp + self._k
        if self._last - BACK_S <= t <= self._hi and t >= self._read_t - BEHIND_S:
            self._last = t
            return t
        return self._map_checked(stamp)

    def _map_checked(self, stamp: float) -> float:
        m = self.sample()
        now = m + self.zero
        old, new = self._frame_off, self.offset
        floor = now - BEHIND_S
        t = stamp + self.zero - old
        # a frame stamped before a step was received before the read that saw it
        if max(self._last - BACK_S, floor) <= t <= min(now, self._seen_t) + FUTURE_S:
            self._last = max(self._last, t)
            return t  # the frames' offset still (a frame queued from before a step)
        if new != old:
            t = stamp + self.zero - new
            # frames mapped with the old offset between the step and its read were off by up
            # to the step: the order check allows for that much
            if max(self._last - BACK_S - abs(new - old), floor) <= t <= now + FUTURE_S:
                self._switch(new)
                self._last = max(self._last, t)
                return t
        self.unmapped += 1
        t = max(now, self._last)
        self._last = t
        return t
