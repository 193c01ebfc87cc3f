"""The hot arithmetic of a filter step, in two interchangeable backends.

* ``numpy``: the model functions of :mod:`navd.estimator.model` run under CPython, the covariance algebra
  in numpy. Always available.
* ``numba``: the very same model functions compiled by numba (no second copy of the model), and
  the covariance algebra written as explicit loops, which numba turns into tight machine code
  (for 8x8 matrices, numpy's per-call overhead dominates: loops are ~10x faster compiled).

Both backends compute the same numbers to rounding; ``tests/test_control.py`` checks it. The
backend is chosen once at import: numba when importable, unless ``NAVD_NO_NUMBA=1``.
Compilation is cached on disk (``cache=True``) so a restart does not pay for it again.

* ``aot``: the numba backend's kernels compiled ahead of time (``navd build-kernels``,
  ``navd.estimator.backends.aot``): numba's machine code in an extension module, for where a JIT cannot run
  (systemd's MemoryDenyWriteExecute=yes). ``auto`` takes it when numba's JIT is off or
  unusable and the module is built from the sources as they are.

Each backend is a ``Kernels`` namespace with:

    f_and_jac(x, u, dt, p, x_out, F_out)
    h_pose / h_gnss_position / h_gnss_velocity / h_course / h_speed / h_heading  (see navd.estimator.model)
    clamp_state(x, nominal_radius, c_min, c_max, max_slip, r_rel_min, r_rel_max)   (navd.estimator.model)
    derived(x, u, p, lever, P, out)                 the output step's derived quantities
    predict_step(x, P, u, dt, p, qdiag, F, x_out, P_out) -> ok
                                                    f_and_jac + nu wrapped + predict_cov with
                                                    Q = diag(qdiag) * dt, in one call
    predict_cov(x, P, F, Q, P_out) -> ok            P_out = F P F^T + Q, symmetrised; ok: x finite
                                                    and P_out positive definite
    update(x, P, y, H, Rm, x_out, P_out, s_diag) -> nis
                                                    Joseph-form update with innovation y; writes
                                                    diag(S) into s_diag. nis < 0 refuses: -1 S not
                                                    positive definite, -2 y or Rm not finite,
                                                    -3 the result not finite / not definite
    chol_ok(P) -> bool                              P symmetric positive definite (Cholesky)
    controls / predict_to / apply_control / apply_entries
                                                    the control step (see navd.estimator.control)
    latlon_of_enu(c, en, out)                       lat/lon of local-frame points (navd.estimator.geo)
    pack_frames(vals, sigf, sigi, msgi, crc, counters, out) -> clipped
                                                    an output step's CAN frames, packed
                                                    (navd.io.can.canpack; NavdEncoder takes it from a
                                                    compiled backend)
    scan_candump(buf, lo, hi, hexval, t, ids, ext, dlc, d0, d1, chan, names) -> lines
                                                    a candump -L file's lines parsed in one
                                                    pass (navd.io.candump.scan_lines; None on
                                                    numpy, whose path is array operations)
    vector(values)                                  the held vector and the step's constants in
                                                    the type the control step runs fastest on:
                                                    a list of Python floats under CPython (5x
                                                    faster to index than numpy scalars), a
                                                    float64 array for numba
"""

from __future__ import annotations

import math
import os
import types
from dataclasses import dataclass
from typing import Callable

import numpy as np

from navd.io import candump
from navd.io.can import canpack
from navd.estimator import control
from navd.estimator import geo
from navd.estimator import model
from navd.estimator.layout import N_STATE, NU

_MODEL_FUNCS = ("arc_sc", "_slip_partials", "_beta_grad", "_yaw_grad", "f_and_jac", "h_pose", "h_gnss_position",
                "h_gnss_velocity", "h_course", "h_speed", "h_heading", "clamp_state", "aux", "derived")


