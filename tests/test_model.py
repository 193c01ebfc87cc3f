"""The vehicle model: every Jacobian against central finite differences, the straight-line
limit, and the tyre-force relaxation against the textbook linear bicycle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from navd.estimator import layout as L
from navd.estimator import model
from navd.estimator.model import VehicleParams

P = VehicleParams(a=1.2, b=1.4, mass=1500.0, relax=0.5)
PA = P.as_array()
# typical magnitudes of the states, to compare Jacobian entries on one scale
SCALE = np.array([1.0, 1.0, 0.1, 0.01, 1000.0, 1000.0, 1e4, 1e4])


def random_cases(n: int, seed: int = 7):
    """States and controls covering turning, straight driving (zero forces, zero steer),
    near-zero speed and steer angles up to 0.6 rad."""
    rng = np.random.default_rng(seed)
    for k in range(n):
        x = np.empty(L.N_STATE)
        x[L.X], x[L.Y] = rng.uniform(-2000, 2000, 2)
        x[L.NU] = rng.uniform(-math.pi, math.pi)
        x[L.R] = rng.uniform(0.25, 0.40)
        x[L.FYF], x[L.FYR] = rng.uniform(-5000, 5000, 2)
        x[L.CAF], x[L.CAR] = rng.uniform(3e4, 2e5, 2)
        u = np.array([rng.uniform(-0.6, 0.6), rng.uniform(0.0, 120.0)])
        kind = k % 4
        if kind == 0:  # straight: no steer, no forces, the rho -> 0 limit
            u[L.DELTA] = 0.0
            x[L.FYF] = x[L.FYR] = 0.0
        elif kind == 1:  # near zero speed
            u[L.OMEGA] = rng.uniform(0.0, 0.3)
        elif kind == 2:  # nearly straight: tiny curvature, the series branch of the arc
            u[L.DELTA] = rng.uniform(-1e-4, 1e-4)
            x[L.FYF] = rng.uniform(-5, 5)
            x[L.FYR] = x[L.FYF] * P.a / P.b
        dt = float(rng.choice([0.001, 0.01, 0.05]))
        yield x, u, dt


def fd_jacobian(fun, x: np.ndarray, m: int) -> np.ndarray:
    J = np.empty((m, L.N_STATE))
    for j in range(L.N_STATE):
        h = 1e-6 * SCALE[j]
        xp = x.copy()
        xm = x.copy()
        xp[j] += h
        xm[j] -= h
        J[:, j] = (fun(xp) - fun(xm)) / (2 * h)
    return J


def rel_err(J: np.ndarray, Jfd: np.ndarray, row_scale: np.ndarray) -> float:
    """Frobenius norm of the difference relative to the Jacobian, both in scaled units."""
    A = J * SCALE[None, :] / row_scale[:, None]
    B = Jfd * SCALE[None, :] / row_scale[:, None]
    den = np.linalg.norm(A)
    return float(np.linalg.norm(A - B) / den) if den > 0 else float(np.linalg.norm(A - B))


def test_process_jacobian_matches_finite_differences():
    worst = 0.0
    n = 0
    for x, u, dt in random_cases(1200):
        xo = np.empty(L.N_STATE)
        F = np.empty((L.N_STATE, L.N_STATE))
        model.f_and_jac(x, u, dt, PA, xo, F)
        Fd = fd_jacobian(lambda xx: model.f(xx, u, dt, P), x, L.N_STATE)
        worst = max(worst, rel_err(F, Fd, SCALE))
        n += 1
    assert n >= 1000
    assert worst < 1e-6, worst


def _speed(x, u, p, z_out, H_out):
    """Speed over ground of G and its gradient: ``_beta_grad``'s second row, which ``derived``
    takes for the speed's variance (an observation model of its own no estimator step uses)."""
    g = np.empty((2, L.N_STATE))
    _, z_out[0] = model._beta_grad(x, u, p, g)
    H_out[0] = g[1]


OBS = {
    "pose": (model.h_pose, 3, np.array([1.0, 1.0, 0.1])),
    "speed": (_speed, 1, np.array([1.0])),
    "heading": (model.h_heading, 1, np.array([0.1])),
}


@pytest.mark.parametrize("kind", sorted(OBS))
def test_observation_jacobians(kind):
    h, m, rs = OBS[kind]

    def hx(xx, u):
        z = np.empty(m)
        H = np.empty((m, L.N_STATE))
        h(xx, u, PA, z, H)
        return z, H

    worst = 0.0
    for x, u, _ in random_cases(1000, seed=11):
        _, H = hx(x, u)
        Hd = fd_jacobian(lambda xx: hx(xx, u)[0], x, m)
        worst = max(worst, rel_err(H, Hd, rs))
    assert worst < 1e-6, worst


