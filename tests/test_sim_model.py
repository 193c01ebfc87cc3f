"""The simulator's car against its own physics: linearisation, start from rest, spin, lock."""

from __future__ import annotations

import math

import numpy as np
import pytest

from navd.sim import vehicle as V
from navd.sim.gnss import WGS84_A, WGS84_E2, _enu_to_wgs84

CAR = V.CarParams()


def _run(duration, delta, v_target, mu=1.0, drive=-1.0, brake_f=-1.0, v0=None):
    n = int(round(duration / V.DT))
    ones = np.ones(n + 1)
    s0 = np.zeros(V.N_S)
    if v0 is not None:  # start rolling straight at v0
        s0[V.VX] = v0
        s0[V.WF] = s0[V.WR] = v0 / (CAR.R0 * (1 + CAR.kR * v0 * v0))
    return V.integrate(s0, n, delta * ones, v_target * ones, 0 * ones, brake_f * ones, -ones,
                       drive * ones, mu * ones, 0 * ones, CAR.vector(), 0.0)


@pytest.mark.parametrize("v,delta", [(10.0, 0.02), (20.0, 0.01), (25.0, 0.006)])
def test_steady_cornering_matches_linear_bicycle(v, delta):
    out = _run(12.0, delta, v, v0=v)
    last = out[-1]
    L = CAR.a + CAR.b
    fzf, fzr = CAR.static_loads()
    caf, car = CAR.cornering_stiffness(fzf), CAR.cornering_stiffness(fzr, rear=True)
    k_us = CAR.mass / L * (CAR.b / caf - CAR.a / car)  # rad per m/s^2
    u = last[V.RC["vx"]]
    r_lin = u * delta / (L + k_us * u * u)
    ay = u * r_lin
    af_lin = CAR.mass * ay * CAR.b / (L * caf)
    ar_lin = CAR.mass * ay * CAR.a / (L * car)
    assert last[V.RC["yaw_rate"]] == pytest.approx(r_lin, rel=0.02)
    assert last[V.RC["alpha_f"]] == pytest.approx(af_lin, rel=0.03)
    assert last[V.RC["alpha_r"]] == pytest.approx(ar_lin, rel=0.03)
    # settled: a steady turn, not a transient
    assert abs(out[-1000, V.RC["yaw_rate"]] - last[V.RC["yaw_rate"]]) < 1e-4


def test_starts_from_rest_and_stands_still():
    n = 20000
    t = np.arange(n + 1) * V.DT
    vt = np.clip((t - 2.0) * 2.0, 0.0, 10.0)
    vt[t > 14] = 0.0
    ones = np.ones(n + 1)
    out = V.integrate(np.zeros(V.N_S), n, 0 * ones, vt, np.gradient(vt, t), -ones, -ones, -ones,
                      ones, 0 * ones, CAR.vector(), 0.0)
    assert np.isfinite(out).all()
    spd = np.hypot(out[:, V.RC["vx"]], out[:, V.RC["vy"]])
    assert spd[t < 2.0].max() == 0.0  # at rest: exactly still, no numerical creep
    assert spd[(t > 11.0) & (t < 13.0)].mean() == pytest.approx(10.0, abs=0.3)
    assert spd[-1] < 0.01 and out[-1, V.RC["omega_f"]] == 0.0
    assert out[:, V.RC["omega_f"]].min() >= 0.0


def test_wheel_spin_on_low_friction_and_lock_under_brake():
    spin = _run(2.0, 0.0, 30.0, mu=0.3, drive=2000.0)  # far above 0.3 * 8 kN * 0.31 m
    assert spin[-1, V.RC["kappa_f"]] > 0.5
    lock = _run(2.0, 0.0, 20.0, brake_f=5000.0, v0=20.0)
    assert lock[-1, V.RC["omega_f"]] == 0.0
    assert lock[-1, V.RC["kappa_f"]] == pytest.approx(-1.0)
    # the locked front axle slides: friction below the peak, near sin(C pi/2) = 0.77 of mu*Fz
    fz = lock[-1, V.RC["F_zf"]]
    bs = CAR.mf_B * 1.0 / CAR.kappa_peak
    mf = math.sin(CAR.mf_C * math.atan(bs - CAR.mf_E * (bs - math.atan(bs))))
    assert -lock[-1, V.RC["F_xf"]] == pytest.approx(fz * mf, rel=0.01)
    assert 0.75 < mf < 0.82


def test_rolling_radius_grows_with_speed():
    out = _run(3.0, 0.0, 26.8, v0=26.8)
    r = out[-1, V.RC["R_roll"]]
    assert r == pytest.approx(CAR.R0 * (1 + CAR.kR * 26.8**2), rel=1e-3)
    assert 1.001 < r / CAR.R0 < 1.005


def test_enu_to_wgs84_against_radii_of_curvature():
    lat0, lon0 = 51.752, -1.2577
    s = math.sin(math.radians(lat0))
    m_rad = WGS84_A * (1 - WGS84_E2) / (1 - WGS84_E2 * s * s) ** 1.5
    n_rad = WGS84_A / math.sqrt(1 - WGS84_E2 * s * s)
    lat, lon, h = _enu_to_wgs84([0.0, 100.0], [100.0, 0.0], [0.0, 0.0], lat0, lon0, 60.0)
    assert (lat[0] - lat0) == pytest.approx(math.degrees(100.0 / m_rad), rel=1e-5)
    assert (lon[1] - lon0) == pytest.approx(math.degrees(100.0 / (n_rad * math.cos(math.radians(lat0)))), rel=1e-5)
    assert h[0] == pytest.approx(60.0 + 100.0**2 / (2 * m_rad), abs=1e-4)  # the plane leaves the ellipsoid