@dataclass(frozen=True)
class Kernels:
    name: str
    f_and_jac: Callable
    h_pose: Callable
    h_gnss_position: Callable
    h_gnss_velocity: Callable
    h_course: Callable
    h_speed: Callable
    h_heading: Callable
    clamp_state: Callable
    derived: Callable
    predict_cov: Callable
    predict_step: Callable
    update: Callable
    chol_ok: Callable
    controls: Callable
    predict_to: Callable
    apply_control: Callable
    apply_entries: Callable
    latlon_of_enu: Callable
    pack_frames: Callable
    scan_candump: Callable | None
    vector: Callable


def _rebind(fn: Callable, ns: dict) -> Callable:
    """``fn`` with ``ns`` as its globals: the calls it makes by name go to what ``ns`` holds
    (a backend's compiled siblings), so both backends run one source."""
    clone = types.FunctionType(fn.__code__, ns, fn.__name__, fn.__defaults__, fn.__closure__)
    clone.__module__ = fn.__module__
    return clone


_CONTROL_FUNCS = ("rear_rolling", "controls", "_step", "_forget", "_end_slip", "gap_reset", "_stale_begin",
                  "_stale_end", "predict_stale", "predict_to", "_fresh_gnss_speed", "wheels", "apply_control",
                  "apply_entries")


def _bind_control(ns: dict, wrap: Callable) -> dict[str, Callable]:
    """navd.estimator.control's functions re-bound to ``ns`` (which holds the backend's predict_step and
    clamp_state), each passed through ``wrap`` (numba's njit, or nothing)."""
    for name in dir(control):
        if name.isupper():
            ns.setdefault(name, getattr(control, name))
    ns.setdefault("math", math)
    out = {}
    for name in _CONTROL_FUNCS:
        out[name] = ns[name] = wrap(_rebind(getattr(control, name), ns))
    return out


# --------------------------------------------------------------------------------------------
# numpy backend


def _np_predict_cov(x: np.ndarray, P: np.ndarray, F: np.ndarray, Q: np.ndarray, P_out: np.ndarray) -> bool:
    FP = F @ P
    np.matmul(FP, F.T, out=P_out)
    P_out += Q
    return _np_symmetrise_ok(x, P_out)


def _np_symmetrise_ok(x: np.ndarray, P_out: np.ndarray) -> bool:
    """Symmetrise P_out in place; True when x is finite and P_out positive definite."""
    # symmetrise: rounding in F P F^T drifts P off symmetry over thousands of steps
    P_out += P_out.T
    P_out *= 0.5
    return bool(np.isfinite(x).all()) and _np_chol_ok(P_out)


def _np_update(
    x: np.ndarray, P: np.ndarray, y: np.ndarray, H: np.ndarray, Rm: np.ndarray, x_out: np.ndarray, P_out: np.ndarray,
    s_diag: np.ndarray,
) -> float:
    # .all() the method: np.all() the function adds a Python-level wrapper per call
    if not (np.isfinite(y).all() and np.isfinite(Rm).all()):
        return -2.0
    PHt = P @ H.T
    S = H @ PHt + Rm
    s_diag[:] = np.diag(S)
    # K = P H^T S^-1 through a Cholesky solve (S is SPD): more accurate than inv(S)
    try:
        c = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        return -1.0  # S not positive definite: the caller refuses the update
    Kt = np.linalg.solve(c.T, np.linalg.solve(c, PHt.T))
    K = Kt.T
    w = np.linalg.solve(c, y)
    nis = float(w @ w)
    np.add(x, K @ y, out=x_out)
    # Joseph form (I-KH) P (I-KH)^T + K R K^T: stays symmetric positive definite under
    # rounding and for a suboptimal gain, where the short form P - K H P does not.
    IKH = np.eye(P.shape[0]) - K @ H
    Pj = IKH @ P @ IKH.T + K @ Rm @ K.T
    P_out[:] = 0.5 * (Pj + Pj.T)
    if not (np.isfinite(x_out).all() and _np_chol_ok(P_out)):
        return -3.0
    return nis


def _np_chol_ok(P: np.ndarray) -> bool:
    if not np.isfinite(P).all():
        return False
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return False
    return True


_DIAG = (np.arange(N_STATE), np.arange(N_STATE))


