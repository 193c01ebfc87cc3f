"""The estimator's numba backend: the model's and the control step's own functions compiled,
bound to their compiled siblings (one source for every backend), and the covariance algebra
as loops. ``compile_kernels`` gives the dispatchers ``select`` puts in its table and ``aot``
compiles ahead of time."""

from __future__ import annotations

import math
import types
from typing import Callable

import numpy as np

from navd.estimator.backends import compiled
from navd.estimator import control, geo, layout, model
from navd.estimator.layout import NU

#: the model's functions, each compiled and bound to the others (f_and_jac calls arc_sc ...)
_MODEL_FUNCS = ("arc_sc", "_slip_partials", "_beta_grad", "_yaw_grad", "f_and_jac", "h_pose", "h_gnss_position",
                "h_gnss_velocity", "h_heading", "clamp_state", "aux", "derived")
_CONTROL_FUNCS = ("rear_rolling", "controls", "_step", "_forget", "_end_slip", "gap_reset", "_stale_begin",
                  "_stale_end", "predict_stale", "predict_to", "_fresh_gnss_speed", "wheels", "apply_control",
                  "apply_entries")
_LOOP_FUNCS = ("_loop_matmul", "_loop_cholesky", "_loop_finite_pd", "_loop_predict_cov", "_loop_update",
               "_loop_chol_ok", "_loop_predict_step")


def rebind(fn: Callable, ns: dict) -> Callable:
    """``fn`` with ``ns`` as its globals: the calls it makes by name go to what ``ns`` holds
    (a backend's compiled siblings), so both backends run one source."""
    clone = types.FunctionType(fn.__code__, ns, fn.__name__, fn.__defaults__, fn.__closure__)
    clone.__module__ = fn.__module__
    return clone


def bind_control(ns: dict, wrap: Callable) -> dict[str, Callable]:
    """navd.estimator.control's functions re-bound to ``ns`` (which holds the backend's
    predict_step and clamp_state), each passed through ``wrap`` (numba's njit, or nothing)."""
    for name in dir(control):
        if name.isupper():
            ns.setdefault(name, getattr(control, name))
    ns.setdefault("math", math)
    out = {}
    for name in _CONTROL_FUNCS:
        out[name] = ns[name] = wrap(rebind(getattr(control, name), ns))
    return out


# the covariance algebra as explicit loops: for 8x8 matrices numpy's per-call overhead
# dominates, and numba turns these into tight machine code (~10x faster); slow under CPython


def _loop_matmul(A, B, out):
    """out = A @ B, for the small matrices here."""
    for i in range(A.shape[0]):
        for j in range(B.shape[1]):
            acc = 0.0
            for k in range(A.shape[1]):
                acc += A[i, k] * B[k, j]
            out[i, j] = acc


def _loop_predict_cov(x, P, F, Q, P_out):
    n = P.shape[0]
    FP = np.empty((n, n))
    _loop_matmul(F, P, FP)
    for i in range(n):
        for j in range(i, n):
            acc = 0.0
            for k in range(n):
                acc += FP[i, k] * F[j, k]
            acc += 0.5 * (Q[i, j] + Q[j, i])
            P_out[i, j] = acc
            P_out[j, i] = acc
    return _loop_finite_pd(x, P_out)


def _loop_predict_step(x, P, u, dt, p, qdiag, F, x_out, P_out):
    """The model step and the covariance prediction in one compiled call (one dispatch).
    ``f_and_jac`` is the compiled model's, bound in by ``compile_kernels``."""
    f_and_jac(x, u, dt, p, x_out, F)  # noqa: F821
    x_out[NU] = (x_out[NU] + math.pi) % (2.0 * math.pi) - math.pi
    n = P.shape[0]
    Q = np.zeros((n, n))
    for i in range(n):
        Q[i, i] = qdiag[i] * dt
    return _loop_predict_cov(x_out, P, F, Q, P_out)


def _loop_cholesky(A, Lc):
    """Lower Cholesky factor of SPD A into Lc; returns False if A is not positive definite."""
    n = A.shape[0]
    for i in range(n):
        for j in range(i + 1):
            acc = A[i, j]
            for k in range(j):
                acc -= Lc[i, k] * Lc[j, k]
            if i == j:
                if not acc > 0.0:  # also catches NaN
                    return False
                Lc[i, i] = math.sqrt(acc)
            else:
                Lc[i, j] = acc / Lc[j, j]
        for j in range(i + 1, n):
            Lc[i, j] = 0.0
    return True


