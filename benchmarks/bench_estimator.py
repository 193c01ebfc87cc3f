"""Microseconds per full EKF step: model, Jacobians, predict and a 3-element update.

Side by side in one process, over the same drive (same states, controls and observations):

* navd, compiled kernels (numba), the path ``navd.estimator.core`` uses;
* navd, the pure-numpy fallback;
* filterpy's ``ExtendedKalmanFilter`` with the *same* model functions (navd's compiled ones, so
  the comparison is of the filter machinery, not of two model implementations);
* filterpy with the model under plain CPython (what a filterpy user writing the model in Python
  would get).

Also the whole core step (``Estimator.process`` of a steer angle, wheel speeds and a pose
observation, with the rewind history kept). Figures are medians of per-step timings over
``--steps`` steps (default 20,000) after a warm-up. The last line is the headline:
``speedup_vs_filterpy: N.NN`` (filterpy with the same model / navd compiled).

    python benchmarks/bench_estimator.py [--steps N]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from navd.estimator.backends import select as kernels
from navd.estimator.core import CarModel, Estimator, FilterConfig
from navd.estimator.ekf import ExtendedKalmanFilter
from navd.estimator.inputs import PoseObservation, SteerAngle, WheelSpeeds
from navd.estimator.model import VehicleParams

DT = 0.01
PARAMS = VehicleParams(1.2, 1.4, 1500.0, 0.5)
PA = PARAMS.as_array()
Q = np.diag(np.array([0.05, 0.05, 0.01, 2e-4, 3000, 3000, 3000, 3000]) ** 2 * DT)
RM = np.diag([0.25, 0.25, 4e-4])


def make_drive(n: int):
    rng = np.random.default_rng(1)
    us = np.empty((n, 2))
    zs = np.empty((n, 3))
    for k in range(n):
        us[k] = (0.05 * math.sin(0.3 * k * DT), 60.0)
        zs[k] = (k * 0.2 + rng.normal(0, 0.5), rng.normal(0, 0.5), rng.normal(0, 0.02))
    return us, zs


def x0():
    return np.array([0.0, 0.0, 0.0, 0.31, 0.0, 0.0, 90000.0, 100000.0])


def P0():
    return np.diag([1.0, 1.0, 0.01, 1e-4, 1e5, 1e5, 1e8, 1e8])


def bench_navd(k: kernels.Kernels, us, zs) -> list[float]:
    f = ExtendedKalmanFilter(x0(), P0(), kernels=k)
    F = np.empty((8, 8))
    qdiag = np.diag(Q) / DT
    hx = np.empty(3)
    H = np.empty((3, 8))
    out = []
    clock = time.perf_counter_ns
    for u, z in zip(us, zs):
        t0 = clock()
        # the core's path: model, Jacobian and covariance prediction in one fused kernel
        f.predict_with(k.predict_step, u, DT, PA, qdiag, F)
        k.h_pose(f.x, u, PA, hx, H)
        f.update("pose", 0.0, z, hx, H, RM, angles=(2,), gate_prob=1.0)
        out.append(clock() - t0)
    return out


def bench_filterpy(k: kernels.Kernels, us, zs) -> list[float]:
    from filterpy.kalman import ExtendedKalmanFilter as FPEKF

    ekf = FPEKF(dim_x=8, dim_z=3)
    ekf.x = x0().reshape(8, 1)
    ekf.P = P0()
    ekf.Q = Q
    ekf.R = RM
    xo = np.empty(8)
    F = np.empty((8, 8))
    state = {}

    def predict_x(u):
        k.f_and_jac(ekf.x.ravel(), u, DT, PA, xo, F)
        ekf.x = xo.reshape(8, 1).copy()

    def hjac(x, u):
        hx = np.empty(3)
        H = np.empty((3, 8))
        k.h_pose(x.ravel(), u, PA, hx, H)
        state["hx"] = hx
        return H

    def hfun(x, u):
        return state["hx"].reshape(3, 1)

    def residual(a, b):
        y = a - b
        y[2] = (y[2] + math.pi) % (2 * math.pi) - math.pi
        return y

    ekf.predict_x = predict_x
    out = []
    clock = time.perf_counter_ns
    for u, z in zip(us, zs):
        t0 = clock()
        # filterpy's predict() calls predict_x(u) and then P = F P F' + Q with ekf.F
        k.f_and_jac(ekf.x.ravel(), u, DT, PA, xo, F)
        ekf.F = F
        ekf.predict(u)
        ekf.update(z.reshape(3, 1), hjac, hfun, args=(u,), hx_args=(u,), residual=residual)
        out.append(clock() - t0)
    return out


def bench_core(backend: str, n: int) -> list[float]:
    car = CarModel(1.2, 1.4, 1500.0, 0.31)
    est = Estimator(car, FilterConfig(backend=backend))
    rng = np.random.default_rng(2)
    t0s = 1.8e9
    out = []
    clock = time.perf_counter_ns
    for k in range(n):
        t = t0s + k * DT
        s = SteerAngle(t, 0.05 * math.sin(0.3 * k * DT))
        w = WheelSpeeds(t, 18.6, 18.6, 18.6, 18.6)
        p = PoseObservation(t, k * 0.186 + rng.normal(0, 0.5), rng.normal(0, 0.5), rng.normal(0, 0.02), 0.5, 0.02)
        c0 = clock()
        est.process(s)
        est.process(w)
        est.process(p)
        out.append(clock() - c0)
    return out


def med_us(ns: list[float], warm: int) -> float:
    return statistics.median(ns[warm:]) / 1000.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=20000)
    args = ap.parse_args()
    n = max(args.steps, 10000)
    warm = 500
    us, zs = make_drive(n + warm)
    nb = kernels.numba_kernels()
    npk = kernels.get_kernels("numpy")
    rows = []
    if nb is not None:
        bench_navd(nb, us[:50], zs[:50])  # compile / load the cache outside the timing
        navd_fast = med_us(bench_navd(nb, us, zs), warm)
        rows.append(("navd step, numba kernels", navd_fast))
    navd_np = med_us(bench_navd(npk, us, zs), warm)
    rows.append(("navd step, numpy fallback", navd_np))
    model_k = nb if nb is not None else npk
    fp_same = med_us(bench_filterpy(model_k, us, zs), warm)
    rows.append((f"filterpy EKF, same model ({model_k.name})", fp_same))
    fp_py = med_us(bench_filterpy(npk, us[: n // 4 + warm], zs[: n // 4 + warm]), warm)
    rows.append(("filterpy EKF, model in CPython", fp_py))
    core = med_us(bench_core("auto", n // 2 + warm), warm)
    rows.append(("navd core: steer + wheels + pose (Estimator.process x3)", core))
    print(f"median of per-step timings, {n} steps (filterpy/CPython model: {n // 4}), after {warm} warm-up")
    for name, v in rows:
        print(f"  {name:58s} {v:8.2f} us")
    navd_best = navd_fast if nb is not None else navd_np
    print(f"ratio filterpy(same model) / navd numpy fallback: {fp_same / navd_np:.2f}")
    print(f"ratio filterpy(CPython model) / navd: {fp_py / navd_best:.2f}")
    print(f"speedup_vs_filterpy: {fp_same / navd_best:.2f}")


if __name__ == "__main__":
    main()