def test_gnss_lever_arm_jacobian_and_geometry():
    lever = np.array([1.5, -0.4])

    def hx(xx, u):
        z = np.empty(2)
        H = np.empty((2, L.N_STATE))
        model.h_gnss_position(xx, u, PA, lever, z, H)
        return z, H

    worst = 0.0
    for x, u, _ in random_cases(1000, seed=13):
        _, H = hx(x, u)
        Hd = fd_jacobian(lambda xx: hx(xx, u)[0], x, 2)
        worst = max(worst, rel_err(H, Hd, np.ones(2)))
    assert worst < 1e-6, worst
    # geometry: heading north (psi = pi/2 with beta = 0), antenna 1.5 m ahead, 0.4 m right
    x = np.array([10.0, 20.0, math.pi / 2, 0.3, 0.0, 0.0, 1e5, 1e5])
    z, _ = hx(x, np.array([0.0, 10.0]))
    np.testing.assert_allclose(z, [10.0 + 0.4, 20.0 + 1.5], atol=1e-12)


def test_straight_line_limit_is_continuous():
    """f as curvature -> 0 must approach the straight line smoothly, with no jump at the
    switch between the series and the closed form of the arc."""
    x = np.array([0.0, 0.0, 0.7, 0.3, 0.0, 0.0, 1e5, 1e5])
    dt = 0.01
    omega = 100.0  # 30 m/s
    straight = model.f(x, np.array([0.0, omega]), dt, P)
    v = 0.3 * omega
    np.testing.assert_allclose(straight[:2], [v * dt * math.cos(0.7), v * dt * math.sin(0.7)], rtol=1e-15, atol=1e-15)
    # sweep s = rho*V*dT across the series/closed-form switch at |s| = 0.1
    for s in np.concatenate([np.linspace(0.099, 0.101, 101), -np.linspace(0.099, 0.101, 101)]):
        S, C, dS, dC = model.arc_sc(float(s))
        assert S == pytest.approx(math.sin(s) / s, rel=1e-14)
        assert C == pytest.approx((1 - math.cos(s)) / s, rel=1e-11)
        assert dS == pytest.approx((s * math.cos(s) - math.sin(s)) / s**2, rel=1e-10)
        assert dC == pytest.approx((s * math.sin(s) - (1 - math.cos(s))) / s**2, rel=1e-10)
    # and the series at small s against high-precision references
    for s in (1e-12, 1e-6, 1e-3, 0.05):
        S, C, _, _ = model.arc_sc(s)
        assert S == pytest.approx(math.sin(s) / s, rel=1e-15)
        assert C == pytest.approx(2 * math.sin(s / 2) ** 2 / s, rel=1e-15)


def _sweep():
    """Speeds 5-35 m/s and steer angles 0.005-0.1 rad, kept to lateral accelerations up to
    4 m/s^2: the linear tyre region that the textbook formula describes."""
    caf, car = 80000.0, 90000.0
    for speed in (5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0):
        for delta in (0.005, 0.01, 0.02, 0.05, 0.1):
            r = model.textbook_turn_radius(P, caf, car, speed, delta)
            if speed**2 / r <= 4.0:
                yield speed, delta


SWEEP = list(_sweep())


def test_sweep_is_wide():
    assert len(SWEEP) >= 20
    assert {s for s, _ in SWEEP} == {5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0}


@pytest.mark.parametrize("speed,delta", SWEEP)
def test_force_relaxation_reaches_textbook_turn_radius(speed, delta):
    """Hold steer and wheel speed: the relaxation of the tyre forces must settle on the steady
    turn of the linear bicycle model, within 1 %."""
    caf, car = 80000.0, 90000.0
    x = np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.0, caf, car])
    u = np.array([delta, speed / 0.3])
    for _ in range(3000):
        x = model.f(x, u, 0.01, P)
    _, _, _, rho, v, _ = model.aux(x, u, PA)
    r_model = 1.0 / rho
    r_book = model.textbook_turn_radius(P, caf, car, v, delta)
    assert abs(r_model / r_book - 1.0) < 0.01, (r_model, r_book)


def test_relaxation_example_from_design_page():
    """process-model.md: m=1500, a=1.2, b=1.4, C=80/90 kN/rad, delta=0.05, V=20 m/s settles on
    71.3 m against the textbook 71.2 m."""
    x = np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 80000.0, 90000.0])
    u = np.array([0.05, 20.0 / 0.3])
    for _ in range(2000):
        x = model.f(x, u, 0.01, P)
    _, _, _, rho, v, _ = model.aux(x, u, PA)
    assert 1.0 / rho == pytest.approx(71.3, abs=0.15)
    assert model.textbook_turn_radius(P, 80000.0, 90000.0, 20.0, 0.05) == pytest.approx(71.2, abs=0.1)