def _loop_update(x, P, y, H, Rm, x_out, P_out, s_diag):
    """The Joseph-form update of ``select._np_update``, as loops."""
    # long: S, its Cholesky factor, nis, the gain and the Joseph form in order, as numba compiles them
    n = P.shape[0]
    m = H.shape[0]
    for i in range(m):
        if not math.isfinite(y[i]):
            return -2.0
        for j in range(m):
            if not math.isfinite(Rm[i, j]):
                return -2.0
    PHt = np.empty((n, m))
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for k in range(n):
                acc += P[i, k] * H[j, k]
            PHt[i, j] = acc
    S = np.empty((m, m))
    for i in range(m):
        for j in range(m):
            acc = 0.5 * (Rm[i, j] + Rm[j, i])
            for k in range(n):
                acc += H[i, k] * PHt[k, j]
            S[i, j] = acc
        s_diag[i] = S[i, i]
    c = np.empty((m, m))
    if not _loop_cholesky(S, c):
        return -1.0
    # w = c^-1 y (forward substitution); nis = |w|^2
    w = np.empty(m)
    for i in range(m):
        acc = y[i]
        for k in range(i):
            acc -= c[i, k] * w[k]
        w[i] = acc / c[i, i]
    nis = 0.0
    for i in range(m):
        nis += w[i] * w[i]
    # K = PHt S^-1: solve S K^T = PHt^T column by column (forward then back substitution)
    K = np.empty((n, m))
    v = np.empty(m)
    for r in range(n):
        for i in range(m):
            acc = PHt[r, i]
            for k in range(i):
                acc -= c[i, k] * v[k]
            v[i] = acc / c[i, i]
        for i in range(m - 1, -1, -1):
            acc = v[i]
            for k in range(i + 1, m):
                acc -= c[k, i] * v[k]
            v[i] = acc / c[i, i]
        for i in range(m):
            K[r, i] = v[i]
    for i in range(n):
        acc = x[i]
        for j in range(m):
            acc += K[i, j] * y[j]
        x_out[i] = acc
    # Joseph form, see _np_update
    IKH = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            acc = 1.0 if i == j else 0.0
            for k in range(m):
                acc -= K[i, k] * H[k, j]
            IKH[i, j] = acc
    T1 = np.empty((n, n))
    _loop_matmul(IKH, P, T1)
    KR = np.empty((n, m))
    _loop_matmul(K, Rm, KR)
    for i in range(n):
        for j in range(i, n):
            acc = 0.0
            for k in range(n):
                acc += T1[i, k] * IKH[j, k]
            for k in range(m):
                acc += KR[i, k] * K[j, k]
            P_out[i, j] = acc
            P_out[j, i] = acc
    if not _loop_finite_pd(x_out, P_out):
        return -3.0
    return nis


def _loop_finite_pd(x, P):
    n = P.shape[0]
    for i in range(n):
        if not math.isfinite(x[i]):
            return False
        for j in range(n):
            if not math.isfinite(P[i, j]):
                return False
    c = np.empty((n, n))
    return _loop_cholesky(P, c)


def _loop_chol_ok(P):
    return _loop_finite_pd(np.zeros(P.shape[0]), P)


def compile_kernels(numba) -> dict[str, Callable]:
    """The numba backend's kernels, by the names of ``select.Kernels`` (all but name and
    vector): numba dispatchers, compiled at their first call or by ``aot``."""
    njit = numba.njit(**compiled.JIT_OPTIONS)
    # the model's functions re-bound to a namespace holding their compiled siblings, so that a
    # compiled f_and_jac calls the compiled arc_sc: one source for both backends
    ns: dict = {"math": math, "np": np}
    for name in dir(layout):
        if name.isupper():
            ns[name] = getattr(layout, name)
    ns["_SERIES_LIMIT"] = model._SERIES_LIMIT
    ns["_SLIP_COLS"] = model._SLIP_COLS
    jitted = {}
    for name in _MODEL_FUNCS:
        jitted[name] = ns[name] = njit(rebind(getattr(model, name), ns))
    # the covariance algebra, in the same namespace (the fused step calls the model)
    for name in _LOOP_FUNCS:
        jitted[name] = ns[name] = njit(rebind(globals()[name], ns))
    ns["predict_step"] = jitted["_loop_predict_step"]
    ctl = bind_control(ns, njit)
    return {
        **{name: jitted[name] for name in ("f_and_jac", "h_pose", "h_gnss_position", "h_gnss_velocity", "h_heading",
                                          "clamp_state", "derived")},
        "predict_cov": jitted["_loop_predict_cov"],
        "predict_step": jitted["_loop_predict_step"],
        "update": jitted["_loop_update"],
        "chol_ok": jitted["_loop_chol_ok"],
        **{name: ctl[name] for name in ("controls", "predict_to", "apply_control", "apply_entries")},
        # math.hypot compiled is the C library's, which differs from CPython's own in the last
        # bit at times: lat/lon on a compiled backend agree with numpy's to rounding
        "latlon_of_enu": njit(geo.latlon_of_enu),
    }
