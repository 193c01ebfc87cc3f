"""The control step of the estimator core: pure functions over the held-control vector.

A steer angle or wheel speeds input does not update the filter: it changes the controls the
model is driven with (zero-order hold) and the wheel-slip state (``navd.core``'s docstring
tells the lock and spin handling). These functions are that step:

    controls(h, k, u)               u (delta, omega) from the held controls
    rear_rolling(h, k) -> bool      during a front lock, do the rear wheels still roll?
    predict_to(x, P, h, t0, t, p, qdiag, qdiag_lock, k, u, F, x_tmp, P_tmp) -> resets
                                    predict (x, P) from t0 to t in steps of at most
                                    k[K_MAX_STEP] with the held controls, in place
    wheels(x, P, h, t, front, rear, k) -> flags
                                    take a wheel speeds input into the held state
    apply_control(x, P, h, kind, t0, t, a, b, p, qdiag, qdiag_lock, k, u, F, x_tmp, P_tmp) -> code
                                    predict_to, then a steer angle (kind STEER: a = delta) or
                                    wheel speeds (kind WHEELS: a = front, b = rear), then
                                    clamp_state: the whole ``Estimator._apply`` of one input
    apply_entries(x, P, h, t0, kinds, ts, avals, bvals, lo, hi, X, PP, HH, TB, acc, p, qdiag,
                  qdiag_lock, k, u, F, x_tmp, P_tmp) -> (stop, t, counted)
                                    the control inputs of rows lo.. of the core's history
                                    (``navd.core._History``), each recorded (the state before
                                    it) and applied, up to the first that is not a control

``h`` is the held vector (``navd.layout.H_*``), ``k`` the step's constants (``K_*``). The
returned ``code`` packs what the caller counts: ``FLAG_*`` bits, and the number of recovery
resets (``code >> RESETS_SHIFT``) of the prediction, which on a failed step keeps the last
good state with ``P *= k[K_RESET_INFLATION]`` as ``ExtendedKalmanFilter.reset`` does.

As with ``navd.model``, there is one source for both backends: ``navd.kernels`` binds
``predict_step`` and ``clamp_state`` to its own (numpy or compiled) and compiles these with
numba when it can. An input applied here costs ~5 us compiled against ~45 us as Python
methods, and a late GNSS fix re-applies ~30 of them (the rewind of ``navd.core``): one call of
``apply_entries`` does them all, where a call per input cost ~18 us each in dispatch and
bookkeeping.
"""

from __future__ import annotations

import math

from .layout import (DELTA, H_DELTA, H_GNSS_SPEED, H_GNSS_SPEED_T, H_GOOD_SPEED, H_GOOD_T, H_LOCKED, H_REAR,
                     H_REF_SPEED, H_R_SAVED, H_RVAR_SAVED, H_SPINNING, H_WHEEL, K_C_MAX, K_C_MIN, K_LOCK_DECEL,
                     K_LOCK_MIN_SPEED, K_LOCK_RATIO, K_MAX_SLIP, K_MAX_STEP, K_R_REL_MAX, K_R_REL_MIN, K_RADIUS,
                     K_RESET_INFLATION, K_SLIP_HANDLING, K_SPIN_MARGIN, K_SPIN_RATIO, OMEGA, R)

#: input kinds of apply_control
STEER = 0
WHEELS = 1
#: bits of apply_control's code
FLAG_NONFINITE = 1  # the input's value was not finite (not applied)
FLAG_LOCK = 2  # a front-wheel lock began
FLAG_SPIN = 4  # a front-wheel spin began
RESETS_SHIFT = 3
#: the counts apply_entries adds to its ``acc`` vector
ACC_NONFINITE = 0  # inputs whose value was not finite
ACC_LOCK = 1  # front-wheel locks begun
ACC_SPIN = 2  # front-wheel spins begun
ACC_RESETS = 3  # recovery resets of the prediction
ACC_RESET_T = 4  # the time of the last input whose prediction was reset
N_ACC = 5

#: a GNSS speed younger than this (s) is evidence of the car's speed for the slip logic
GNSS_SPEED_FRESH_S = 0.5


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


def predict_to(x, P, h, t0, t, p, qdiag, qdiag_lock, k, u, F, x_tmp, P_tmp):
    """Predict (x, P) in place from t0 to t (nothing when t <= t0); returns the recovery resets."""
    dt_total = t - t0
    if dt_total <= 0.0:
        return 0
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
        controls(h, k, u)
        # the step computes into scratch: (x, P) stay the last good state unless it is usable
        if predict_step(x, P, u, dt, p, q, F, x_tmp, P_tmp):  # noqa: F821 - bound by navd.kernels
            x[:] = x_tmp
            P[:, :] = P_tmp
        else:
            resets += 1
            P *= k[K_RESET_INFLATION]
    return resets


def _fresh_gnss_speed(h, t):
    return t - h[H_GNSS_SPEED_T] < GNSS_SPEED_FRESH_S and math.isfinite(h[H_GNSS_SPEED])


def wheels(x, P, h, t, front, rear, k):
    """Take the wheel speeds (m/s at nominal radius: front mean, rear mean or NaN) at time t
    into the held state; detect a front lock or spin. Returns FLAG_* bits."""
    if not math.isfinite(front):
        return FLAG_NONFINITE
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
    """One control input at time t, the filter being at t0: predict, take it, clamp."""
    resets = predict_to(x, P, h, t0, t, p, qdiag, qdiag_lock, k, u, F, x_tmp, P_tmp)
    flags = 0
    if kind == STEER:
        if math.isfinite(a):
            h[H_DELTA] = a
        else:
            flags = FLAG_NONFINITE
    else:
        flags = wheels(x, P, h, t, a, b, k)
    clamp_state(x, k[K_RADIUS], k[K_C_MIN], k[K_C_MAX], k[K_MAX_SLIP], k[K_R_REL_MIN],  # noqa: F821
                k[K_R_REL_MAX])
    return flags | (resets << RESETS_SHIFT)


def apply_entries(x, P, h, t0, kinds, ts, avals, bvals, lo, hi, X, PP, HH, TB, acc, p, qdiag, qdiag_lock, k, u,
                  F, x_tmp, P_tmp):
    """Rows lo..hi-1 of the core's history (``kinds``, ``ts``, ``avals``, ``bvals``: each input's
    kind, time of validity and values), the filter being at t0: for each control input, write
    the state before it into its row (``X``, ``PP``, ``HH``, ``TB``: x, P, h, the filter's time),
    then apply it as apply_control does. Stops before the first row that is not a control
    (kind < 0). Adds what the inputs' codes report to ``acc`` (``ACC_*``). Returns (the row it
    stopped at, the filter's time then, whether anything was added to acc)."""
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
        i += 1
    return i, t_cur, counted