def test_antenna_velocity_jacobian_and_lever_arm_effect():
    lever = np.array([0.8, 0.3])

    def hx(xx, u):
        z = np.empty(2)
        H = np.empty((2, L.N_STATE))
        model.h_gnss_velocity(xx, u, PA, lever, z, H)
        return z, H

    worst = 0.0
    for x, u, _ in random_cases(1000, seed=17):
        u[L.OMEGA] = max(u[L.OMEGA], 10.0)  # the course is singular at a standstill
        _, H = hx(x, u)
        Hd = fd_jacobian(lambda xx: hx(xx, u)[0], x, 2)
        worst = max(worst, rel_err(H, Hd, np.array([0.1, 1.0])))
    assert worst < 1e-6, worst
    # a junction turn: steady 5 m/s, 0.2 rad of steer, no tyre forces for simplicity:
    # the antenna 0.8 m ahead moves at v + yaw x r, its course turned by atan(yaw*0.8/5)
    x = np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 1e5, 1e5])
    u = np.array([0.2, 5.0 / 0.3])
    _, _, beta, _, v, yaw = model.aux(x, u, PA)
    z, _ = hx(x, u)
    lv = np.array([0.8, 0.0])
    zz = np.empty(2)
    model.h_gnss_velocity(x, u, PA, lv, zz, np.empty((2, L.N_STATE)))
    psi = -beta
    ve = v - yaw * 0.8 * math.sin(psi)
    vn = yaw * 0.8 * math.cos(psi)
    assert zz[0] == pytest.approx(math.atan2(vn, ve), abs=1e-12)
    assert math.degrees(zz[0]) > 3.0  # the effect a course of nu alone would miss


def test_derived_matches_the_observation_models():
    """``derived`` (one call per output step) gives what the observation models and their
    Jacobians give: heading and its variance H P H^T, speed variance, antenna position."""
    rng = np.random.default_rng(23)
    lever = np.array([0.8, -0.2])
    for x, u, _ in random_cases(200, seed=29):
        A = rng.normal(size=(8, 8))
        P = A @ A.T * 0.01
        d = np.empty(len(model.DERIVED))
        model.derived(x, u, PA, lever, P, d)
        z = np.empty(1)
        H = np.empty((1, L.N_STATE))
        model.h_heading(x, u, PA, z, H)
        assert d[6] == pytest.approx(math.remainder(z[0], 2 * math.pi), abs=1e-12)
        assert d[7] == pytest.approx(float(H[0] @ P @ H[0]), rel=1e-10, abs=1e-15)
        _speed(x, u, PA, z, H)
        assert d[4] == pytest.approx(z[0], rel=1e-12, abs=1e-12)
        assert d[8] == pytest.approx(float(H[0] @ P @ H[0]), rel=1e-10, abs=1e-15)
        z2 = np.empty(2)
        model.h_gnss_position(x, u, PA, lever, z2, np.empty((2, L.N_STATE)))
        np.testing.assert_allclose(d[9:11], z2, rtol=1e-13, atol=1e-9)


def test_the_numpy_backends_step_on_floats_gives_the_bits_of_the_step_on_arrays():
    """kernels._np_f_and_jac runs the model on Python floats (x.tolist()): the same bits as
    on the arrays' numpy scalars, for every case; and where a float division by zero would
    raise (C_af = 0), the inf and NaN the arrays give."""
    from navd.estimator.backends.select import _np_f_and_jac

    cases = [(x, u) for x, u, _ in random_cases(400, seed=3)]
    x0, u0 = cases[0]
    bad = x0.copy()
    bad[L.CAF] = 0.0
    bad_u = u0.copy()
    bad_u[L.DELTA] = 0.1  # delta - F_yf / C_af: the division by zero
    cases.append((bad, bad_u))
    with pytest.raises(ZeroDivisionError):  # on floats it raises: the fallback is what runs
        model.f_and_jac(bad.tolist(), bad_u.tolist(), 0.01, PA.tolist(), np.empty(L.N_STATE),
                        np.empty((L.N_STATE, L.N_STATE)))
    for x, u in cases:
        for dt in (0.0, 0.001, 0.05):
            want_x, want_F = np.empty(L.N_STATE), np.empty((L.N_STATE, L.N_STATE))
            got_x, got_F = np.full(L.N_STATE, 7.0), np.full((L.N_STATE, L.N_STATE), 7.0)
            with np.errstate(all="ignore"):
                model.f_and_jac(x, u, dt, PA, want_x, want_F)
                _np_f_and_jac(x, u, dt, PA, got_x, got_F)
            assert want_x.tobytes() == got_x.tobytes() and want_F.tobytes() == got_F.tobytes(), (x, u, dt)
    assert not np.isfinite(want_F).all()  # the last case did divide by zero
