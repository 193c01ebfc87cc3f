"""The control step of the estimator core: what a steer angle or wheel speeds input does.

Such an input does not update the filter: it changes the held controls the model is driven
with (zero-order hold, the vector ``h``, ``navd.estimator.layout.H_*``) and the wheel-slip
state; the prediction to the next input's time runs with them. Pure functions over ``h`` and
the constants ``k`` (``K_*``), one source for both backends: ``navd.estimator.backends.jit``
binds ``predict_step`` and ``clamp_state`` to its own and compiles these with numba when it can.
A returned ``code`` packs what the caller counts: ``FLAG_*`` bits, and the recovery resets of
the prediction (``code >> RESETS_SHIFT``, each keeping the last good state with P inflated).
"""

from __future__ import annotations

import math

from navd.estimator.layout import (CAF, CAR, DELTA, FYF, FYR, H_DELTA, H_GNSS_ACC, H_GNSS_PREV, H_GNSS_PREV_T,
                                   H_GNSS_SPEED, H_GNSS_SPEED_T, H_GOOD_SPEED, H_GOOD_T, H_LOCKED, H_R_SAVED, H_REAR,
                                   H_REF_SPEED, H_RVAR_SAVED, H_SPINNING, H_STALE, H_STALE_CAF, H_STALE_CAFVAR,
                                   H_STALE_CAR, H_STALE_CARVAR, H_STALE_R, H_STALE_RVAR, H_STEER_T, H_WHEEL, H_WHEEL_T,
                                   K_C_MAX, K_C_MIN, K_GAP_VAR_FORCE, K_GAP_VAR_POS, K_LOCK_DECEL, K_LOCK_MIN_SPEED,
                                   K_LOCK_RATIO, K_MAX_GAP, K_MAX_SLIP, K_MAX_STEP, K_Q_ACC, K_Q_FORCE_STALE,
                                   K_R_REL_MAX, K_R_REL_MIN, K_RADIUS, K_RESET_INFLATION, K_SLIP_HANDLING,
                                   K_SPIN_MARGIN, K_SPIN_RATIO, K_STALE_S, N_HELD, N_K, N_STATE, NU, OMEGA, R, X, Y)

#: input kinds of apply_control (a history row's kind; other inputs are < 0)
STEER = 0
WHEELS = 1
#: bits of apply_control's code
FLAG_NONFINITE = 1  # the input's value was not finite (not applied)
FLAG_LOCK = 2  # a front-wheel lock began
FLAG_SPIN = 4  # a front-wheel spin began
FLAG_GAP = 8  # a gap longer than K_MAX_GAP: not predicted across, the state reset (gap_reset)
RESETS_SHIFT = 4
#: the counts apply_entries adds to its ``acc`` vector
ACC_NONFINITE = 0  # inputs whose value was not finite
ACC_LOCK = 1  # front-wheel locks begun
ACC_SPIN = 2  # front-wheel spins begun
ACC_RESETS = 3  # recovery resets of the prediction
ACC_RESET_T = 4  # the time of the last input whose prediction was reset
ACC_GAPS = 5  # gaps reset (FLAG_GAP)
ACC_GAP_T = 6  # the time of the last
N_ACC = 7
#: bits of h[H_STALE]
STALE_WHEELS = 1
STALE_STEER = 2
#: the slowest speed (m/s) R's random walk is scaled for while the wheels are stale
STALE_MIN_SPEED = 1.0
#: the largest position random walk (m per sqrt(s)) while no speed is measured at all
STALE_MAX_Q_POS = 50.0
#: the course's random walk (rad per sqrt(s)) while no speed is measured at all
STALE_Q_NU = 0.5

#: a GNSS speed younger than this (s) is evidence of the car's speed for the slip logic
GNSS_SPEED_FRESH_S = 0.5
#: the longest interval (s) between two fixes over which their change still gives a rate (of
#: the GNSS speed here, of a dual-antenna heading in ``navd.estimator.gnss_update``)
MAX_FIX_INTERVAL_S = 0.5


# --------------------------------------------------------------------------------------------
# The two vectors the kernels take besides (x, P), built once by the core (under CPython)


