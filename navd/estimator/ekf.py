"""A model-agnostic extended Kalman filter: predict, gated Joseph-form update, recovery.

The filter knows nothing about cars: the caller computes f(x), F, h(x), H and the noise
(``navd.estimator.core``, from ``navd.estimator.model``). The filter owns x (n,) and P (n, n),
wraps angle residuals, gates each observation kind on its NIS (chi-square), refuses NaN/inf
measurements, and commits only a finite, positive definite result (else it stays at the last
good state with P inflated). Each update's diagnostics stay on it (``last[kind]``, as filterpy).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from navd.errors import EstimatorError
from navd.estimator.backends.select import Kernels, get_kernels


def _gammainc_lower(s: float, x: float) -> float:
    """Regularised lower incomplete gamma P(s, x), by its series (x < s + 1) or continued
    fraction (Numerical Recipes' split); accurate to ~1e-14, enough for gate thresholds."""
    if x <= 0.0:
        return 0.0
    gln = math.lgamma(s)
    if x < s + 1.0:
        term = 1.0 / s
        total = term
        ap = s
        for _ in range(1000):
            ap += 1.0
            term *= x / ap
            total += term
            if abs(term) < abs(total) * 1e-16:
                break
        return total * math.exp(-x + s * math.log(x) - gln)
    # Lentz's continued fraction for Q(s, x)
    tiny = 1e-300
    b = x + 1.0 - s
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, 1000):
        an = -i * (i - s)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            break
    return 1.0 - math.exp(-x + s * math.log(x) - gln) * h


def chi2_ppf(prob: float, dof: int) -> float:
    """Quantile of the chi-square distribution: the x with P(chi2_dof <= x) = prob.

    Bisection on the CDF: called once per observation kind at start-up, so robustness matters
    more than speed (and it spares a scipy dependency)."""
    if not 0.0 < prob < 1.0 or dof < 1:
        raise ValueError(f"chi2_ppf needs 0 < prob < 1 and dof >= 1, got {prob}, {dof}")
    lo, hi = 0.0, max(1.0, float(dof))
    while _gammainc_lower(0.5 * dof, 0.5 * hi) < prob:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _gammainc_lower(0.5 * dof, 0.5 * mid) < prob:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