def _np_f_and_jac(x, u, dt, p, x_out, F_out) -> None:
    """``model.f_and_jac`` on Python floats: an element of a numpy array is a numpy scalar,
    and its arithmetic costs several times a float's (the model step was a third of a numpy
    replay). The same IEEE operations in the same order give the same bits. Where a float
    would raise and a numpy scalar gives inf or NaN (a division by zero), the step is
    computed again on the arrays, as before: it writes every output, so nothing of the first
    try is left."""
    try:
        model.f_and_jac(x.tolist(), u.tolist(), dt, p.tolist(), x_out, F_out)
    except ZeroDivisionError:
        model.f_and_jac(x, u, dt, p, x_out, F_out)


def _np_predict_step(x, P, u, dt, p, qdiag, F, x_out, P_out) -> bool:
    _np_f_and_jac(x, u, dt, p, x_out, F)
    x_out[NU] = (x_out[NU] + math.pi) % (2.0 * math.pi) - math.pi
    np.matmul(F @ P, F.T, out=P_out)
    # Q is diagonal: added to the diagonal alone, no 8x8 np.diag(qdiag * dt) built per step
    P_out[_DIAG] += qdiag * dt
    return _np_symmetrise_ok(x_out, P_out)


_NP_CONTROL = _bind_control({"predict_step": _np_predict_step, "clamp_state": model.clamp_state}, lambda f: f)

NUMPY = Kernels(
    name="numpy",
    f_and_jac=_np_f_and_jac,
    h_pose=model.h_pose,
    h_gnss_position=model.h_gnss_position,
    h_gnss_velocity=model.h_gnss_velocity,
    h_course=model.h_course,
    h_speed=model.h_speed,
    h_heading=model.h_heading,
    clamp_state=model.clamp_state,
    derived=model.derived,
    predict_cov=_np_predict_cov,
    predict_step=_np_predict_step,
    update=_np_update,
    chol_ok=_np_chol_ok,
    controls=_NP_CONTROL["controls"],
    predict_to=_NP_CONTROL["predict_to"],
    apply_control=_NP_CONTROL["apply_control"],
    apply_entries=_NP_CONTROL["apply_entries"],
    latlon_of_enu=geo.latlon_of_enu,
    pack_frames=canpack.pack_frames,
    scan_candump=None,  # candump's own numpy path: a loop over the bytes would be slow here
    vector=list,
)


# --------------------------------------------------------------------------------------------
# loop versions of the covariance algebra (for numba; correct but slow under CPython)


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
    ``f_and_jac`` is the compiled model's, bound in by ``_compile_numba``."""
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


def _compile_numba() -> Kernels | None:
    if os.environ.get("NAVD_NO_NUMBA", "") not in ("", "0"):
        return None
    try:
        import numba
    except ImportError:
        return None
    except Exception as exc:  # noqa: BLE001 - any failure here must leave navd on numpy
        # e.g. under systemd's MemoryDenyWriteExecute=yes llvmlite cannot map executable memory
        # and the import itself raises; or numba's cache=True finds no writable cache folder
        import logging

        logging.getLogger("navd.kernels").warning(
            "numba unusable (%s: %s): the estimator runs on the kernels navd build-kernels built, "
            "else on numpy", type(exc).__name__, exc)
        return None
    try:
        return _compile_with(numba)
    except Exception as exc:  # noqa: BLE001
        import logging

        logging.getLogger("navd.kernels").warning(
            "numba failed to compile navd's kernels (%s: %s): the estimator runs on the kernels "
            "navd build-kernels built, else on numpy",
            type(exc).__name__, exc)
        return None