def initial_held() -> list[float]:
    """The held-control vector (``navd.estimator.layout.H_*``) before any input."""
    h = [0.0] * N_HELD
    h[H_REAR] = math.nan  # not measured
    h[H_GOOD_T] = -math.inf
    h[H_R_SAVED] = h[H_RVAR_SAVED] = math.nan
    h[H_GNSS_SPEED] = math.nan
    h[H_GNSS_SPEED_T] = -math.inf
    h[H_WHEEL_T] = h[H_STEER_T] = math.nan  # set at the first input: from then on, stale is judged
    h[H_STALE_R] = h[H_STALE_RVAR] = math.nan
    h[H_STALE_CAF] = h[H_STALE_CAFVAR] = h[H_STALE_CAR] = h[H_STALE_CARVAR] = math.nan
    h[H_GNSS_PREV] = math.nan
    h[H_GNSS_PREV_T] = -math.inf
    return h


def constants(car, cfg, reset_inflation: float) -> list[float]:
    """The control step's constants (``K_*``) from the car (``CarModel``), the filter's tuning
    (``FilterConfig``) and the filter's reset inflation."""
    k = [0.0] * N_K
    k[K_MAX_STEP] = cfg.max_step_s
    k[K_RADIUS] = car.nominal_radius
    k[K_LOCK_RATIO] = cfg.lock_ratio
    k[K_LOCK_DECEL] = cfg.lock_max_decel
    k[K_LOCK_MIN_SPEED] = cfg.lock_min_speed
    k[K_SPIN_RATIO] = cfg.spin_ratio
    k[K_SPIN_MARGIN] = cfg.spin_margin
    k[K_SLIP_HANDLING] = 1.0 if cfg.slip_handling else 0.0
    k[K_C_MIN] = cfg.c_min
    k[K_C_MAX] = cfg.c_max
    k[K_MAX_SLIP] = cfg.max_slip
    k[K_R_REL_MIN] = cfg.r_rel_min
    k[K_R_REL_MAX] = cfg.r_rel_max
    k[K_RESET_INFLATION] = reset_inflation
    k[K_MAX_GAP] = cfg.max_gap_s
    k[K_STALE_S] = cfg.control_stale_s
    k[K_Q_ACC] = cfg.q_acc_stale
    k[K_Q_FORCE_STALE] = cfg.q_force_stale
    k[K_GAP_VAR_POS] = cfg.init_std_pos**2
    k[K_GAP_VAR_FORCE] = cfg.init_std_force**2
    return [float(v) for v in k]


# --------------------------------------------------------------------------------------------
# The controls the model is driven with


def rear_rolling(h, k):
    """During a front lock: do the rear wheels still roll (and so measure the speed)?"""
    rear = h[H_REAR]
    return math.isfinite(rear) and rear >= k[K_LOCK_RATIO] * h[H_REF_SPEED]


def controls(h, k, u):
    """The model's controls from the held state: during a lock the wheel's omega says nothing
    of the speed, so the rear wheels (still rolling) or the reference speed drive the model;
    while the front spins, the free-rolling rear wheels do."""
    u[DELTA] = h[H_DELTA]
    if h[H_LOCKED] != 0.0:
        v = h[H_REAR] if rear_rolling(h, k) else h[H_REF_SPEED]
    elif h[H_SPINNING] != 0.0:
        v = h[H_REAR]
    else:
        v = h[H_WHEEL]
    u[OMEGA] = v / k[K_RADIUS]


# --------------------------------------------------------------------------------------------
# The prediction to an input's time: fresh, stale, or across a gap


def _step(x, P, h, k, u, dt, p, q, F, x_tmp, P_tmp):
    """One prediction step of dt with the held controls. It computes into scratch, so (x, P)
    stay the last good state unless the step is usable; returns 1 for a recovery reset (P
    inflated by k[K_RESET_INFLATION]), else 0."""
    controls(h, k, u)
    if predict_step(x, P, u, dt, p, q, F, x_tmp, P_tmp):  # noqa: F821 - bound by navd.estimator.backends.jit
        x[:] = x_tmp
        P[:, :] = P_tmp
        return 0
    P *= k[K_RESET_INFLATION]
    return 1


