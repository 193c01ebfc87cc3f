"""The estimator core: timestamped inputs in, state, covariance and alerts out. No I/O.

The daemon (``navd run``), the replay (``navd replay``) and the tests all drive this class, so
replay is the daemon minus the sockets.

How an input is handled (each step numbered as in the code):

1. Time. Every input carries its time of validity ``t``. An input at or after the filter's
   time is applied now. One stamped in the past but within ``history_s`` is applied at its own
   time: the filter is rewound to the snapshot before ``t`` and every later input re-applied.
   Older ones are dropped and counted. A late measurement is never applied as if current.
   An input ``max_gap_s`` or more from the others' time is held until the next one: if that
   one agrees, the time stepped (the filter re-initialises across it), else the held one is
   dropped and counted (``_time_jump``): one absurd stamp costs nothing.
2. Predict to ``t`` with the controls held since the last control input (zero-order hold),
   in steps of at most ``max_step_s``; a gap longer than ``max_gap_s`` is not predicted across
   but reset, as after a long outage. A control input older than ``control_stale_s`` no
   longer drives the model (``navd.estimator.control``'s stale inputs; ``health()["inputs_stale"]``).
3. Apply the input: a steer angle or wheel speeds change the held controls; a GNSS fix or a
   pose observation updates the filter through its observation model and chi-square gate.
   Steps 2 and 3 of a control input are one call of the control step (``navd.estimator.control``, pure
   functions over the held-control vector ``self.held``, compiled with the model). With
   ``defer_controls`` (the replay's and the daemon's choice) in-order controls wait in the
   history until the state is next read, then go through that step in one call: the same
   numbers, less dispatch.

Wheel lock. A locked front wheel stops turning while the car slides on, so omega says the car
stopped. The paper sees this as R rising to an absurd value; a filter that keeps trusting the
wheel falls metres behind the car. So the core watches for the lock (front wheel speed collapsing
below ``lock_ratio`` of a reference: the free-rolling rear wheels, a recent GNSS speed, or the
pre-lock speed decaying at ``lock_max_decel``), and while locked (a) drives the model with the
reference speed instead of the locked wheel: the rear wheels when they still roll, else the
pre-lock speed decaying at ``lock_max_decel`` with R free to move (``q_r_lock``) so the position
and speed fixes carry the speed; and (c) on release restores R and its variance to their
pre-lock values: whatever R absorbed during the slide says nothing about the tyre. A driven
front wheel spinning on a slippery road is handled the same way, with the rear wheels' speed.
The lock and spin logic is ``navd.estimator.control.wheels``.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from navd.estimator import layout as L
from navd.estimator.alerts import AlertConfig, AlertEngine
from navd.estimator.ekf import ExtendedKalmanFilter, UpdateResult, wrap_angle
from navd.errors import EstimatorError
from navd.estimator.inputs import GnssFix, PoseObservation, SteerAngle, WheelSpeeds
from navd.estimator.control import (ACC_GAP_T, ACC_GAPS, ACC_LOCK, ACC_NONFINITE, ACC_RESET_T, ACC_RESETS, ACC_SPIN, FLAG_GAP,
                      N_ACC, RESETS_SHIFT, STALE_STEER, STALE_WHEELS, STEER, WHEELS)
from navd.estimator.model import DERIVED, VehicleParams
from navd.estimator.settings import CarModel, FilterConfig


#: the fields of an estimate, in the order of the ``navd.State`` log schema
STATE_FIELDS = (
    "t", "x", "y", "lat", "lon", "heading", "course", "speed", "yaw_rate", "curvature", "beta",
    "R", "R_rel", "C_af", "C_ar", "F_yf", "F_yr", "alpha_f", "alpha_r",
    "std_x", "std_y", "std_heading", "std_speed", "std_R",
    "antenna_x", "antenna_y", "antenna_lat", "antenna_lon",
    "delta", "omega", "wheel_locked", "wheel_spin", "gnss_mode", "alpha_f_gnss", "alpha_r_gnss",
)


@dataclass
class CoreCounters:
    inputs: int = 0
    late_applied: int = 0
    late_dropped: int = 0
    nonfinite_inputs: int = 0
    reinits: int = 0
    reorigins: int = 0  # the local plane's origin moved under the car (Estimator._reoriginate)
    lock_events: int = 0
    spin_events: int = 0
    gnss_fixes: int = 0
    gnss_gated: int = 0
    gnss_jumps_suspected: int = 0  # re-initialisations the car's motion ruled out (spoof?)
    gnss_relocations: int = 0  # ... adopted after all, the fixes agreeing for reinit_confirm_s
    gap_resets: int = 0  # gaps longer than max_gap_s, not predicted across: re-initialised
    time_outliers: int = 0  # inputs max_gap_s or more from the others' time, dropped
    time_steps: int = 0  # ... where the next input agreed: the time stepped (a gap reset)


def _initial_held() -> list[float]:
    """The held-control vector (``navd.estimator.layout.H_*``) before any input."""
    h = [0.0] * L.N_HELD
    h[L.H_REAR] = math.nan  # not measured
    h[L.H_GOOD_T] = -math.inf
    h[L.H_R_SAVED] = h[L.H_RVAR_SAVED] = math.nan
    h[L.H_GNSS_SPEED] = math.nan
    h[L.H_GNSS_SPEED_T] = -math.inf
    h[L.H_WHEEL_T] = h[L.H_STEER_T] = math.nan  # set at the first input: from then on, stale is judged
    h[L.H_STALE_R] = h[L.H_STALE_RVAR] = math.nan
    h[L.H_STALE_CAF] = h[L.H_STALE_CAFVAR] = h[L.H_STALE_CAR] = h[L.H_STALE_CARVAR] = math.nan
    h[L.H_GNSS_PREV] = math.nan
    h[L.H_GNSS_PREV_T] = -math.inf
    return h


@dataclass
class _Ctl:
    """The GNSS bookkeeping the rewind must restore besides (x, P) and the held controls
    (``Estimator.held``, the vector the control step of ``navd.estimator.control`` works on)."""

    last_gnss_t: float = -math.inf  # last accepted position
    last_fix_t: float = -math.inf  # last fix that reached the core (accepted or gated)
    gnss_seen: bool = False
    gnss_gated_run: int = 0
    gnss_gated_since: float = math.nan
    pos_init: bool = False
    nu_init: bool = False
    # the slip angles a dual-antenna receiver measures (``Estimator._measured_slip``)
    hdg_prev: float = math.nan
    hdg_prev_t: float = -math.inf
    alpha_f_gnss: float = math.nan
    alpha_r_gnss: float = math.nan
    slip_gnss_t: float = -math.inf
    # the path (m) the wheels drove since the last accepted position, and their speed at the
    # last fix (``Estimator._jump_plausible``)
    odo_since_gnss: float = 0.0
    odo_speed: float = 0.0
    # a suspected spoof: the offset (m, east, north) of the fixes from the estimate, since
    # when and over how many fixes it held, and odo_since_gnss when it began
    jump_suspect: bool = False
    jump_e: float = math.nan
    jump_n: float = math.nan
    jump_since: float = math.nan
    jump_fixes: int = 0
    jump_odo: float = 0.0

    def copy(self) -> "_Ctl":
        c = _Ctl.__new__(_Ctl)
        c.__dict__.update(self.__dict__)
        return c


#: the inputs that are controls (navd.estimator.control's step), which ``defer_controls`` defers
_CONTROL_TYPES = (SteerAngle, WheelSpeeds)

#: a history row's kind for inputs that are not controls (fixes, poses); controls are
#: navd.estimator.control's STEER and WHEELS
OTHER = -1


def _row_of(inp) -> tuple[int, float, float]:
    """(kind, a, b) of an input's history row: the values navd.estimator.control's step takes."""
    tp = type(inp)
    if tp is WheelSpeeds:
        return WHEELS, float(inp.front), float(inp.rear)
    if tp is SteerAngle:
        return STEER, float(inp.delta), 0.0
    return OTHER, 0.0, 0.0


class _History:
    """The inputs of the last ``history_s`` seconds, oldest first, each with the filter's state
    before it: what a late input rewinds to (step 1 of the module docstring).

    One row per input, rows ``lo``..``hi``-1 live, in fixed-shape arrays allocated once (and
    doubled in the rare case that they fill with live rows), so that the compiled control step
    (``navd.estimator.control.apply_entries``) records and applies a run of control inputs in one call:
    ``kind`` (STEER, WHEELS or OTHER), ``t`` (time of validity), ``a``, ``b`` (the control's
    values), ``t_before`` (the filter's time before the input), ``x``, ``P``, ``held`` (its state
    and held controls then). Besides them, per row, ``inp`` (the input, for OTHER rows) and
    ``ctl`` (a ``_Ctl`` snapshot, shared by the rows recorded while it did not change: never
    modified, only copied from). The 1-D columns and ``held`` are in the type the backend's
    control step runs fastest on (``Kernels.vector``): lists under CPython, arrays for numba.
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
        """Make row ``hi`` free: move the live rows to the front, or grow. Returns how many rows
        up the live rows moved."""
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

    def record(self, i: int, x: np.ndarray, P: np.ndarray, held, t_before: float, ctl: "_Ctl") -> None:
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