def _compile_with(numba) -> Kernels:
    # error_model="numpy": a division by zero gives inf/nan instead of raising, which spares a
    # branch per division (2 us of the 5 us of an update); every division here has a guarded
    # denominator, and the finiteness checks after each step catch anything that slips through
    njit = numba.njit(cache=True, fastmath=False, nogil=True, error_model="numpy")
    # Re-bind the model's functions to a namespace holding their compiled siblings, so that a
    # compiled f_and_jac calls the compiled arc_sc: one source for both backends.
    ns: dict = {"math": math, "np": np}
    import navd.estimator.layout as layout

    for name in dir(layout):
        if name.isupper():
            ns[name] = getattr(layout, name)
    ns["_SERIES_LIMIT"] = model._SERIES_LIMIT
    ns["_SLIP_COLS"] = model._SLIP_COLS
    compiled = {}
    for name in _MODEL_FUNCS:
        compiled[name] = ns[name] = njit(_rebind(getattr(model, name), ns))
    # the covariance algebra, in the same namespace (the fused step calls the model)
    loops = {}
    for name, fn in (("_loop_matmul", _loop_matmul), ("_loop_cholesky", _loop_cholesky),
                     ("_loop_finite_pd", _loop_finite_pd),
                     ("_loop_predict_cov", _loop_predict_cov), ("_loop_update", _loop_update),
                     ("_loop_chol_ok", _loop_chol_ok), ("_loop_predict_step", _loop_predict_step)):
        loops[name] = ns[name] = njit(_rebind(fn, ns))
    ns["predict_step"] = loops["_loop_predict_step"]
    ctl = _bind_control(ns, njit)
    return Kernels(
        name="numba",
        f_and_jac=compiled["f_and_jac"],
        h_pose=compiled["h_pose"],
        h_gnss_position=compiled["h_gnss_position"],
        h_gnss_velocity=compiled["h_gnss_velocity"],
        h_course=compiled["h_course"],
        h_speed=compiled["h_speed"],
        h_heading=compiled["h_heading"],
        clamp_state=compiled["clamp_state"],
        derived=compiled["derived"],
        predict_cov=loops["_loop_predict_cov"],
        predict_step=loops["_loop_predict_step"],
        update=loops["_loop_update"],
        chol_ok=loops["_loop_chol_ok"],
        controls=ctl["controls"],
        predict_to=ctl["predict_to"],
        apply_control=ctl["apply_control"],
        apply_entries=ctl["apply_entries"],
        # math.hypot compiled is the C library's, which differs from CPython's own in the last
        # bit at times: lat/lon on a compiled backend agree with numpy's to rounding
        latlon_of_enu=njit(geo.latlon_of_enu),
        pack_frames=njit(canpack.pack_frames),
        scan_candump=njit(candump.scan_lines),
        vector=_float_array,
    )


def _float_array(values) -> np.ndarray:
    return np.array(values, dtype=np.float64)


_NUMBA: Kernels | None = None
_NUMBA_TRIED = False


def numba_kernels() -> Kernels | None:
    """The compiled backend, or None when numba is unavailable or disabled."""
    global _NUMBA, _NUMBA_TRIED
    if not _NUMBA_TRIED:
        _NUMBA_TRIED = True
        _NUMBA = _compile_numba()
    return _NUMBA


_AOT: Kernels | None = None
_AOT_TRIED = False


def aot_kernels() -> Kernels | None:
    """The kernels compiled ahead of time by ``navd build-kernels`` (``navd.estimator.backends.aot``), or None when
    they are not built, are stale, or ``NAVD_NO_AOT=1``. numba's own code without numba: the
    same numbers as the ``numba`` backend."""
    global _AOT, _AOT_TRIED
    if not _AOT_TRIED:
        _AOT_TRIED = True
        from navd.estimator.backends import aot

        mod = aot.load()
        if mod is not None:
            _AOT = Kernels(name="aot", vector=_float_array, **{n: getattr(mod, n) for n in aot.ARGS})
    return _AOT


def get_kernels(name: str = "auto") -> Kernels:
    """``"auto"`` (numba's JIT if available, else the ahead-of-time build if there is one, else
    numpy), ``"numba"`` or ``"aot"`` (each raises if unavailable) or ``"numpy"``."""
    if name == "numpy":
        return NUMPY
    if name == "aot":
        k = aot_kernels()
        if k is None:
            from navd.errors import EstimatorError

            raise EstimatorError("backend 'aot' requested but the kernels are not built (or are stale): "
                                 "run navd build-kernels")
        return k
    k = numba_kernels()
    if k is None:
        if name == "numba":
            from navd.errors import EstimatorError

            raise EstimatorError("backend 'numba' requested but numba is not installed (pip install 'navd[fast]')")
        return aot_kernels() or NUMPY
    return k