def predict_to(x, P, h, t0, t, p, qdiag, qdiag_lock, k, u, F, x_tmp, P_tmp):
    """Predict (x, P) in place from t0 to t (nothing when t <= t0) in steps of at most
    k[K_MAX_STEP] with the held controls; a gap over k[K_MAX_GAP] is reset instead
    (``gap_reset``), a stale input hands over to ``predict_stale``. Returns the code."""
    dt_total = t - t0
    if dt_total <= 0.0:
        return 0
    if dt_total > k[K_MAX_GAP]:
        # O(1) in the gap: integrating 1e6 s in 50 ms steps took 28 s and meant nothing
        gap_reset(x, P, h, k)
        return FLAG_GAP
    lim = k[K_STALE_S]
    # False while the times are NaN; a lock-up has its own reference speed for the wheels
    if (t - h[H_WHEEL_T] > lim and h[H_LOCKED] == 0.0) or t - h[H_STEER_T] > lim:
        return predict_stale(x, P, h, t0, t, p, qdiag, qdiag_lock, k, u, F, x_tmp, P_tmp)
    n = max(1, math.ceil(dt_total / k[K_MAX_STEP] - 1e-9))
    dt = dt_total / n
    blind = h[H_LOCKED] != 0.0 and not rear_rolling(h, k)
    # no wheel tells the speed in a blind lock-up: let R carry what the fixes say
    q = qdiag_lock if blind else qdiag
    resets = 0
    for _ in range(n):
        if blind:
            # the reference speed of a slide decays at most at lock_max_decel
            ref = h[H_REF_SPEED] - k[K_LOCK_DECEL] * dt
            h[H_REF_SPEED] = ref if ref > 0.0 else 0.0
        resets += _step(x, P, h, k, u, dt, p, q, F, x_tmp, P_tmp)
    return resets << RESETS_SHIFT


def predict_stale(x, P, h, t0, t, p, qdiag, qdiag_lock, k, u, F, x_tmp, P_tmp):
    # long: one compiled pass over the steps, the speed's source chosen per step; a helper it
    # called would need its own name bound by navd.estimator.backends.jit
    """predict_to while the wheel speeds or the steer angle are older than k[K_STALE_S]: a
    stopped input must not pin the model to its last value (the car accelerates while a held
    wheel speed says 3.9 m/s, and the fixes that disagree are gated). Stale wheels: the speed is
    a fresh GNSS speed carried on at its rate, else the last one with R a random walk of a
    plausible acceleration k[K_Q_ACC] (the position fixes then carry the speed). A stale steer:
    the tyre forces random-walk (k[K_Q_FORCE_STALE]) instead of relaxing towards its
    equilibrium. What the model learns is put aside meanwhile (``_stale_begin``)."""
    lim = k[K_STALE_S]
    wheels_stale = t - h[H_WHEEL_T] > lim and h[H_LOCKED] == 0.0
    steer_stale = t - h[H_STEER_T] > lim
    _stale_begin(x, P, h, wheels_stale, steer_stale)
    blind = h[H_LOCKED] != 0.0 and not rear_rolling(h, k)  # as predict_to
    q = qdiag_lock.copy() if blind else qdiag.copy()
    pp = p.copy()
    if steer_stale:
        pp[3] = 0.0  # no relaxation towards the equilibrium of a steer angle no longer known
        q[FYF] = k[K_Q_FORCE_STALE] * k[K_Q_FORCE_STALE]
        q[FYR] = q[FYF]
        q[CAF] = 0.0
        q[CAR] = 0.0
    dt_total = t - t0
    n = max(1, math.ceil(dt_total / k[K_MAX_STEP] - 1e-9))
    dt = dt_total / n
    resets = 0
    tk = t0
    for _ in range(n):
        tk += dt
        if blind:
            ref = h[H_REF_SPEED] - k[K_LOCK_DECEL] * dt
            h[H_REF_SPEED] = ref if ref > 0.0 else 0.0
        if wheels_stale:
            if _fresh_gnss_speed(h, tk):
                # the receiver's speed drives the model, carried on at its rate since the
                # fix (a stop at 10 m/s^2 changes it by 1 m/s between two 10 Hz fixes),
                # whatever R took in meanwhile
                tg = h[H_GNSS_SPEED_T]
                if tg != h[H_GNSS_PREV_T]:
                    dtg = tg - h[H_GNSS_PREV_T]
                    h[H_GNSS_ACC] = (h[H_GNSS_SPEED] - h[H_GNSS_PREV]) / dtg if 0.0 < dtg <= MAX_FIX_INTERVAL_S else 0.0
                    h[H_GNSS_PREV] = h[H_GNSS_SPEED]
                    h[H_GNSS_PREV_T] = tg
                    # a new speed measured: what R carried of the speed since the last one is
                    # superseded; R back to its value and variance put aside (it stays bounded)
                    x[R] = h[H_STALE_R]
                    _forget(P, R, h[H_STALE_RVAR])
                v = h[H_GNSS_SPEED] + h[H_GNSS_ACC] * (tk - tg)
                h[H_WHEEL] = (v if v > 0.0 else 0.0) * k[K_RADIUS] / x[R]
                q[X] = qdiag[X]
                q[Y] = qdiag[Y]
                q[NU] = qdiag[NU]
            else:
                # no speed measured since `age`: R's range cannot carry a speed far from the
                # held one (nor any from a held zero), so the position itself random-walks as
                # the double integral of the acceleration's would: q_pos(age) = q_acc * age,
                # whose variance grows as q_acc^2 age^3 / 3 (bounded: a fix bounds it again)
                last = h[H_GNSS_SPEED_T] if h[H_GNSS_SPEED_T] > h[H_WHEEL_T] else h[H_WHEEL_T]
                qa = k[K_Q_ACC] * (tk - last)
                qa = qa if qa < STALE_MAX_Q_POS else STALE_MAX_Q_POS
                q[X] = qdiag[X] + qa * qa
                q[Y] = qdiag[Y] + qa * qa
                # and a model without a speed turns no more than its course's random walk:
                # the course then random-walks as a plausible yaw rate would move it
                q[NU] = qdiag[NU] + STALE_Q_NU * STALE_Q_NU
            # the speed between two measurements: R (so the speed) a random walk of a
            # plausible acceleration, which the position fixes correct
            v = h[H_WHEEL] * x[R] / k[K_RADIUS]
            sr = k[K_Q_ACC] * x[R] / (v if v > STALE_MIN_SPEED else STALE_MIN_SPEED)
            q[R] = sr * sr
        resets += _step(x, P, h, k, u, dt, pp, q, F, x_tmp, P_tmp)
    return resets << RESETS_SHIFT


