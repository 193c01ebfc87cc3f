"""The control step (``navd.estimator.control``): held controls, lock and spin detection, the prediction's
recovery resets; and its two backends, which must take the same decisions and give the same
numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from navd.estimator import control
from navd.estimator.backends import select as kernels
from navd.estimator import layout as L
from navd.estimator.control import initial_held
from navd.estimator.core import CarModel, Estimator, FilterConfig

CAR = CarModel(a=1.2, b=1.4, mass=1500.0, nominal_radius=0.31, antenna_forward=1.0, antenna_left=0.0)
BACKENDS = (["numpy"] + (["numba"] if kernels.numba_kernels() is not None else [])
            + (["aot"] if kernels.aot_kernels() is not None else []))
T0 = 1.8e9


def step_args(est: Estimator):
    """What Estimator passes to the control step besides (x, P, h, kind, t0, t, a, b)."""
    return (est._p, est._qdiag, est._qdiag_lock, est._k, est._u, est._F, est.ekf._x_tmp, est.ekf._P_tmp)


def wheels(est: Estimator, t: float, front: float, rear: float) -> int:
    x, P = est.ekf.x, est.ekf.P
    code = est.k.apply_control(x, P, est.held, control.WHEELS, est.t, t, front, rear, *step_args(est))
    est.t = t
    return code


def started(backend: str, v: float = 20.0) -> Estimator:
    est = Estimator(CAR, FilterConfig(backend=backend))
    est.t = T0
    for k in range(50):  # 0.5 s at v, all wheels rolling
        assert wheels(est, T0 + 0.01 * (k + 1), v, v) == 0
    return est


@pytest.mark.parametrize("backend", BACKENDS)
def test_spin_drives_the_model_with_the_rear_wheels(backend):
    """The driven front wheels spin up to 25 m/s while the rear (free rolling) say 20: one
    FLAG_SPIN on the first frame, omega from the rear speed while it lasts, R kept from before."""
    est = started(backend)
    r0 = est.ekf.x[L.R]
    t = est.t
    codes = [wheels(est, t + 0.01 * (k + 1), 25.0, 20.0) for k in range(20)]
    assert codes[0] == control.FLAG_SPIN and not any(codes[1:])
    assert est.held[L.H_SPINNING] == 1.0 and est.held[L.H_LOCKED] == 0.0
    u = np.empty(2)
    est.k.controls(est.held, est._k, u)
    assert u[L.OMEGA] == pytest.approx(20.0 / CAR.nominal_radius, rel=1e-15)
    assert wheels(est, est.t + 0.01, 20.0, 20.0) == 0  # grip again
    assert est.held[L.H_SPINNING] == 0.0
    assert est.ekf.x[L.R] == r0  # restored exactly: what R took in during the spin is dropped


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_fresh_gnss_speed_tells_a_braked_rear_from_a_spinning_front(backend):
    """Front 20 m/s, rear 15: the front spins, unless a fresh GNSS speed of 15 m/s says... the
    front is right (20: the rear is braked, a handbrake turn). A rear collapsed below lock_ratio
    of the front (8 m/s) is a locked rear without any GNSS speed; a stale one is not used."""
    cfg = FilterConfig()
    front, rolling, collapsed = 20.0, 15.0, 8.0
    assert front > cfg.spin_ratio * rolling + cfg.spin_margin and front > cfg.spin_ratio * collapsed + cfg.spin_margin
    assert rolling >= cfg.lock_ratio * front > collapsed
    est = started(backend, v=front)
    est.held[L.H_GNSS_SPEED] = front  # fresh, and says the front wheels are right
    est.held[L.H_GNSS_SPEED_T] = est.t
    assert wheels(est, est.t + 0.01, front, rolling) == 0
    assert est.held[L.H_SPINNING] == 0.0
    est.held[L.H_GNSS_SPEED_T] = est.t - 1.0  # stale: the wheels alone decide
    assert wheels(est, est.t + 0.01, front, collapsed) == 0
    assert est.held[L.H_SPINNING] == 0.0
    assert wheels(est, est.t + 0.01, front, rolling) == control.FLAG_SPIN
    assert est.held[L.H_SPINNING] == 1.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_blind_lock_decays_the_reference_at_lock_max_decel(backend):
    """All four wheels lock at 20 m/s: FLAG_LOCK once, and the reference speed the model is
    driven with falls by lock_max_decel x elapsed time, to 0 and no further."""
    est = started(backend)
    t = est.t
    assert wheels(est, t + 0.01, 0.0, 0.0) == control.FLAG_LOCK
    ref0 = est.held[L.H_REF_SPEED]
    assert ref0 == pytest.approx(20.0, abs=0.2)
    assert wheels(est, t + 0.51, 0.0, 0.0) == 0
    decel = est.cfg.lock_max_decel
    assert est.held[L.H_REF_SPEED] == pytest.approx(ref0 - decel * 0.5, rel=1e-12)
    assert wheels(est, t + 0.51 + 2 * ref0 / decel, 0.0, 0.0) == 0
    assert est.held[L.H_REF_SPEED] == 0.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_failed_prediction_steps_are_reset_and_counted(backend):
    """A covariance that cannot be propagated (not positive definite): each sub-step keeps the
    last good state and inflates P by reset_inflation; the code counts the resets."""
    est = Estimator(CAR, FilterConfig(backend=backend, max_step_s=0.05))
    est.t = T0
    est.ekf.P[:] = -np.eye(8)
    x0 = est.ekf.x.copy()
    code = wheels(est, T0 + 0.1, 10.0, 10.0)  # two sub-steps
    assert code >> control.RESETS_SHIFT == 2
    np.testing.assert_array_equal(est.ekf.P, -np.eye(8) * est.ekf.reset_inflation**2)
    assert est.ekf.x[L.X] == x0[L.X]


def test_steer_nonfinite_is_flagged_and_not_held():
    est = Estimator(CAR, FilterConfig(backend="numpy"))
    est.t = T0
    h = est.held
    args = step_args(est)
    assert est.k.apply_control(est.ekf.x, est.ekf.P, h, control.STEER, T0, T0, 0.03, 0.0, *args) == 0
    assert est.k.apply_control(est.ekf.x, est.ekf.P, h, control.STEER, T0, T0, math.nan, 0.0, *args) \
        == control.FLAG_NONFINITE
    assert h[L.H_DELTA] == 0.03


@pytest.mark.skipif("numba" not in BACKENDS, reason="numba not installed")
def test_backends_take_the_same_decisions_and_give_the_same_numbers():
    """A random drive of steer and wheel inputs with locks, spins, GNSS speeds fresh and stale,
    and NaN rear wheels: the compiled step and the CPython one agree on every flag and held
    value exactly, and on (x, P) to rounding."""
    rng = np.random.default_rng(11)
    seen = 0
    ests = [Estimator(CAR, FilterConfig(backend=b)) for b in ("numba", "numpy")]
    for e in ests:
        e.t = T0
    t = T0
    v = 15.0
    for i in range(3000):
        t += rng.uniform(0.001, 0.03)
        v = min(max(v + rng.normal(0, 0.5), 0.0), 40.0)
        mode = rng.integers(0, 6)
        front = {0: v, 1: 0.0, 2: v * 1.3 + 1, 3: v * rng.uniform(0.5, 1.1), 4: v, 5: math.nan}[mode]
        rear = v if mode != 4 else math.nan
        if i % 7 == 0:
            g = v + rng.normal(0, 0.3)
            g_t = t - rng.uniform(0, 1.0) if i % 2 else t  # fresh or, half the time, maybe stale
            for e in ests:
                e.held[L.H_GNSS_SPEED] = g
                e.held[L.H_GNSS_SPEED_T] = g_t
        kind = control.STEER if i % 3 == 0 else control.WHEELS
        a, b = (rng.uniform(-0.3, 0.3), 0.0) if kind == control.STEER else (front, rear)
        codes = []
        for e in ests:
            codes.append(e.k.apply_control(e.ekf.x, e.ekf.P, e.held, kind, e.t, t, a, b, *step_args(e)))
            e.t = t
        assert codes[0] == codes[1], i
        seen |= codes[0]
        h_nb, h_np = ests[0].held, ests[1].held
        for j in (L.H_LOCKED, L.H_SPINNING):
            assert h_nb[j] == h_np[j], (i, j)
        np.testing.assert_allclose(np.array(h_nb), np.array(h_np), rtol=1e-12, atol=1e-12, equal_nan=True)
        np.testing.assert_allclose(ests[0].ekf.x, ests[1].ekf.x, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(ests[0].ekf.P, ests[1].ekf.P, rtol=1e-9, atol=1e-12)
    # the drive took every path: a lock, a spin, a NaN front wheel
    assert seen & control.FLAG_LOCK and seen & control.FLAG_SPIN and seen & control.FLAG_NONFINITE
    assert np.isfinite(ests[0].ekf.x).all()


def test_initial_held_is_a_standing_car_with_nothing_measured():
    h = initial_held()
    assert len(h) == L.N_HELD
    assert h[L.H_LOCKED] == h[L.H_SPINNING] == 0.0
    assert math.isnan(h[L.H_REAR]) and math.isnan(h[L.H_GNSS_SPEED])
    assert h[L.H_GOOD_T] == -math.inf == h[L.H_GNSS_SPEED_T]


@pytest.mark.parametrize("backend", BACKENDS)
def test_apply_entries_records_applies_counts_and_stops_at_other_inputs(backend):
    """A run of rows through apply_entries: each row holds the state before its input, the
    filter ends where a call of apply_control per input takes it, the codes are counted into
    acc (a lock, a NaN wheel), and the run stops before the first row that is not a control."""
    from navd.estimator.history import OTHER, History

    a_est, b_est = started(backend), started(backend)
    rows = [(control.WHEELS, 20.0, 20.0), (control.STEER, 0.05, 0.0), (control.WHEELS, 2.0, 19.5),  # lock
            (control.WHEELS, math.nan, 19.0), (control.STEER, 0.02, 0.0), (OTHER, 0.0, 0.0),
            (control.WHEELS, 19.0, 19.0)]
    h = History(b_est.k.vector, capacity=16)
    for n, (kind, a, b) in enumerate(rows):
        h.push(None, kind, a, b, T0 + 0.5 + 0.01 * (n + 1))
    # the reference: one apply_control per input, the state before each kept
    before, codes = [], []
    for n, (kind, a, b) in enumerate(rows[:5]):
        e = a_est
        before.append((e.ekf.x.copy(), e.ekf.P.copy(), np.array(e.held, dtype=float), e.t))
        t = T0 + 0.5 + 0.01 * (n + 1)
        codes.append(e.k.apply_control(e.ekf.x, e.ekf.P, e.held, kind, e.t, t, a, b, *step_args(e)))
        e.t = t
    assert codes[2] & control.FLAG_LOCK and codes[3] == control.FLAG_NONFINITE
    acc = b_est.k.vector([0.0] * control.N_ACC)
    e = b_est
    stop, t_end, counted = e.k.apply_entries(e.ekf.x, e.ekf.P, e.held, e.t, h.kind, h.t, h.a, h.b, 0, h.hi, h.x,
                                             h.P, h.held, h.t_before, acc, *step_args(e))
    assert (stop, t_end, counted) == (5, a_est.t, True)
    np.testing.assert_array_equal(e.ekf.x, a_est.ekf.x)
    np.testing.assert_array_equal(e.ekf.P, a_est.ekf.P)
    for n, (x, P, held, t_before) in enumerate(before):
        np.testing.assert_array_equal(h.x[n], x)
        np.testing.assert_array_equal(h.P[n], P)
        np.testing.assert_array_equal(np.array(h.held[n], dtype=float), held)
        assert h.t_before[n] == t_before
    assert list(acc) == [1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # NONFINITE, LOCK, SPIN, RESETS, RESET_T, GAPS, GAP_T
    # from the OTHER row on, nothing is done
    assert e.k.apply_entries(e.ekf.x, e.ekf.P, e.held, e.t, h.kind, h.t, h.a, h.b, 5, h.hi, h.x, h.P, h.held,
                             h.t_before, acc, *step_args(e)) == (5, e.t, False)
