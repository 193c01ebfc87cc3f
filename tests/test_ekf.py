"""The model-agnostic filter: gate quantiles, the Joseph update against the textbook Kalman
filter, gating, refusal of NaN/inf, angle wrapping, recovery; and the two kernel backends
giving the same numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from navd.estimator.backends import select as kernels
from navd.estimator import model
from navd.estimator.ekf import ExtendedKalmanFilter, chi2_ppf, wrap_angle

BACKENDS = (["numpy"] + (["numba"] if kernels.numba_kernels() is not None else [])
            + (["aot"] if kernels.aot_kernels() is not None else []))


@pytest.mark.parametrize("dof", [1, 2, 3, 4, 6])
@pytest.mark.parametrize("p", [0.5, 0.9, 0.95, 0.99, 0.999, 0.9999, 0.99999])
def test_chi2_quantile_matches_scipy(dof, p):
    assert chi2_ppf(p, dof) == pytest.approx(stats.chi2.ppf(p, dof), rel=1e-9)


def _spd(rng, n, scale=1.0):
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T + n * np.eye(n))


@pytest.mark.parametrize("backend", BACKENDS)
def test_update_equals_textbook_kalman(backend):
    rng = np.random.default_rng(3)
    for _ in range(200):
        n, m = 8, int(rng.integers(1, 4))
        x = rng.normal(size=n)
        P = _spd(rng, n)
        H = rng.normal(size=(m, n))
        Rm = _spd(rng, m, 0.5)
        z = H @ x + rng.normal(size=m)
        f = ExtendedKalmanFilter(x, P, kernels=backend)
        res = f.update("k", 0.0, z, H @ x, H, Rm, gate_prob=1.0)
        S = H @ P @ H.T + Rm
        K = P @ H.T @ np.linalg.inv(S)
        y = z - H @ x
        np.testing.assert_allclose(f.x, x + K @ y, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(f.P, P - K @ H @ P, rtol=1e-9, atol=1e-9)
        assert res.nis == pytest.approx(float(y @ np.linalg.solve(S, y)), rel=1e-9)
        assert res.accepted
        np.testing.assert_array_equal(f.P, f.P.T)


@pytest.mark.parametrize("backend", BACKENDS)
def test_gate_rejects_outlier_and_keeps_state(backend):
    x = np.zeros(8)
    P = np.eye(8)
    f = ExtendedKalmanFilter(x, P, kernels=backend)
    H = np.zeros((2, 8))
    H[0, 0] = H[1, 1] = 1.0
    Rm = np.eye(2)
    # NIS = (10^2 + 0) / 2 = 50 > chi2(0.999, 2) = 13.8
    res = f.update("gnss", 1.0, np.array([10.0, 0.0]), np.zeros(2), H, Rm, gate_prob=0.999)
    assert res.verdict == "gated"
    assert res.nis == pytest.approx(50.0)
    assert res.gate == pytest.approx(13.8155, rel=1e-4)
    np.testing.assert_array_equal(f.x, x)
    np.testing.assert_array_equal(f.P, P)
    assert f.counters.gated == 1 and f.counters.gated_by_kind == {"gnss": 1}
    assert f.last["gnss"] is res
    # inside the gate: applied
    res = f.update("gnss", 1.1, np.array([2.0, 0.0]), np.zeros(2), H, Rm, gate_prob=0.999)
    assert res.accepted and f.x[0] == pytest.approx(1.0)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nonfinite_measurement_refused_and_counted(bad):
    f = ExtendedKalmanFilter(np.zeros(8), np.eye(8))
    H = np.zeros((1, 8))
    H[0, 0] = 1.0
    res = f.update("speed", 0.0, np.array([bad]), np.zeros(1), H, np.eye(1))
    assert res.verdict == "nonfinite"
    assert f.counters.nonfinite == 1
    assert np.all(np.isfinite(f.x)) and np.all(f.x == 0)


def test_angle_residual_is_wrapped():
    f = ExtendedKalmanFilter(np.array([0, 0, math.pi - 0.01, 0, 0, 0, 0, 0.0]), np.eye(8) * 0.01)
    H = np.zeros((1, 8))
    H[0, 2] = 1.0
    res = f.update("course", 0.0, np.array([-math.pi + 0.01]), np.array([math.pi - 0.01]), H, np.eye(1) * 0.01,
                   angles=(0,))
    assert res.innovation[0] == pytest.approx(0.02)
    assert wrap_angle(f.x[2] - (math.pi - 0.01)) == pytest.approx(0.01, abs=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_recovery_from_nonfinite_prediction(backend):
    f = ExtendedKalmanFilter(np.ones(8), np.eye(8), kernels=backend)
    good_P = f.P.copy()
    F = np.eye(8)
    F[3, 3] = math.nan
    ok = f.predict(np.ones(8), F, np.zeros((8, 8)))
    assert not ok
    assert f.counters.resets == 1
    np.testing.assert_array_equal(f.x, np.ones(8))
    np.testing.assert_allclose(f.P, good_P * f.reset_inflation)
    # a covariance that loses definiteness resets too
    Q = -50.0 * np.eye(8)  # P is 10 I after the first reset: this makes it negative definite
    assert not f.predict(np.ones(8), np.eye(8), Q)
    assert f.counters.resets == 2


@pytest.mark.skipif("numba" not in BACKENDS, reason="numba not installed")
def test_backends_agree():
    """The compiled path and the pure-numpy fallback give the same numbers."""
    nb = kernels.get_kernels("numba")
    npk = kernels.get_kernels("numpy")
    pa = model.VehicleParams().as_array()
    rng = np.random.default_rng(5)
    for _ in range(300):
        x = np.array([rng.normal(0, 100), rng.normal(0, 100), rng.uniform(-3, 3), 0.3,
                      rng.normal(0, 2000), rng.normal(0, 2000), 9e4, 1e5])
        u = np.array([rng.uniform(-0.5, 0.5), rng.uniform(0, 100)])
        outs = []
        for k in (nb, npk):
            xo = np.empty(8)
            F = np.empty((8, 8))
            k.f_and_jac(x, u, 0.01, pa, xo, F)
            z = np.empty(3)
            H = np.empty((3, 8))
            k.h_pose(x, u, pa, z, H)
            outs.append((xo, F, z, H))
        for a, b in zip(*outs):
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)
        P = _spd(rng, 8)
        Q = np.diag(rng.uniform(0, 1, 8))
        Rm = _spd(rng, 3, 0.1)
        y = rng.normal(size=3)
        res = []
        for k in (nb, npk):
            P1 = np.empty((8, 8))
            assert k.predict_cov(x, P, outs[0][1], Q, P1)
            xo = np.empty(8)
            P2 = np.empty((8, 8))
            sd = np.empty(3)
            nis = k.update(x, P1, y, outs[0][3], Rm, xo, P2, sd)
            res.append((P1, xo, P2, sd, np.array([nis])))
        for a, b in zip(*res):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-9)
        assert nb.chol_ok(P) and npk.chol_ok(P)
        assert not nb.chol_ok(-P) and not npk.chol_ok(-P)


def test_covariance_stays_symmetric_positive_definite_over_long_runs():
    rng = np.random.default_rng(9)
    pa = model.VehicleParams().as_array()
    f = ExtendedKalmanFilter(np.array([0, 0, 0, 0.3, 0, 0, 9e4, 1e5]), np.diag([1, 1, 0.1, 1e-4, 1e5, 1e5, 1e8, 1e8]))
    xo = np.empty(8)
    F = np.empty((8, 8))
    Q = np.diag([1e-4, 1e-4, 1e-6, 1e-9, 1e3, 1e3, 1e3, 1e3])
    for i in range(20000):
        u = np.array([0.1 * math.sin(i * 0.001), 60.0])
        f.k.f_and_jac(f.x, u, 0.01, pa, xo, F)
        f.predict(xo.copy(), F, Q)
        if i % 10 == 0:
            z = np.empty(3)
            H = np.empty((3, 8))
            f.k.h_pose(f.x, u, pa, z, H)
            f.update("pose", 0, z + rng.normal(0, 0.5, 3) * [1, 1, 0.02], z, H, np.diag([0.25, 0.25, 4e-4]))
    assert f.counters.resets == 0
    np.testing.assert_array_equal(f.P, f.P.T)
    assert np.linalg.eigvalsh(f.P).min() > 0