def _fresh_gnss_speed(h, t):
    """Is there a GNSS speed younger than GNSS_SPEED_FRESH_S at time t?"""
    return t - h[H_GNSS_SPEED_T] < GNSS_SPEED_FRESH_S and math.isfinite(h[H_GNSS_SPEED])


def gap_reset(x, P, h, k):
    """The state after a gap longer than k[K_MAX_GAP], as after a long outage: the position
    and the heading unknown until the next fixes (variances as at the start), the tyre
    forces zero and unknown; R and the stiffnesses, which a gap does not change, kept with
    their variances and covariance."""
    _end_slip(x, P, h)
    x[FYF] = 0.0
    x[FYR] = 0.0
    _forget(P, X, k[K_GAP_VAR_POS])
    _forget(P, Y, k[K_GAP_VAR_POS])
    _forget(P, NU, math.pi * math.pi)
    _forget(P, FYF, k[K_GAP_VAR_FORCE])
    _forget(P, FYR, k[K_GAP_VAR_FORCE])


def _forget(P, i, var):
    """Row and column i of P zeroed, var on the diagonal: state i known only by var."""
    for j in range(N_STATE):
        P[i, j] = 0.0
        P[j, i] = 0.0
    P[i, i] = var


def _end_slip(x, P, h):
    """End a lock or spin without a wheel to say so: R back to what it was before it."""
    if h[H_LOCKED] != 0.0 or h[H_SPINNING] != 0.0:
        x[R] = h[H_R_SAVED]
        _forget(P, R, h[H_RVAR_SAVED])
        h[H_LOCKED] = 0.0
        h[H_SPINNING] = 0.0


def _stale_begin(x, P, h, wheels_stale, steer_stale):
    """Put aside what the stale inputs would otherwise teach the model (restored by
    _stale_end): R for the wheels, the stiffnesses for the steer."""
    st = int(h[H_STALE])
    if wheels_stale and not st & STALE_WHEELS:
        _end_slip(x, P, h)
        h[H_STALE_R] = x[R]
        h[H_STALE_RVAR] = P[R, R]
        st |= STALE_WHEELS
    if steer_stale and not st & STALE_STEER:
        h[H_STALE_CAF] = x[CAF]
        h[H_STALE_CAFVAR] = P[CAF, CAF]
        h[H_STALE_CAR] = x[CAR]
        h[H_STALE_CARVAR] = P[CAR, CAR]
        st |= STALE_STEER
    h[H_STALE] = st


