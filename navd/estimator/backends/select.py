"""The estimator's kernels, one table per backend: ``get_kernels(name)`` picks one.

``numpy`` runs the model (:mod:`navd.estimator.model`) and the control step under CPython and
the covariance algebra in numpy, always available; ``numba`` compiles the very same functions
(:mod:`navd.estimator.backends.jit`); ``aot`` is numba's code built ahead of time
(:mod:`navd.estimator.backends.aot`) for where no JIT may run. ``auto``: numba's JIT unless
``NAVD_NO_NUMBA=1`` or it is unusable, else the built module unless ``NAVD_NO_AOT=1`` or it is
stale, else numpy. The backends give the same numbers to rounding (tests/test_control.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from navd.estimator.backends import compiled
from navd.estimator import geo, model
from navd.estimator.backends.aot import ARGS
from navd.estimator.backends.jit import bind_control, compile_kernels
from navd.estimator.layout import N_STATE, NU


@dataclass(frozen=True)
class Kernels:
    """A backend: its name, and the functions the estimator calls (arguments as in the
    modules named, arrays float64 of fixed shapes as ``aot.ARGS`` spells them)."""

    name: str
    f_and_jac: Callable  # (x, u, dt, p, x_out, F_out): model
    h_pose: Callable  # (x, u, p, z_out, H_out), and the other observation models: model
    h_gnss_position: Callable
    h_gnss_velocity: Callable
    h_heading: Callable
    clamp_state: Callable  # (x, nominal_radius, c_min, c_max, max_slip, r_rel_min, r_rel_max): model
    derived: Callable  # (x, u, p, lever, P, out): the output step's derived quantities, model
    predict_cov: Callable  # (x, P, F, Q, P_out) -> ok: P_out = F P F^T + Q symmetrised; x finite, P_out PD
    predict_step: Callable  # (x, P, u, dt, p, qdiag, F, x_out, P_out) -> ok: f_and_jac, nu wrapped, Q = diag*dt
    update: Callable  # (x, P, y, H, Rm, x_out, P_out, s_diag) -> nis; < 0 refuses: -1 S not PD, -2 y or Rm
    #                   not finite, -3 the result not finite / not PD
    chol_ok: Callable  # (P) -> P symmetric positive definite
    controls: Callable  # the control step: navd.estimator.control
    predict_to: Callable
    apply_control: Callable
    apply_entries: Callable
    latlon_of_enu: Callable  # (c, en, out): navd.estimator.geo
    vector: Callable  # values -> what the control step indexes fastest: floats on CPython, an array compiled


# the numpy backend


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


_NP_CONTROL = bind_control({"predict_step": _np_predict_step, "clamp_state": model.clamp_state}, lambda f: f)

NUMPY = Kernels(
    name="numpy",
    f_and_jac=_np_f_and_jac,
    h_pose=model.h_pose,
    h_gnss_position=model.h_gnss_position,
    h_gnss_velocity=model.h_gnss_velocity,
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
    vector=list,  # a list of Python floats: 5x faster to index under CPython than numpy scalars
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
        nb = compiled.numba()
        if nb is not None:
            try:
                _NUMBA = Kernels(name="numba", vector=_float_array, **compile_kernels(nb))
            except Exception as exc:  # noqa: BLE001 - any failure here must leave navd on numpy
                compiled.log.warning(
                    "numba failed to compile navd's kernels (%s: %s): the estimator runs on the kernels "
                    "navd build-kernels built, else on numpy", type(exc).__name__, exc)
    return _NUMBA


_AOT: Kernels | None = None
_AOT_TRIED = False


def aot_kernels() -> Kernels | None:
    """The kernels ``navd build-kernels`` compiled (numba's code without numba: the same
    numbers), or None when they are not built, are stale, or ``NAVD_NO_AOT=1``."""
    global _AOT, _AOT_TRIED
    if not _AOT_TRIED:
        _AOT_TRIED = True
        mod = compiled.aot_module()
        if mod is not None:
            _AOT = Kernels(name="aot", vector=_float_array, **{n: getattr(mod, n) for n in ARGS})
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
