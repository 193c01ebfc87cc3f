"""The estimator's input history: the inputs of the last ``history_s`` seconds, each with the
filter's state before it, so that a late input can be applied at its own time (rewind to the
row before it, then re-apply every later row).

The rows live in fixed-shape arrays allocated once, so that the compiled control step
(``navd.estimator.control.apply_entries``) records and applies a run of control inputs in one
call."""

from __future__ import annotations

import numpy as np

from navd.estimator import layout as L
from navd.estimator.control import STEER, WHEELS
from navd.estimator.inputs import SteerAngle, WheelSpeeds

#: the inputs that are controls (the control step's), which ``defer_controls`` defers
CONTROL_TYPES = (SteerAngle, WheelSpeeds)

#: a row's kind for inputs that are not controls (fixes, poses); controls are STEER and WHEELS
OTHER = -1


def row_of(inp) -> tuple[int, float, float]:
    """(kind, a, b) of an input's row: the values the control step takes."""
    tp = type(inp)
    if tp is WheelSpeeds:
        return WHEELS, float(inp.front), float(inp.rear)
    if tp is SteerAngle:
        return STEER, float(inp.delta), 0.0
    return OTHER, 0.0, 0.0


class History:
    """The rows ``lo``..``hi``-1, oldest first. Columns, one entry per row:

    ``kind`` (STEER, WHEELS or OTHER), ``t`` (time of validity), ``a``, ``b`` (a control's
    values), ``t_before``, ``x``, ``P``, ``held`` (the filter's time, state and held controls
    before the input), ``inp`` (the input, for OTHER rows) and ``ctl`` (a ``GnssState``
    snapshot, shared by the rows recorded while it did not change: never modified, only
    copied from). The 1-D columns and ``held`` are of the type the backend's control step runs
    fastest on (``Kernels.vector``): lists under CPython, arrays for numba.
    """

    def __init__(self, vector, capacity: int = 512):
        self.vector = vector
        self.lists = not isinstance(vector([0.0]), np.ndarray)
        self.lo = self.hi = 0
        self._alloc(capacity)

    def _alloc(self, cap: int) -> None:
        self.cap = cap
        v = self.vector
        self.kind, self.t, self.a, self.b, self.t_before = (v([0.0] * cap) for _ in range(5))
        self.x = np.zeros((cap, L.N_STATE))
        self.P = np.zeros((cap, L.N_STATE, L.N_STATE))
        self.held = [[0.0] * L.N_HELD for _ in range(cap)] if self.lists else np.zeros((cap, L.N_HELD))
        self.inp: list = [None] * cap
        self.ctl: list = [None] * cap

    def __len__(self) -> int:
        return self.hi - self.lo

    def _columns(self) -> tuple:
        return (self.kind, self.t, self.a, self.b, self.t_before, self.x, self.P, self.held, self.inp, self.ctl)

    def _room(self) -> int:
        """Make row ``hi`` free: move the live rows to the front, or grow (doubling, in the
        rare case that the rows fill with live ones). Returns how many rows up they moved."""
        if self.hi < self.cap:
            return 0
        lo, hi = self.lo, self.hi
        if lo == 0:  # full of live rows: double
            old, old_held = self._columns(), self.held
            self._alloc(2 * self.cap)
            for src, dst in zip(old, self._columns()):
                if src is old_held and self.lists:  # rows stay distinct lists
                    for r in range(hi):
                        dst[r][:] = src[r]
                else:
                    dst[:hi] = src[:hi]
            return 0
        for col in self._columns():
            if isinstance(col, list):
                col[:] = col[lo:] + col[:lo]  # row objects rotate: the rows of held stay distinct
            else:
                col[:hi - lo] = col[lo:hi]
        self.lo, self.hi = 0, hi - lo
        return lo

    def push(self, inp, kind: int, a: float, b: float, t: float) -> int:
        """A new last row for ``inp``; returns its index (its state is recorded when applied)."""
        self._room()
        i = self.hi
        self.hi += 1
        self.kind[i], self.t[i], self.a[i], self.b[i], self.inp[i] = kind, t, a, b, inp
        return i

    def insert(self, i: int, inp, kind: int, a: float, b: float, t: float) -> int:
        """A row for ``inp`` before row ``i``, the rows from ``i`` on moving one down; returns
        its index (``i``, unless the live rows moved to make room)."""
        i -= self._room()
        hi = self.hi
        for col in self._columns():
            if isinstance(col, list):
                col.insert(i, col.pop(hi))  # the free row's object moves to i
            else:
                col[i + 1:hi + 1] = col[i:hi]
        self.hi += 1
        self.kind[i], self.t[i], self.a[i], self.b[i], self.inp[i] = kind, t, a, b, inp
        return i

    def record(self, i: int, x: np.ndarray, P: np.ndarray, held, t_before: float, ctl) -> None:
        """The state before row ``i``'s input (what apply_entries writes for a control)."""
        self.x[i] = x
        self.P[i] = P
        self.held[i][:] = held
        self.t_before[i] = t_before
        self.ctl[i] = ctl

    def trim(self, horizon: float) -> None:
        """Forget the rows no late input can rewind to: all but the last one before ``horizon``."""
        lo, hi, tb, inp, ctl = self.lo, self.hi, self.t_before, self.inp, self.ctl
        while hi - lo > 1 and tb[lo + 1] < horizon:
            inp[lo] = ctl[lo] = None
            lo += 1
        self.lo = lo

    def clear(self) -> None:
        """Forget every row (the time stepped back: no row is on the new clock)."""
        for r in range(self.lo, self.hi):
            self.inp[r] = self.ctl[r] = None
        self.lo = self.hi = 0