def _stale_end(x, P, h, bit):
    """An input is back: what was put aside when it went stale is restored (with its variance;
    the covariances the held value built are dropped)."""
    st = int(h[H_STALE])
    if not st & bit:
        return
    if bit == STALE_WHEELS:
        x[R] = h[H_STALE_R]
        _forget(P, R, h[H_STALE_RVAR])
    else:
        x[CAF] = h[H_STALE_CAF]
        _forget(P, CAF, h[H_STALE_CAFVAR])
        x[CAR] = h[H_STALE_CAR]
        _forget(P, CAR, h[H_STALE_CARVAR])
    h[H_STALE] = st & ~bit


# --------------------------------------------------------------------------------------------
# An input: a steer angle or wheel speeds, one at a time or a run of history rows


def wheels(x, P, h, t, front, rear, k):
    # long: the lock and spin decisions read one reference speed and share their begin/end
    # bookkeeping; one compiled function, as predict_stale
    """Take the wheel speeds (m/s at nominal radius: front mean, rear mean or NaN) at time t
    into the held state; detect a front lock or spin. Returns FLAG_* bits.

    A locked front wheel stops turning while the car slides on, so omega says the car stopped
    (the paper sees R rise to an absurd value). A lock is the front speed collapsing below
    lock_ratio of a reference (the rear wheels, a fresh GNSS speed, or the pre-lock speed
    decaying at lock_max_decel); a spin is the driven front faster than the rolling rear. While
    either lasts, ``controls`` drives the model with the reference; at its end R and its
    variance return to their values before it: what R took in says nothing about the tyre."""
    if not math.isfinite(front):
        return FLAG_NONFINITE
    h[H_WHEEL_T] = t
    if h[H_STALE] != 0.0:
        _stale_end(x, P, h, STALE_WHEELS)
    flags = 0
    h[H_WHEEL] = front
    h[H_REAR] = rear
    locked = h[H_LOCKED] != 0.0
    spinning = h[H_SPINNING] != 0.0
    gnss_fresh = _fresh_gnss_speed(h, t)
    # the reference speed: the best evidence of how fast the car really moves, the largest of
    # the rear wheels, a fresh GNSS speed, and the pre-lock speed decayed since (or, while
    # locked, the reference itself); taken in that order, as max() of them would
    if locked:
        ref = h[H_REF_SPEED]
    else:
        since = t - h[H_GOOD_T]
        ref = h[H_GOOD_SPEED] - k[K_LOCK_DECEL] * (since if since > 0.0 else 0.0)
    if gnss_fresh:
        g = h[H_GNSS_SPEED]
        if not g < ref:
            ref = g
    if math.isfinite(rear) and not rear < ref:
        ref = rear
    handling = k[K_SLIP_HANDLING] != 0.0
    lock_ratio = k[K_LOCK_RATIO]
    locked_now = handling and ref > k[K_LOCK_MIN_SPEED] and front < lock_ratio * ref
    # a driven front wheel spinning on a slippery road says the car is faster than it is;
    # the free-rolling rear wheels say how fast it really goes
    spinning_now = (handling and not locked_now and math.isfinite(rear) and rear >= 0.0
                    and front > k[K_SPIN_RATIO] * rear + k[K_SPIN_MARGIN])
    if spinning_now:
        # front faster than rear: the driven front spins, or the undriven rear is braked to a
        # slide (a handbrake turn). A fresh GNSS speed says which; without one, a rear wheel
        # collapsing below lock_ratio of the front is a locked rear.
        if gnss_fresh:
            g = h[H_GNSS_SPEED]
            spinning_now = abs(front - g) > abs(rear - g)
        else:
            spinning_now = rear >= lock_ratio * front
    was_slipping = locked or spinning
    if locked_now and not locked:
        h[H_REF_SPEED] = ref
        flags |= FLAG_LOCK
    elif locked and locked_now:
        if math.isfinite(rear) and rear >= lock_ratio * h[H_REF_SPEED]:
            h[H_REF_SPEED] = rear  # the rear wheels still roll: they are the reference
        elif gnss_fresh:
            h[H_REF_SPEED] = h[H_GNSS_SPEED]  # no wheel rolls: the receiver's speed is the best
        # else: the reference decays at lock_max_decel in the prediction
    if spinning_now and not spinning:
        flags |= FLAG_SPIN
    h[H_LOCKED] = 1.0 if locked_now else 0.0
    h[H_SPINNING] = 1.0 if spinning_now else 0.0
    slipping = locked_now or spinning_now
    if slipping and not was_slipping:
        h[H_R_SAVED] = x[R]
        h[H_RVAR_SAVED] = P[R, R]
    elif was_slipping and not slipping:
        # the radius learned before the slip is the tyre's; what R took in since is not
        x[R] = h[H_R_SAVED]
        P[R, :] = 0.0
        P[:, R] = 0.0
        P[R, R] = h[H_RVAR_SAVED]
    if not slipping:
        # the speed the model predicts from the wheels, kept as evidence for a later lock
        h[H_GOOD_SPEED] = front * x[R] / k[K_RADIUS]
        h[H_GOOD_T] = t
    return flags