def wrap_angle(a: float) -> float:
    """Wrap to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(slots=True)
class UpdateResult:
    """Diagnostics of one measurement update.

    verdict: "accepted", "gated" (NIS beyond the gate: not applied), "nonfinite" (NaN/inf in
    the measurement: refused), "singular" (innovation covariance not positive definite, or an
    update whose result would not be finite and positive definite: refused).
    """

    kind: str
    t: float
    innovation: np.ndarray
    S_diag: np.ndarray
    nis: float
    gate: float
    verdict: str

    @property
    def accepted(self) -> bool:
        return self.verdict == "accepted"


@dataclass
class FilterCounters:
    updates: int = 0
    gated: int = 0
    nonfinite: int = 0
    singular: int = 0
    resets: int = 0
    gated_by_kind: dict = field(default_factory=dict)


class ExtendedKalmanFilter:
    """EKF over an n-state vector.

    Attributes:
        x: state, float64 (n,)
        P: covariance, float64 (n, n), symmetric positive definite
        last: dict kind -> UpdateResult of the latest update of that kind
        counters: FilterCounters
        reset_inflation: factor applied to the last good P on a recovery reset
    """

    def __init__(self, x0: np.ndarray, P0: np.ndarray, *, kernels: Kernels | str = "auto", reset_inflation: float = 10.0):
        x0 = np.asarray(x0, dtype=np.float64)
        P0 = np.asarray(P0, dtype=np.float64)
        n = x0.shape[0]
        if x0.shape != (n,) or P0.shape != (n, n):
            raise EstimatorError(f"x0 must be (n,) and P0 (n, n), got {x0.shape} and {P0.shape}")
        self.n = n
        self.k = get_kernels(kernels) if isinstance(kernels, str) else kernels
        self.x = x0.copy()
        self.P = 0.5 * (P0 + P0.T)
        self._x_tmp = np.empty(n)
        self._P_tmp = np.empty((n, n))
        self.reset_inflation = reset_inflation
        self.last: dict[str, UpdateResult] = {}
        self.counters = FilterCounters()
        self._gates: dict[tuple[float, int], float] = {}

    def gate_threshold(self, prob: float, dof: int) -> float:
        """The NIS gate of probability ``prob`` for ``dof`` components (inf for prob 1.0), cached."""
        key = (prob, dof)
        g = self._gates.get(key)
        if g is None:
            g = self._gates[key] = chi2_ppf(prob, dof) if prob < 1.0 else math.inf
        return g

    # ---- predict
    def predict(self, x_pred: np.ndarray, F: np.ndarray, Q: np.ndarray) -> bool:
        """Accept the caller's f(x) and propagate P <- F P F^T + Q. Returns False (and resets)
        if the result is not usable."""
        # the kernel writes into scratch: (x, P) stay the last good state until the result is
        # known to be finite and positive definite
        if self.k.predict_cov(x_pred, self.P, F, Q, self._P_tmp):
            self.x[:] = x_pred
            self.P, self._P_tmp = self._P_tmp, self.P
            return True
        self.reset()
        return False

    def predict_with(self, step, *args) -> bool:
        """Predict through a fused kernel ``step(x, P, *args, x_out, P_out) -> ok`` that
        computes f(x) and F P F^T + Q in one call (``navd.estimator.backends.select.Kernels.predict_step``): the
        filter still knows nothing of the model, it only owns the buffers and the commit."""
        if step(self.x, self.P, *args, self._x_tmp, self._P_tmp):
            self.x, self._x_tmp = self._x_tmp, self.x
            self.P, self._P_tmp = self._P_tmp, self.P
            return True
        self.reset()
        return False

    # ---- update
    def update(
        self,
        kind: str,
        t: float,
        z: np.ndarray,
        hx: np.ndarray,
        H: np.ndarray,
        Rm: np.ndarray,
        *,
        angles: tuple[int, ...] = (),
        gate_prob: float = 0.999,
        force: bool = False,
    ) -> UpdateResult:
        """Measurement update with z (m,), predicted measurement hx (m,), H (m, n), Rm (m, m).

        ``angles``: indices of z that are angles (their residual is wrapped). ``gate_prob``:
        the chi-square probability of the gate (1.0 = no gate). ``force``: apply even when
        gated (for re-initialisation)."""
        m = z.shape[0]
        if H.shape != (m, self.n) or hx.shape != (m,) or Rm.shape != (m, m):
            raise EstimatorError(f"update {kind}: shapes z{z.shape} hx{hx.shape} H{H.shape} R{Rm.shape} do not fit n={self.n}")
        gate = self._gates.get((gate_prob, m))
        if gate is None:
            gate = self.gate_threshold(gate_prob, m)
        self.counters.updates += 1
        y = z - hx
        for i in angles:
            y[i] = wrap_angle(y[i])
        s_diag = np.empty(m)
        # the kernel computes the update into scratch buffers with its NIS; it is committed
        # below only if the gate accepts it (and only if it is finite and positive definite)
        nis = self.k.update(self.x, self.P, y, H, Rm, self._x_tmp, self._P_tmp, s_diag)
        if nis == -2.0:
            self.counters.nonfinite += 1
            verdict = "nonfinite"
            nis = math.nan
        elif nis == -3.0:
            # the update itself broke the state: stay at the last good one, less certain
            self.counters.singular += 1
            verdict = "singular"
            nis = math.nan
            self.reset()
        elif nis < 0.0:
            self.counters.singular += 1
            verdict = "singular"
            nis = math.nan
        elif nis > gate and not force:
            self.counters.gated += 1
            self.counters.gated_by_kind[kind] = self.counters.gated_by_kind.get(kind, 0) + 1
            verdict = "gated"
        else:
            verdict = "accepted"
            self.x, self._x_tmp = self._x_tmp, self.x
            self.P, self._P_tmp = self._P_tmp, self.P
        res = UpdateResult(kind, t, y, s_diag, nis, gate, verdict)
        self.last[kind] = res
        return res

    # ---- recovery
    def reset(self) -> None:
        """Stay at the last good state (every operation computes into scratch buffers and
        commits only a finite, positive definite result, so (x, P) always is one) with its
        covariance inflated: the failure says the model left its domain."""
        self.counters.resets += 1
        self.P *= self.reset_inflation