class Estimator:
    """The navd estimator core.

    Usage::

        est = Estimator(car, FilterConfig(), AlertConfig(), frame=LocalFrame(lat0, lon0))
        for inp in inputs:            # SteerAngle, WheelSpeeds, GnssFix, PoseObservation
            est.process(inp)
        state = est.estimate()        # dict with STATE_FIELDS
        changes = est.evaluate_alerts(state)

    ``frame`` (a ``navd.estimator.geo.LocalFrame``) converts fixes to the local ENU plane; if None, the
    first good fix becomes the origin (read it back from ``est.frame`` to persist it).
    """

    def __init__(self, car: CarModel, config: FilterConfig | None = None, alerts: AlertConfig | None = None,
                 *, frame=None, learned: dict | None = None):
        self.car = car
        self.cfg = cfg = config or FilterConfig()
        self.params = VehicleParams(car.a, car.b, car.mass, cfg.relax)
        self._p = self.params.as_array()
        self._lever = np.array([car.antenna_forward, car.antenna_left])
        self.frame = frame
        learned = learned or {}
        r0 = float(learned.get("R", car.nominal_radius))
        caf0 = float(learned.get("C_af", cfg.c_af))
        car0 = float(learned.get("C_ar", cfg.c_ar))
        x0 = np.zeros(L.N_STATE)
        x0[L.R] = r0
        x0[L.CAF] = caf0
        x0[L.CAR] = car0
        sd = np.zeros(L.N_STATE)
        sd[L.X] = sd[L.Y] = cfg.init_std_pos
        sd[L.NU] = math.pi  # heading unknown until observed
        sd[L.R] = cfg.init_std_r_rel * car.nominal_radius
        sd[L.FYF] = sd[L.FYR] = cfg.init_std_force
        sd[L.CAF] = cfg.init_std_c_rel * caf0
        sd[L.CAR] = cfg.init_std_c_rel * car0
        self.ekf = ExtendedKalmanFilter(x0, np.diag(sd**2), kernels=cfg.backend)
        self.k = self.ekf.k
        self.alerts = AlertEngine(alerts or AlertConfig(), caf0, car0)
        self.t: float | None = None
        self.ctl = _Ctl()
        # the held controls and wheel-slip state, and the control step's constants
        self.held = self.k.vector(_initial_held())
        k = [0.0] * L.N_K
        k[L.K_MAX_STEP] = cfg.max_step_s
        k[L.K_RADIUS] = car.nominal_radius
        k[L.K_LOCK_RATIO] = cfg.lock_ratio
        k[L.K_LOCK_DECEL] = cfg.lock_max_decel
        k[L.K_LOCK_MIN_SPEED] = cfg.lock_min_speed
        k[L.K_SPIN_RATIO] = cfg.spin_ratio
        k[L.K_SPIN_MARGIN] = cfg.spin_margin
        k[L.K_SLIP_HANDLING] = 1.0 if cfg.slip_handling else 0.0
        k[L.K_C_MIN] = cfg.c_min
        k[L.K_C_MAX] = cfg.c_max
        k[L.K_MAX_SLIP] = cfg.max_slip
        k[L.K_R_REL_MIN] = cfg.r_rel_min
        k[L.K_R_REL_MAX] = cfg.r_rel_max
        k[L.K_RESET_INFLATION] = self.ekf.reset_inflation
        k[L.K_MAX_GAP] = cfg.max_gap_s
        k[L.K_STALE_S] = cfg.control_stale_s
        k[L.K_Q_ACC] = cfg.q_acc_stale
        k[L.K_Q_FORCE_STALE] = cfg.q_force_stale
        k[L.K_GAP_VAR_POS] = cfg.init_std_pos**2
        k[L.K_GAP_VAR_FORCE] = cfg.init_std_force**2
        self._k = self.k.vector([float(v) for v in k])
        self.counters = CoreCounters()
        self.last_reset_t = -math.inf
        self.history = _History(self.k.vector)
        # the counts of a run of control inputs (navd.estimator.control.ACC_*), and the _Ctl snapshot the
        # history's rows share while ctl does not change (None: take a new one)
        self._acc = self.k.vector([0.0] * N_ACC)
        self._ctl_snap: _Ctl | None = None
        self._resets_seen = 0
        # the receiver's correlated error (east, north variances) carried by a position that
        # follows the fixes: gnss_bias_std_m^2, at most what the last fix used claims
        self._bias_var = (0.0, 0.0)
        # scratch buffers: fixed shapes, allocated once
        self._F = np.empty((L.N_STATE, L.N_STATE))
        self._u = np.zeros(L.N_CONTROL)
        self._derived = np.empty(len(DERIVED))
        # lat/lon of the position and the antenna: (x, y, antenna x, y) in, (lat, lon) x2 out,
        # with the constants of the frame they were taken for
        self._en = self.k.vector([0.0] * 4)
        self._latlon = self.k.vector([0.0] * 4)
        self._frame_of_c = None
        self._frame_c = None
        # process noise spectral densities (per second): Q = diag(qdiag) * dt
        self._qdiag = np.array([cfg.q_pos, cfg.q_pos, cfg.q_nu, cfg.q_r, cfg.q_force, cfg.q_force, cfg.q_c, cfg.q_c]) ** 2
        self._qdiag_lock = self._qdiag.copy()
        self._qdiag_lock[L.R] = cfg.q_r_lock**2
        self._z = {m: np.empty(m) for m in (1, 2, 3)}
        self._H = {m: np.empty((m, L.N_STATE)) for m in (1, 2, 3)}
        self._R = {m: np.zeros((m, m)) for m in (1, 2, 3)}  # see _noise
        self.diagnostics: list[UpdateResult] = []  # updates since the caller last drained them
        # defer_controls: in-order control inputs wait in the history, unapplied, until
        # anything needs the state (``flush``); a run of them then costs one call of the
        # compiled control step instead of one each. The replay and the daemon set it
        # (``Pipeline``'s ``defer_controls``): between two output steps come ~3 controls,
        # and a call's dispatch and bookkeeping cost more than its arithmetic. The same
        # arithmetic in the same order: the same numbers, bit for bit.
        self.defer_controls = False
        self._deferred = 0  # rows at the history's end pushed but not applied
        self._deferred_t = -math.inf  # the last one's time
        # the time of the latest in-order input (NaN before the first): an input more than
        # max_gap_s from it is held in _jump, (t, input, _t_in then), until the next says
        # whether the time stepped (``_time_jump``)
        self._t_in = math.nan
        self._max_gap = cfg.max_gap_s
        self._jump: tuple | None = None
        self._gap_t = -math.inf  # the time of the last gap reset

    # ------------------------------------------------------------------ inputs
    def process(self, inp) -> None:
        """Apply one timestamped input (see module docstring for the order of events)."""
        t = float(inp.t)
        if not math.isfinite(t):
            self.counters.nonfinite_inputs += 1
            return
        self.counters.inputs += 1
        t_in = self._t_in
        if t > t_in + self._max_gap or t < t_in - self._max_gap:  # False before the first input
            if not self._time_jump(inp, t):
                return
        elif not t < t_in:
            self._t_in = t
        if self._deferred:
            if t >= self._deferred_t and type(inp) in _CONTROL_TYPES:
                self._defer(inp, t)
                return
            self.flush()
        if self.t is None or t >= self.t:
            if self.defer_controls and type(inp) in _CONTROL_TYPES:
                self._defer(inp, t)
                return
            self._record_and_apply(inp)
            self._trim_history()
            return
        # 1. a late input
        h = self.history
        if t < self.t - self.cfg.history_s or not len(h) or t < h.t_before[h.lo]:
            self.counters.late_dropped += 1
            return
        self.counters.late_applied += 1
        self._rewind_and_apply(inp)

    def _time_jump(self, inp, t: float) -> bool:
        """An input more than max_gap_s from the latest in-order one's time: an absurd stamp (one
        digit changed), or the first on a time that stepped. Held until the next input: if that
        one agrees (within max_gap_s of it, with no more than max_gap_s of inputs between), the
        time stepped: the held input is applied and the filter re-initialised across the gap
        (forwards by the prediction's gap reset, backwards by ``_gap``), and True says to
        apply this one too. Else the held one is dropped (``time_outliers``) and this one held.
        O(1): nothing is predicted across the gap."""
        held = self._jump
        gap = self._max_gap
        if held is None or abs(t - held[0]) > gap or abs(self._t_in - held[2]) > gap:
            self._jump = (t, inp, self._t_in)
            self.counters.time_outliers += 1
            return False
        self._jump = None
        self.counters.time_outliers -= 1  # the held one is applied after all
        self.counters.time_steps += 1
        t_held = held[0]
        self.flush()
        if self.t is not None and t_held < self.t:
            self._gap(t_held)  # backwards: the history and the state's time are of the old clock
        self._t_in = t_held
        self.counters.inputs -= 1  # counted when it came
        self.process(held[1])
        if not t < self._t_in:
            self._t_in = t
        return True

    def _gap(self, t: float) -> None:
        """Re-initialise as after a gap (``navd.estimator.control.gap_reset``) at time t: the next fixes
        set the position and heading again."""
        ekf = self.ekf
        # the kernel's own gap reset: a prediction over more than max_gap_s does that alone
        self.k.predict_to(ekf.x, ekf.P, self.held, t - 2.0 * self._max_gap, t, self._p, self._qdiag, self._qdiag_lock,
                          self._k, self._u, self._F, ekf._x_tmp, ekf._P_tmp)
        if t < self.t:  # the time stepped back: nothing of the history is on the new clock
            h = self.history
            for r in range(h.lo, h.hi):
                h.inp[r] = h.ctl[r] = None
            h.lo = h.hi = 0
            self.t = t
            held = self.held
            held[L.H_WHEEL_T] = held[L.H_STEER_T] = t
            held[L.H_GNSS_SPEED_T] = held[L.H_GOOD_T] = -math.inf
        self._gap_taken(1, t)

    def _gap_taken(self, n: int, t: float) -> None:
        """n gap resets, the last at time t: counted, and the position and heading to be set
        again by the next fixes; ESTIMATE_DEGRADED for degraded_reset_hold_s. A late input
        rewinds to before the gap's first input and predicts across the gap once more: that is
        the same gap, not counted again (a new one ends max_gap_s or more from it)."""
        if abs(t - self._gap_t) > self._max_gap:
            self.counters.gap_resets += n
        self._gap_t = t
        self.ctl.pos_init = self.ctl.nu_init = False
        self._ctl_snap = None
        self.last_reset_t = t

    def _defer(self, inp, t: float) -> None:
        """An in-order control input into the history, to be applied by ``flush``."""
        if self.t is None:
            self.t = t
            self.held[L.H_WHEEL_T] = self.held[L.H_STEER_T] = t
        self.history.push(inp, *_row_of(inp), t)
        self._deferred += 1
        self._deferred_t = t

    def flush(self) -> None:
        """Apply the deferred control inputs (``defer_controls``), in one run: the state is
        then what applying each on arrival would have made it. Every reader of the state here
        calls it; a caller reading ``ekf``, ``held`` or ``t`` directly calls it first."""
        n = self._deferred
        if n:
            self._deferred = 0
            self._apply_rows(self.history.hi - n)
            self._trim_history()

    def _record_and_apply(self, inp) -> None:
        t = float(inp.t)
        if self.t is None:
            self.t = t
            self.held[L.H_WHEEL_T] = self.held[L.H_STEER_T] = t
        self._apply_rows(self.history.push(inp, *_row_of(inp), t))

    def _rewind_and_apply(self, inp) -> None:
        t = float(inp.t)
        h = self.history
        # the first row strictly later than t: the late input goes before it (inputs with
        # equal stamps keep their arrival order); there is one, the filter being past t
        i = bisect.bisect_right(h.t, t, h.lo, h.hi)
        ekf = self.ekf
        ekf.x[:] = h.x[i]
        ekf.P[:] = h.P[i]
        self.held[:] = h.held[i]
        self.ctl = h.ctl[i].copy()
        self._ctl_snap = None
        self.t = h.t_before[i]
        # the late input, then the later ones again, each row re-recorded in place
        self._apply_rows(h.insert(i, inp, *_row_of(inp), t))

    def _apply_rows(self, i: int) -> None:
        """Apply the history's rows i.. (recording the state before each): runs of controls in
        one call of the control step, other inputs one by one."""
        h = self.history
        hi = h.hi
        kinds = h.kind
        ekf = self.ekf
        while i < hi:
            if self._ctl_snap is None:
                self._ctl_snap = self.ctl.copy()
            snap = self._ctl_snap
            if kinds[i] == OTHER:
                h.record(i, ekf.x, ekf.P, self.held, self.t, snap)
                self._apply(h.inp[i])
                i += 1
                continue
            # 2. and 3. for control inputs, in one call of the (compiled) control step
            j, self.t, counted = self.k.apply_entries(
                ekf.x, ekf.P, self.held, self.t, kinds, h.t, h.a, h.b, i, hi, h.x, h.P, h.held, h.t_before,
                self._acc, self._p, self._qdiag, self._qdiag_lock, self._k, self._u, self._F, ekf._x_tmp, ekf._P_tmp)
            ctl = h.ctl
            for r in range(i, j):
                ctl[r] = snap
            if counted:
                self._take_counts()
            i = j

    def _trim_history(self) -> None:
        self.history.trim(self.t - self.cfg.history_s)

    def _take_counts(self) -> None:
        """The counts apply_entries added to ``_acc`` (``navd.estimator.control.ACC_*``), then zeroed."""
        acc = self._acc
        c = self.counters
        c.nonfinite_inputs += int(acc[ACC_NONFINITE])
        c.lock_events += int(acc[ACC_LOCK])
        c.spin_events += int(acc[ACC_SPIN])
        resets = int(acc[ACC_RESETS])
        if resets:
            self._count_resets(resets, float(acc[ACC_RESET_T]))
        if acc[ACC_GAPS]:
            self._gap_taken(int(acc[ACC_GAPS]), float(acc[ACC_GAP_T]))
        for n in range(N_ACC):
            acc[n] = 0.0

    def _count_resets(self, resets: int, t: float) -> None:
        """``resets`` recovery resets of the prediction, the last at time t."""
        self.ekf.counters.resets += resets
        self._resets_seen = self.ekf.counters.resets
        self.last_reset_t = t

    def _apply(self, inp) -> None:
        """An input that is not a control (a fix, a pose), the filter being at self.t."""
        self._ctl_snap = None  # ctl may change: the next row recorded takes a new snapshot
        t = float(inp.t)
        # 2. predict to the input's time with the held controls
        self._predict_to(t)
        # 3. apply
        if isinstance(inp, GnssFix):
            self._gnss(inp)
        elif isinstance(inp, PoseObservation):
            self._pose(inp)
        else:
            raise EstimatorError(f"unknown input type {type(inp).__name__}")
        self._clamp()
        if self.ekf.counters.resets != self._resets_seen:
            self._resets_seen = self.ekf.counters.resets
            self.last_reset_t = t

    # ------------------------------------------------------------------ predict
    def _controls(self) -> np.ndarray:
        """The model's controls now (``navd.estimator.control.controls``), in a scratch array."""
        self.k.controls(self.held, self._k, self._u)
        return self._u

    def _predict_to(self, t: float) -> None:
        """Predict to t with the held controls (``navd.estimator.control.predict_to``)."""
        ekf = self.ekf
        code = self.k.predict_to(ekf.x, ekf.P, self.held, self.t, t, self._p, self._qdiag, self._qdiag_lock,
                                 self._k, self._u, self._F, ekf._x_tmp, ekf._P_tmp)
        if code:
            if code >> RESETS_SHIFT:
                self._count_resets(code >> RESETS_SHIFT, t)
            if code & FLAG_GAP:
                self._gap_taken(1, t)
        if t > self.t:
            self.t = t

    # ------------------------------------------------------------------ observations
    def _pose(self, obs: PoseObservation) -> None:
        if not (math.isfinite(obs.x) and math.isfinite(obs.y) and math.isfinite(obs.psi)):
            self.ekf.counters.nonfinite += 1
            return
        c = self.ctl
        if not c.pos_init:
            self._init_position(obs.x, obs.y, obs.std_xy, obs.t)
            self._init_heading(obs.psi, obs.std_psi)
            return
        z = self._z[3]
        H = self._H[3]
        hx = np.empty(3)
        self.k.h_pose(self.ekf.x, self._controls(), self._p, hx, H)
        z[0] = obs.x
        z[1] = obs.y
        z[2] = obs.psi
        Rm = self._noise(obs.std_xy**2, obs.std_xy**2, obs.std_psi**2)
        self._update("pose", obs.t, z, hx, H, Rm, angles=(2,), gate=self.cfg.gate_pose)

    def _reoriginate(self, fix: GnssFix, e: float, n: float) -> tuple[float, float]:
        """Move the local plane's origin under the car: a fix at (e, n) (m, this plane) is more
        than ``geo.REORIGIN_M`` from the origin. Returns the fix's (e, n) in the plane now used.

        The plane is the ground's tangent at its origin; away from it the state's lat/lon (the
        point of the plane, ``latlon_of_enu``) drift off the ground (d^3 / 2R^2: 12 km at
        1,000 km) and the plane's north turns from the fixes' course reference. Before the
        position is initialised (a persisted origin far away) the fix simply becomes the
        origin. After, the origin moves to the ground point under the estimate, when the
        estimate itself is far (a far fix alone, a spoof, moves nothing): position and course
        of the state and of every history row (a late input rewinds to them) go through the
        map between the two planes there (``LocalFrame.moved_to``: x' = J (x - x_car), the
        course turned by J), and P through its Jacobian T (J on the position block,
        d nu' / d nu = det J / |J (cos nu, sin nu)|^2 on the course; the course's dependence on
        the position, under 1e-9 rad/m in tests/test_fault_origin.py, is left out)."""
        from navd.estimator.geo import REORIGIN_M, LocalFrame

        frame = self.frame
        c = self.ctl
        if not c.pos_init:
            self.frame = LocalFrame(fix.lat, fix.lon, frame.alt0 if not math.isfinite(fix.alt) else fix.alt)
        else:
            x = self.ekf.x
            x_car, y_car = float(x[L.X]), float(x[L.Y])
            if x_car * x_car + y_car * y_car <= REORIGIN_M * REORIGIN_M:
                return e, n
            self.frame, J = frame.moved_to(x_car, y_car)
            det = float(J[0, 0] * J[1, 1] - J[0, 1] * J[1, 0])
            T = np.eye(L.N_STATE)
            T[L.POS, L.POS] = J
            h = self.history
            for xr, Pr in [(x, self.ekf.P)] + [(h.x[i], h.P[i]) for i in range(h.lo, h.hi)]:
                xr[L.POS] = J @ (xr[L.POS] - (x_car, y_car))
                nu = float(xr[L.NU])
                w = J @ (math.cos(nu), math.sin(nu))
                xr[L.NU] = nu + wrap_angle(math.atan2(w[1], w[0]) - nu)
                T[L.NU, L.NU] = det / float(w @ w)
                Pr[:] = T @ Pr @ T.T
        self.counters.reorigins += 1
        e, n, _ = self.frame.to_enu(fix.lat, fix.lon, 0.0)
        return e, n

    def _gnss(self, fix: GnssFix) -> None:
        c = self.ctl
        if not (math.isfinite(fix.lat) and math.isfinite(fix.lon)) or fix.mode < 2:
            self.ekf.counters.nonfinite += 1
            return
        self.counters.gnss_fixes += 1
        if self.frame is None:
            from navd.estimator.geo import LocalFrame

            self.frame = LocalFrame(fix.lat, fix.lon, 0.0 if not math.isfinite(fix.alt) else fix.alt)
        e, n, u = self.frame.to_enu(fix.lat, fix.lon, 0.0)
        if not self.frame.near(e, n, u):
            e, n = self._reoriginate(fix, e, n)
        std_e = fix.std_east if math.isfinite(fix.std_east) and fix.std_east > 0 else 2.5
        std_n = fix.std_north if math.isfinite(fix.std_north) and fix.std_north > 0 else std_e
        cfg = self.cfg
        if math.isfinite(fix.speed):
            self.held[L.H_GNSS_SPEED] = fix.speed
            self.held[L.H_GNSS_SPEED_T] = fix.t
        c.gnss_seen = True
        # the path the wheels drove since the last fix: the trapezoid of their speed at the two fixes
        u = self._controls()
        v = abs(float(u[L.OMEGA]) * float(self.ekf.x[L.R]))
        v = v if math.isfinite(v) else 0.0
        if fix.t - c.last_fix_t > 0.0:
            c.odo_since_gnss += 0.5 * (v + c.odo_speed) * (fix.t - c.last_fix_t)
        c.odo_speed = v
        c.last_fix_t = fix.t
        b2 = cfg.gnss_bias_std_m**2
        if not c.pos_init:
            lever = math.hypot(self.car.antenna_forward, self.car.antenna_left)
            self._init_position(e, n, max(std_e, std_n) + lever, fix.t)
            self._bias_var = (min(b2, std_e**2), min(b2, std_n**2))
            c.last_gnss_t = fix.t
            if math.isfinite(fix.course) and math.isfinite(fix.speed) and fix.speed > cfg.min_speed_for_course:
                self._init_heading(fix.course, cfg.gnss_std_course * 3)
            return
        # position of the antenna
        z = np.array([e, n])
        hx = np.empty(2)
        H = self._H[2]
        self.k.h_gnss_position(self.ekf.x, u, self._p, self._lever, hx, H)
        Rm = self._noise(std_e**2, std_n**2)
        res = self._update("gnss_pos", fix.t, z, hx, H, Rm, gate=cfg.gate_gnss_pos)
        if res.accepted:
            self._bias_var = (min(b2, std_e**2), min(b2, std_n**2))
            c.last_gnss_t = fix.t
            c.gnss_gated_run = 0
            c.gnss_gated_since = math.nan
            c.odo_since_gnss = 0.0
            c.jump_suspect = False
        elif res.verdict == "gated":
            self.counters.gnss_gated += 1
            if c.gnss_gated_run == 0:
                c.gnss_gated_since = fix.t
            c.gnss_gated_run += 1
            if (c.gnss_gated_run >= cfg.reinit_after_gated and fix.t - c.gnss_gated_since >= cfg.reinit_after_s
                    and self._jump_plausible(e - float(hx[0]), n - float(hx[1]), max(std_e, std_n), fix.t)):
                # a persistent disagreement: trust the receiver again rather than never recovering
                self.counters.reinits += 1
                lever = math.hypot(self.car.antenna_forward, self.car.antenna_left)
                self._init_position(e, n, max(std_e, std_n) + lever, fix.t)
                c.last_gnss_t = fix.t
                c.gnss_gated_run = 0
            return
        # course and speed over ground are the antenna's: h_gnss_velocity carries the lever arm
        speed_ok = math.isfinite(fix.speed) and fix.speed > cfg.min_speed_for_course
        hv = np.empty(2)
        Hv = np.empty((2, L.N_STATE))
        self.k.h_gnss_velocity(self.ekf.x, u, self._p, self._lever, hv, Hv)
        if hv[1] < 0.5 * cfg.min_speed_for_course:
            # the model says (nearly) standing while the receiver says moving: the course is
            # undefined in the model; the position updates will bring the speed
            speed_ok = False
        if math.isfinite(fix.course) and speed_ok:
            if not c.nu_init:
                self._init_heading(fix.course, cfg.gnss_std_course * 3)
            else:
                std = fix.std_course if math.isfinite(fix.std_course) and fix.std_course > 0 else cfg.gnss_std_course
                self.k.h_gnss_velocity(self.ekf.x, u, self._p, self._lever, hv, Hv)
                self._update("course", fix.t, np.array([fix.course]), hv[:1], Hv[:1].copy(), self._noise(std**2),
                             angles=(0,), gate=cfg.gate_course)
        if math.isfinite(fix.speed) and fix.speed > cfg.min_speed_for_speed:
            std = fix.std_speed if math.isfinite(fix.std_speed) and fix.std_speed > 0 else cfg.gnss_std_speed
            self.k.h_gnss_velocity(self.ekf.x, u, self._p, self._lever, hv, Hv)
            self._update("speed", fix.t, np.array([fix.speed]), hv[1:], Hv[1:].copy(), self._noise(std**2),
                         gate=cfg.gate_speed)
        if math.isfinite(fix.heading):
            self._measured_slip(fix)
            std = fix.std_heading if math.isfinite(fix.std_heading) and fix.std_heading > 0 else 0.01
            hx1 = np.empty(1)
            H1 = self._H[1]
            self.k.h_heading(self.ekf.x, u, self._p, hx1, H1)
            self._update("heading", fix.t, np.array([fix.heading]), hx1, H1, self._noise(std**2), angles=(0,),
                         gate=cfg.gate_heading)

    def _jump_plausible(self, de: float, dn: float, std: float, t: float) -> bool:
        """Whether a due re-initialisation, moving the antenna by (de, dn) m to the fix, may
        jump now. Yes when the car's own motion allows it: within reinit_max_jump_m +
        reinit_max_jump_frac x the wheels' path since the last accepted fix + 5 sigma of the
        position (a dead-reckoned estimate drifts with the path, and no faster). Else it is a
        suspected spoof (counted; ESTIMATE_DEGRADED through ``health``): the estimate stays
        on dead reckoning, and jumps only when the fixes have kept that offset from it, within
        5 of their std + the same fraction of the path since, for reinit_after_gated fixes and
        reinit_confirm_s: the car moving as its wheels say, only elsewhere (carried on a ferry
        or a tow truck, or the estimate wrong after an outage). A spoof that keeps an offset
        that long is adopted too; a shorter one never is."""
        c = self.ctl
        cfg = self.cfg
        P = self.ekf.P
        sigma = math.sqrt(max(float(P[L.X, L.X]), float(P[L.Y, L.Y]), 0.0))
        if math.hypot(de, dn) <= cfg.reinit_max_jump_m + cfg.reinit_max_jump_frac * c.odo_since_gnss + 5.0 * sigma:
            c.jump_suspect = False
            return True
        if c.jump_suspect and math.hypot(de - c.jump_e, dn - c.jump_n) <= (
                5.0 * std + cfg.reinit_max_jump_frac * (c.odo_since_gnss - c.jump_odo) + 5.0 * sigma):
            c.jump_fixes += 1
            if c.jump_fixes >= cfg.reinit_after_gated and t - c.jump_since >= cfg.reinit_confirm_s:
                c.jump_suspect = False
                self.counters.gnss_relocations += 1
                return True
            return False
        if not c.jump_suspect:
            self.counters.gnss_jumps_suspected += 1
        # a new offset (or the first): the fixes must hold it from here
        c.jump_suspect = True
        c.jump_e, c.jump_n, c.jump_since, c.jump_fixes, c.jump_odo = de, dn, t, 1, c.odo_since_gnss
        return False

    def _measured_slip(self, fix: GnssFix) -> None:
        """The slip angles of both axles straight from a dual-antenna fix, with no tyre model:
        the antenna's velocity (speed, course) is carried to each axle by the yaw rate (the
        heading's change since the previous fix) and compared with the body's heading (and
        the steer, at the front). The filter's own slip angles come from its linear tyres and
        the relaxation towards the steer's equilibrium; in a rear slide the body turns against
        the steer and the model cannot follow (its heading update is gated), but this can. The
        SLIP alerts take this one while it is fresh, else the filter's (``AlertEngine.update``).
        Signs as ``model.aux``:
        alpha_r > 0 when the rear slides out of a left turn."""
        c = self.ctl
        psi, t = fix.heading, fix.t
        dt = t - c.hdg_prev_t
        prev = c.hdg_prev
        c.hdg_prev, c.hdg_prev_t = psi, t
        if not (0.0 < dt <= 0.5 and math.isfinite(prev) and math.isfinite(fix.course) and math.isfinite(fix.speed)
                and fix.speed > self.cfg.min_speed_for_course):
            return
        r = wrap_angle(psi - prev) / dt
        car = self.car
        lf, ll = car.antenna_forward, car.antenna_left
        rel = fix.course - psi
        vx = fix.speed * math.cos(rel) + r * ll
        vy = fix.speed * math.sin(rel)
        c.alpha_r_gnss = -math.atan2(vy - r * (car.b + lf), vx)
        c.alpha_f_gnss = wrap_angle(float(self.held[L.H_DELTA]) - math.atan2(vy + r * (car.a - lf), vx))
        c.slip_gnss_t = t

    def _noise(self, *variances: float) -> np.ndarray:
        """The measurement noise diag(variances), in the scratch matrix of its size: an update
        reads it and keeps nothing of it, and np.diag cost 2 us (its off-diagonal stays 0)."""
        Rm = self._R[len(variances)]
        for i, v in enumerate(variances):
            Rm[i, i] = v
        return Rm

    def _update(self, kind, t, z, hx, H, Rm, *, angles=(), gate=0.999) -> UpdateResult:
        res = self.ekf.update(kind, t, z, hx, H, Rm, angles=angles, gate_prob=gate)
        self.diagnostics.append(res)
        return res

    def _init_position(self, e: float, n: float, std: float, t: float) -> None:
        x = self.ekf.x
        P = self.ekf.P
        lf = self.car.antenna_forward
        ll = self.car.antenna_left
        if self.ctl.nu_init:
            # the fix is of the antenna: step back along the lever arm
            psi = x[L.NU]
            e -= lf * math.cos(psi) - ll * math.sin(psi)
            n -= lf * math.sin(psi) + ll * math.cos(psi)
        x[L.X] = e
        x[L.Y] = n
        P[L.POS, :] = 0.0
        P[:, L.POS] = 0.0
        P[L.X, L.X] = P[L.Y, L.Y] = std * std
        self.ctl.pos_init = True
        self.ctl.odo_since_gnss = 0.0  # the wheels' path since a position the estimate took
        self.ctl.jump_suspect = False

    def _init_heading(self, nu: float, std: float) -> None:
        x = self.ekf.x
        P = self.ekf.P
        x[L.NU] = wrap_angle(nu)
        P[L.NU, :] = 0.0
        P[:, L.NU] = 0.0
        P[L.NU, L.NU] = std * std
        self.ctl.nu_init = True

    def _clamp(self) -> None:
        """Hold the parameters in their physical domain (``navd.estimator.model.clamp_state``)."""
        cfg = self.cfg
        self.k.clamp_state(self.ekf.x, self.car.nominal_radius, cfg.c_min, cfg.c_max, cfg.max_slip,
                           cfg.r_rel_min, cfg.r_rel_max)

    # ------------------------------------------------------------------ outputs
    def estimate(self) -> dict:
        """The current estimate as a dict with STATE_FIELDS (SI units, radians ENU)."""
        if self._deferred:
            self.flush()
        x = self.ekf.x
        P = self.ekf.P
        u = self._controls()
        d = self._derived
        self.k.derived(x, u, self._p, self._lever, P, d)
        af, ar, beta, rho, v, yaw, psi, var_psi, var_v, ant_x, ant_y = d.tolist()
        xs = x.tolist()
        rn = self.car.nominal_radius
        out = {
            "t": self.t if self.t is not None else math.nan,
            "x": xs[L.X],
            "y": xs[L.Y],
            "lat": math.nan,
            "lon": math.nan,
            "heading": psi,
            "course": xs[L.NU],
            "speed": v,
            "yaw_rate": yaw,
            "curvature": rho,
            "beta": beta,
            "R": xs[L.R] if not self.held[L.H_STALE] else self._learned_values()[0],
            "R_rel": (xs[L.R] if not self.held[L.H_STALE] else self._learned_values()[0]) / rn,
            "C_af": xs[L.CAF],
            "C_ar": xs[L.CAR],
            "F_yf": xs[L.FYF],
            "F_yr": xs[L.FYR],
            "alpha_f": af,
            "alpha_r": ar,
            "std_x": math.sqrt(max(float(P[L.X, L.X]), 0.0) + self._bias_var[0]),
            "std_y": math.sqrt(max(float(P[L.Y, L.Y]), 0.0) + self._bias_var[1]),
            "std_heading": math.sqrt(max(var_psi, 0.0)),
            "std_speed": math.sqrt(max(var_v, 0.0)),
            "std_R": math.sqrt(max(float(P[L.R, L.R]), 0.0)),
            "antenna_x": ant_x,
            "antenna_y": ant_y,
            "antenna_lat": math.nan,
            "antenna_lon": math.nan,
            "delta": float(u[L.DELTA]),
            "omega": float(u[L.OMEGA]),
            "wheel_locked": bool(self.held[L.H_LOCKED]),
            "wheel_spin": bool(self.held[L.H_SPINNING]),
            "gnss_mode": 0,
            "alpha_f_gnss": math.nan,
            "alpha_r_gnss": math.nan,
        }
        c = self.ctl
        if out["t"] - c.slip_gnss_t <= self.alerts.config.slip_gnss_max_age_s:
            out["alpha_f_gnss"], out["alpha_r_gnss"] = c.alpha_f_gnss, c.alpha_r_gnss
        frame = self.frame
        if frame is not None:
            if frame is not self._frame_of_c:
                self._frame_of_c, self._frame_c = frame, self.k.vector(frame.consts.tolist())
            en, ll = self._en, self._latlon
            en[0], en[1], en[2], en[3] = xs[L.X], xs[L.Y], ant_x, ant_y
            self.k.latlon_of_enu(self._frame_c, en, ll)
            out["lat"], out["lon"], out["antenna_lat"], out["antenna_lon"] = ll if type(ll) is list else ll.tolist()
        return out

    def health(self) -> dict:
        """Facts the alerts and the status message need besides the state."""
        if self._deferred:
            self.flush()
        c = self.ctl
        t = self.t if self.t is not None else math.nan
        return {
            "gnss_seen": c.gnss_seen,
            "gnss_age_s": (t - c.last_fix_t) if c.gnss_seen else math.inf,
            "gnss_accepted_age_s": (t - c.last_gnss_t) if c.gnss_seen else math.inf,
            "gnss_gated_run": c.gnss_gated_run,
            "last_reset_t": self.last_reset_t,
            "position_initialised": c.pos_init,
            "heading_initialised": c.nu_init,
            "resets": self.ekf.counters.resets,
            "gate_rejections": self.ekf.counters.gated,
            "nonfinite_measurements": self.ekf.counters.nonfinite,
            "late_dropped": self.counters.late_dropped,
            "late_applied": self.counters.late_applied,
            "reinits": self.counters.reinits,
            "gnss_jump_suspect": c.jump_suspect,
            "gnss_jumps_suspected": self.counters.gnss_jumps_suspected,
            "gnss_relocations": self.counters.gnss_relocations,
            "gap_resets": self.counters.gap_resets,
            "time_outliers": self.counters.time_outliers,
            "time_steps": self.counters.time_steps,
            "inputs_stale": self._stale_inputs(),
        }

    def _stale_inputs(self) -> str:
        """Which control inputs no longer drive the model (``navd.estimator.control``'s stale inputs):
        "" when none, else "steer", "wheels" or "steer, wheels"."""
        st = int(self.held[L.H_STALE])
        return ", ".join(n for n, bit in (("steer", STALE_STEER), ("wheels", STALE_WHEELS)) if st & bit)

    def evaluate_alerts(self, est: dict | None = None) -> list[tuple[str, bool, int]]:
        """Update the alerts from an estimate (``estimate()`` if None); returns the changes."""
        if est is None:
            est = self.estimate()
        return self.alerts.update(est["t"], est, self.health())

    def learned(self) -> dict:
        """The parameters worth keeping across restarts."""
        self.flush()
        x = self.ekf.x
        r, caf, car = self._learned_values()
        return {"R": r, "C_af": caf, "C_ar": car}

    def _learned_values(self) -> tuple[float, float, float]:
        """R, C_af, C_ar as learned: while an input is stale, the values put aside when it went
        stale (``navd.estimator.control``: R then carries the speed between GNSS speeds)."""
        x, h = self.ekf.x, self.held
        st = int(h[L.H_STALE])
        r = float(h[L.H_STALE_R]) if st & STALE_WHEELS else float(x[L.R])
        if st & STALE_STEER:
            return r, float(h[L.H_STALE_CAF]), float(h[L.H_STALE_CAR])
        return r, float(x[L.CAF]), float(x[L.CAR])