def apply_control(x, P, h, kind, t0, t, a, b, p, qdiag, qdiag_lock, k, u, F, x_tmp, P_tmp):
    """One control input at time t, the filter being at t0: predict, take it (kind STEER:
    a = delta; WHEELS: a = front, b = rear), clamp. Returns the code."""
    code = predict_to(x, P, h, t0, t, p, qdiag, qdiag_lock, k, u, F, x_tmp, P_tmp)
    flags = 0
    if kind == STEER:
        if math.isfinite(a):
            h[H_DELTA] = a
            h[H_STEER_T] = t
            if h[H_STALE] != 0.0:
                _stale_end(x, P, h, STALE_STEER)
        else:
            flags = FLAG_NONFINITE
    else:
        flags = wheels(x, P, h, t, a, b, k)
    clamp_state(x, k[K_RADIUS], k[K_C_MIN], k[K_C_MAX], k[K_MAX_SLIP], k[K_R_REL_MIN],  # noqa: F821
                k[K_R_REL_MAX])
    return flags | code


def apply_entries(x, P, h, t0, kinds, ts, avals, bvals, lo, hi, X, PP, HH, TB, acc, p, qdiag, qdiag_lock, k, u,
                  F, x_tmp, P_tmp):
    # 23 arguments: a compiled kernel (and an AOT export, backends/aot.py ARGS) takes flat
    # arrays, not objects; the names are those of the core's call in Estimator._apply_rows
    """Rows lo..hi-1 of the core's history (``kinds``, ``ts``, ``avals``, ``bvals``: each input's
    kind, time of validity and values), the filter being at t0: for each control input, write
    the state before it into its row (``X``, ``PP``, ``HH``, ``TB``: x, P, h, the filter's time),
    then apply it as apply_control does. Stops before the first row that is not a control
    (kind < 0). Adds what the inputs' codes report to ``acc`` (``ACC_*``). Returns (the row it
    stopped at, the filter's time then, whether anything was added to acc). One call for a run
    of controls: a call per input cost ~18 us in dispatch and bookkeeping, and a late GNSS fix
    re-applies ~30 of them."""
    t_cur = t0
    counted = False
    i = lo
    while i < hi:
        kind = kinds[i]
        if kind < 0:
            break
        X[i, :] = x
        PP[i, :, :] = P
        HH[i][:] = h
        TB[i] = t_cur
        t = ts[i]
        code = apply_control(x, P, h, kind, t_cur, t, avals[i], bvals[i], p, qdiag, qdiag_lock, k, u, F, x_tmp,
                             P_tmp)
        if t > t_cur:
            t_cur = t
        if code != 0:
            counted = True
            if code & FLAG_NONFINITE:
                acc[ACC_NONFINITE] += 1.0
            if code & FLAG_LOCK:
                acc[ACC_LOCK] += 1.0
            if code & FLAG_SPIN:
                acc[ACC_SPIN] += 1.0
            resets = code >> RESETS_SHIFT
            if resets > 0:
                acc[ACC_RESETS] += resets
                acc[ACC_RESET_T] = t
            if code & FLAG_GAP:
                acc[ACC_GAPS] += 1.0
                acc[ACC_GAP_T] = t
        i += 1
    return i, t_cur, counted
