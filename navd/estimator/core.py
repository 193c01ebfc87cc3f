"""The estimator core: timestamped inputs in, state, covariance and alerts out. No I/O.

The daemon, the replay and the tests all drive ``Estimator``, so replay is the daemon minus the
sockets. Every input is applied at its time of validity (``process``): in order, now; late
within ``history_s``, through a rewind of the input history (``navd.estimator.history``);
older, dropped and counted. A steer angle or wheel speeds go through the compiled control step
(``navd.estimator.control``: the prediction with the held controls, wheel lock and spin, stale
inputs); a GNSS fix (``navd.estimator.gnss_update``) or a pose updates the filter through its
gate. What the core reports: ``navd.estimator.outputs``.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from navd.estimator import layout as L
from navd.estimator.alerts import AlertConfig, AlertEngine
from navd.estimator.control import (ACC_GAP_T, ACC_GAPS, ACC_LOCK, ACC_NONFINITE, ACC_RESET_T, ACC_RESETS, ACC_SPIN,
                                    FLAG_GAP, N_ACC, RESETS_SHIFT, constants, initial_held)
from navd.estimator.ekf import ExtendedKalmanFilter, UpdateResult
from navd.estimator.gnss_update import GnssState, GnssUpdate
from navd.estimator.history import CONTROL_TYPES, OTHER, History, row_of
from navd.estimator.inputs import GnssFix, PoseObservation
from navd.estimator.model import DERIVED, VehicleParams
from navd.estimator.outputs import STATE_FIELDS, CoreCounters, Outputs
from navd.estimator.settings import CarModel, FilterConfig
from navd.errors import EstimatorError

#: what callers import from here (the core's public face, whichever module defines it)
__all__ = ["STATE_FIELDS", "CarModel", "CoreCounters", "Estimator", "FilterConfig"]


def initial_state(car: CarModel, cfg: FilterConfig, learned: dict) -> tuple[np.ndarray, np.ndarray]:
    """(x0, P0) before any input: R and the stiffnesses as learned (else nominal), the rest
    zero; the heading unknown (std pi) until observed."""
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
    return x0, np.diag(sd**2)


class Estimator(GnssUpdate, Outputs):
    """The navd estimator core::

        est = Estimator(car, FilterConfig(), AlertConfig(), frame=LocalFrame(lat0, lon0))
        for inp in inputs:            # SteerAngle, WheelSpeeds, GnssFix, PoseObservation
            est.process(inp)
        state = est.estimate()        # dict with STATE_FIELDS
        changes = est.evaluate_alerts(state)

    ``frame`` (a ``navd.estimator.geo.LocalFrame``) converts fixes to the local ENU plane; if
    None, the first good fix becomes the origin (read it back from ``est.frame`` to persist it).
    """

    def __init__(self, car: CarModel, config: FilterConfig | None = None, alerts: AlertConfig | None = None,
                 *, frame=None, learned: dict | None = None):
        self.car = car
        self.cfg = cfg = config or FilterConfig()
        self.params = VehicleParams(car.a, car.b, car.mass, cfg.relax)
        self._p = self.params.as_array()
        self._lever = np.array([car.antenna_forward, car.antenna_left])
        self.frame = frame
        x0, P0 = initial_state(car, cfg, learned or {})
        self.ekf = ExtendedKalmanFilter(x0, P0, kernels=cfg.backend)
        self.k = self.ekf.k
        self.alerts = AlertEngine(alerts or AlertConfig(), float(x0[L.CAF]), float(x0[L.CAR]))
        self.t: float | None = None
        self.ctl = GnssState()
        # the held controls and wheel-slip state, and the control step's constants
        self.held = self.k.vector(initial_held())
        self._k = self.k.vector(constants(car, cfg, self.ekf.reset_inflation))
        # process noise spectral densities (per second): Q = diag(qdiag) * dt
        self._qdiag = np.array([cfg.q_pos, cfg.q_pos, cfg.q_nu, cfg.q_r, cfg.q_force, cfg.q_force, cfg.q_c, cfg.q_c]) ** 2
        self._qdiag_lock = self._qdiag.copy()
        self._qdiag_lock[L.R] = cfg.q_r_lock**2
        self.counters = CoreCounters()
        self.last_reset_t = -math.inf
        self._resets_seen = 0
        self.history = History(self.k.vector)
        # the counts of a run of control inputs (navd.estimator.control.ACC_*), and the GnssState
        # snapshot the history's rows share while ctl does not change (None: take a new one)
        self._acc = self.k.vector([0.0] * N_ACC)
        self._ctl_snap: GnssState | None = None
        # the receiver's correlated error (east, north variances) a position that follows the
        # fixes carries (GnssUpdate._take_bias)
        self._bias_var = (0.0, 0.0)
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
        self._alloc_scratch()

    def _alloc_scratch(self) -> None:
        """The scratch buffers of the kernels' calls: fixed shapes, allocated once."""
        self._F = np.empty((L.N_STATE, L.N_STATE))
        self._u = np.zeros(L.N_CONTROL)
        self._derived = np.empty(len(DERIVED))
        # lat/lon of the position and the antenna: (x, y, antenna x, y) in, (lat, lon) x2 out,
        # with the constants of the frame they were taken for (``Outputs._latlon_into``)
        self._en = self.k.vector([0.0] * 4)
        self._latlon = self.k.vector([0.0] * 4)
        self._frame_of_c = None
        self._frame_c = None
        self._z_pose = np.empty(3)
        self._H = {m: np.empty((m, L.N_STATE)) for m in (1, 2, 3)}
        self._R = {m: np.zeros((m, m)) for m in (1, 2, 3)}  # see _noise

    # ------------------------------------------------------------------ inputs
    def process(self, inp) -> None:
        """Apply one timestamped input (SteerAngle, WheelSpeeds, GnssFix, PoseObservation) at its
        own time of validity: a late one is never applied as if it were current."""
        t = float(inp.t)
        if not math.isfinite(t):
            self.counters.nonfinite_inputs += 1
            return
        self.counters.inputs += 1
        # 1. a stamp max_gap_s or more from the others' waits for the next input's word
        t_in = self._t_in
        if t > t_in + self._max_gap or t < t_in - self._max_gap:  # False before the first input
            if not self._time_jump(inp, t):
                return
        elif not t < t_in:
            self._t_in = t
        # 2. deferred controls wait while in-order controls come; anything else applies them
        if self._deferred:
            if t >= self._deferred_t and type(inp) in CONTROL_TYPES:
                self._defer(inp, t)
                return
            self.flush()
        # 3. in order: applied now (a control deferred, with defer_controls)
        if self.t is None or t >= self.t:
            if self.defer_controls and type(inp) in CONTROL_TYPES:
                self._defer(inp, t)
                return
            self._record_and_apply(inp)
            self._trim_history()
            return
        # 4. late: within history_s applied at its own time through a rewind, else dropped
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
            self.history.clear()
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
        self.history.push(inp, *row_of(inp), t)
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
        """An in-order input into the history, applied now."""
        t = float(inp.t)
        if self.t is None:
            self.t = t
            self.held[L.H_WHEEL_T] = self.held[L.H_STEER_T] = t
        self._apply_rows(self.history.push(inp, *row_of(inp), t))

    def _rewind_and_apply(self, inp) -> None:
        """A late input: the filter back to the row before it, then it and every later row."""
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
        self._apply_rows(h.insert(i, inp, *row_of(inp), t))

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
            # a run of control inputs: predicted to and applied in one call of the control step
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
        self._predict_to(t)  # with the held controls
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
        """A direct observation of the pose (the paper's experiments); the first sets it."""
        if not (math.isfinite(obs.x) and math.isfinite(obs.y) and math.isfinite(obs.psi)):
            self.ekf.counters.nonfinite += 1
            return
        c = self.ctl
        if not c.pos_init:
            self._init_position(obs.x, obs.y, obs.std_xy, obs.t)
            self._init_heading(obs.psi, obs.std_psi)
            return
        z = self._z_pose
        H = self._H[3]
        hx = np.empty(3)
        self.k.h_pose(self.ekf.x, self._controls(), self._p, hx, H)
        z[0] = obs.x
        z[1] = obs.y
        z[2] = obs.psi
        Rm = self._noise(obs.std_xy**2, obs.std_xy**2, obs.std_psi**2)
        self._update("pose", obs.t, z, hx, H, Rm, angles=(2,), gate=self.cfg.gate_pose)

    def _noise(self, *variances: float) -> np.ndarray:
        """The measurement noise diag(variances), in the scratch matrix of its size: an update
        reads it and keeps nothing of it, and np.diag cost 2 us (its off-diagonal stays 0)."""
        Rm = self._R[len(variances)]
        for i, v in enumerate(variances):
            Rm[i, i] = v
        return Rm

    def _update(self, kind, t, z, hx, H, Rm, *, angles=(), gate: float) -> UpdateResult:
        """One gated update of the filter, its diagnostics kept for the caller (``diagnostics``)."""
        res = self.ekf.update(kind, t, z, hx, H, Rm, angles=angles, gate_prob=gate)
        self.diagnostics.append(res)
        return res

    def _clamp(self) -> None:
        """Hold the parameters in their physical domain (``navd.estimator.model.clamp_state``)."""
        cfg = self.cfg
        self.k.clamp_state(self.ekf.x, self.car.nominal_radius, cfg.c_min, cfg.c_max, cfg.max_slip,
                           cfg.r_rel_min, cfg.r_rel_max)
