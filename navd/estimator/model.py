"""Julier & Durrant-Whyte's 8-state vehicle process model, and its observation models.

Pure functions: no state, no I/O. Each function has its analytic Jacobian beside it, and the
tests check every Jacobian against central finite differences.

The state layout is in :mod:`navd.estimator.layout`; the equations are restated (with the ones the scan of
the paper lost, re-derived) in ``shared/design/process-model.md``. Equation numbers below are the
paper's.

Why the functions are written in scalar ``math`` and explicit loops, not numpy expressions:
an 8-state step is dominated by per-call overhead, and this form is also what numba compiles
(``navd.estimator.backends.jit`` compiles these very functions when numba is installed). Without numba the
same source runs under CPython and gives the same numbers, only slower.

Two simplifications of the model, each derived rather than guessed:

* With ``G = R*omega*cos(delta)`` (the front wheel's ground speed projected on the body) and
  ``T = tan(delta - alpha_f) + tan(alpha_r)``, the course rate is ``rho*V_G = G*T/(a+b)`` and the
  centripetal term of the force balance is ``m*V_G^2*rho*cos(beta) = m*G^2*T/(a+b)``: cos(beta)
  cancels in both. That removes a division and makes the Jacobians shorter.
* The relaxation (24) with a fixed Omega = lambda*inv(A(delta=0)) (the design page's choice)
  diverges once the stiffnesses are low or the speed high: the centripetal demand b depends on
  the forces through the slip angles, with a loop gain
  ``kappa = m*G^2/L^2 * (b*sec^2(delta-alpha_f)/C_af - a*sec^2(alpha_r)/C_ar)`` (the understeer
  term K*V^2/L of the linear bicycle). The iteration's slow eigenvalue is
  ``1 - lambda_e*(1 + kappa)``: with lambda = 0.5 and C_af = 16 kN/rad at 15 m/s (a wet front
  slide) it is -1.2 and the forces oscillate without bound. navd uses
  ``lambda_e = lambda / sqrt(1 + kappa^2)``, smooth in the state, which keeps that eigenvalue in
  (-0.42, 1) for every kappa and lambda <= 1, and equals lambda at kappa = 0.
* The arc (19)-(20) is written as ``x += D*(cos(nu)*S(s) - sin(nu)*C(s))``,
  ``y += D*(sin(nu)*S(s) + cos(nu)*C(s))`` with ``s = rho*V_G*dT``, ``D = V_G*dT``,
  ``S(s) = sin(s)/s`` and ``C(s) = (1 - cos(s))/s``. S and C (and their derivatives) are entire
  functions: below |s| = 0.1 they are evaluated by their Taylor series (terms to s^12, error
  below 1e-17), above it in closed form; the two agree to rounding at the switch, so the
  straight-line limit rho -> 0 has no branch that jumps and no 0/0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from navd.estimator.layout import CAF, CAR, DELTA, FYF, FYR, N_STATE, NU, OMEGA, R, X, Y

# Below this |s| (radians of course change in one step) the arc functions use their series.
_SERIES_LIMIT = 0.1


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """Constants of the two-wheel model.

    a, b: distances (m) from the centre of mass G to the front and rear axle; mass (kg);
    relax: the relaxation gain lambda of (24), 0 < lambda <= 1 (1 = reach the force equilibrium
    of the current turn in one step).
    """

    a: float = 1.2
    b: float = 1.4
    mass: float = 1500.0
    relax: float = 0.5

    def as_array(self) -> np.ndarray:
        """The packed parameter vector the kernels take: [a, b, mass, relax]."""
        return np.array([self.a, self.b, self.mass, self.relax], dtype=np.float64)


# --------------------------------------------------------------------------------------------
# The arc functions S(s) = sin(s)/s, C(s) = (1 - cos s)/s and their derivatives.


def arc_sc(s: float) -> tuple[float, float, float, float]:
    """Return S(s), C(s), S'(s), C'(s), accurate for every s including 0."""
    if abs(s) < _SERIES_LIMIT:
        s2 = s * s
        # S = sum (-1)^k s^2k / (2k+1)!,  C = sum (-1)^k s^(2k+1) / (2k+2)!
        S = 1.0 + s2 * (-1.0 / 6 + s2 * (1.0 / 120 + s2 * (-1.0 / 5040 + s2 * (1.0 / 362880 + s2 * (-1.0 / 39916800)))))
        C = s * (0.5 + s2 * (-1.0 / 24 + s2 * (1.0 / 720 + s2 * (-1.0 / 40320 + s2 * (1.0 / 3628800 + s2 * (-1.0 / 479001600))))))
        dS = s * (-1.0 / 3 + s2 * (1.0 / 30 + s2 * (-1.0 / 840 + s2 * (1.0 / 45360 + s2 * (-1.0 / 3991680)))))
        dC = 0.5 + s2 * (-1.0 / 8 + s2 * (1.0 / 144 + s2 * (-1.0 / 5760 + s2 * (1.0 / 403200 + s2 * (-1.0 / 43545600)))))
        return S, C, dS, dC
    sn = math.sin(s)
    cs = math.cos(s)
    half = math.sin(0.5 * s)
    S = sn / s
    C = 2.0 * half * half / s  # 1 - cos s without cancellation
    dS = (cs - S) / s
    dC = (sn - C) / s
    return S, C, dS, dC


# --------------------------------------------------------------------------------------------
# Auxiliary quantities (9), (10), (14), (15).


def aux(x: np.ndarray, u: np.ndarray, p: np.ndarray) -> tuple[float, float, float, float, float, float]:
    """Return (alpha_f, alpha_r, beta, rho, V_G, yaw_rate) for state x and controls u.

    alpha_f, alpha_r: slip angles (rad); beta: attitude angle nu - psi (rad); rho: path
    curvature of G (1/m, positive = left); V_G: speed of G (m/s); yaw_rate (rad/s) of the steady
    turn (the course rate rho*V_G).
    """
    a = p[0]
    b = p[1]
    L = a + b
    af = x[FYF] / x[CAF]
    ar = x[FYR] / x[CAR]
    tf = math.tan(u[DELTA] - af)
    tr = math.tan(ar)
    q = (b * tf - a * tr) / L
    root = math.sqrt(1.0 + q * q)  # = 1/cos(beta)
    T = tf + tr
    G = x[R] * u[OMEGA] * math.cos(u[DELTA])
    beta = math.atan(q)
    rho = T / (L * root)
    return af, ar, beta, rho, G * root, G * T / L


# --------------------------------------------------------------------------------------------
# The slip-angle terms every function below shares, and their partial derivatives.


def _slip_partials(x: np.ndarray, u: np.ndarray, d_out: np.ndarray) -> tuple[float, float, float, float, float]:
    """Return (G, tf, tr, sec2f, sec2r) with G = R*omega*cos(delta) (the front wheel's ground
    speed along the body), tf = tan(delta - alpha_f), tr = tan(alpha_r) and sec2 = 1 + tan^2;
    write their partials into ``d_out`` (3 x 8): row 0 dG/dx, row 1 d tf/dx, row 2 d tr/dx.
    Only R, F_yf, F_yr, C_af and C_ar move them (alpha = F/C)."""
    delta = u[DELTA]
    omega = u[OMEGA]
    fyf = x[FYF]
    fyr = x[FYR]
    caf = x[CAF]
    car = x[CAR]
    cd = math.cos(delta)
    tf = math.tan(delta - fyf / caf)
    tr = math.tan(fyr / car)
    sec2f = 1.0 + tf * tf
    sec2r = 1.0 + tr * tr
    # a slice, not a loop of element writes: on the numpy backend each element write is a
    # numpy call (24 of them cost ~5 us); numba compiles either to the same loop
    d_out[:, :] = 0.0
    d_out[0, R] = omega * cd
    d_out[1, FYF] = -sec2f / caf
    d_out[1, CAF] = sec2f * fyf / (caf * caf)
    d_out[2, FYR] = sec2r / car
    d_out[2, CAR] = -sec2r * fyr / (car * car)
    return x[R] * omega * cd, tf, tr, sec2f, sec2r


#: the state columns the slip terms depend on (all others enter f only through the arc)
_SLIP_COLS = (R, FYF, FYR, CAF, CAR)


# --------------------------------------------------------------------------------------------
# The process model f and its Jacobian F = df/dx.


def f_and_jac(x: np.ndarray, u: np.ndarray, dt: float, p: np.ndarray, x_out: np.ndarray, F_out: np.ndarray) -> None:
    """One step of the discrete-time model (19)-(21), (24): writes f(x, u, dt) into ``x_out``
    and df/dx into ``F_out`` (8x8). ``p`` is ``VehicleParams.as_array()``.

    Tyre forces are held over the step for the kinematics (the paper's scheme); the forces then
    take one relaxation step towards the equilibrium of the current turn with
    Omega = lambda_e * inv(A(delta=0)), lambda_e made safe for every stiffness (module docstring).
    """
    # long: the step and its Jacobian share every intermediate; one pass computes both
    a = p[0]
    b = p[1]
    m = p[2]
    lam = p[3]
    L = a + b

    delta = u[DELTA]
    nu = x[NU]
    Rr = x[R]
    fyf = x[FYF]
    fyr = x[FYR]
    caf = x[CAF]
    car = x[CAR]

    cd = math.cos(delta)
    dsl = np.empty((3, N_STATE))
    G, tf, tr, sec2f, sec2r = _slip_partials(x, u, dsl)
    q = (b * tf - a * tr) / L
    root = math.sqrt(1.0 + q * q)
    T = tf + tr
    s = dt * G * T / L  # course change over the step (rad)
    D = dt * G * root  # distance travelled by G over the step (m)
    S, C, dS, dC = arc_sc(s)
    cn = math.cos(nu)
    sn = math.sin(nu)
    P_ = cn * S - sn * C
    Q_ = sn * S + cn * C
    b1 = m * G * G * T / L  # m V_G^2 rho cos(beta), see module docstring
    r1 = b1 - (cd * fyf + fyr)
    r2 = -(a * cd * fyf - b * fyr)
    # The relaxation gain, made safe for every speed and stiffness (see the module docstring):
    # kappa is the loop gain of the centripetal demand through the slip angles.
    mg2 = m * G * G / (L * L)
    ks = b * sec2f / caf - a * sec2r / car
    kappa = mg2 * ks
    root_k = math.sqrt(1.0 + kappa * kappa)
    lam_e = lam / root_k
    k = lam_e / L
    rf = b * r1 + r2
    rr = a * r1 - r2

    x_out[X] = x[X] + D * P_
    x_out[Y] = x[Y] + D * Q_
    x_out[NU] = nu + s
    x_out[R] = Rr
    x_out[FYF] = fyf + k * rf
    x_out[FYR] = fyr + k * rr
    x_out[CAF] = caf
    x_out[CAR] = car

    # ---- Jacobian. Start from identity; fill the columns of nu, R, F_yf, F_yr, C_af, C_ar.
    F_out[:, :] = 0.0  # a slice: see _slip_partials
    for i in range(N_STATE):
        F_out[i, i] = 1.0

    # column nu: only the arc depends on it
    F_out[X, NU] = D * (-sn * S - cn * C)
    F_out[Y, NU] = D * (cn * S - sn * C)

    dPds = cn * dS - sn * dC
    dQds = sn * dS + cn * dC
    # The five remaining columns share one pattern: each moves G, tan(delta-alpha_f) or
    # tan(alpha_r); propagate those three derivatives through s, q, D and b1.
    for col in _SLIP_COLS:
        dG = dsl[0, col]
        dtf = dsl[1, col]
        dtr = dsl[2, col]
        dT = dtf + dtr
        ds = dt * (dG * T + G * dT) / L
        dq = (b * dtf - a * dtr) / L
        dD = dt * (dG * root + G * q / root * dq)
        db1 = m * (2.0 * G * dG * T + G * G * dT) / L
        dr1 = db1
        dr2 = 0.0
        if col == FYF:
            dr1 -= cd
            dr2 = -a * cd
        elif col == FYR:
            dr1 -= 1.0
            dr2 = b
        # d kappa: through G, sec^2 of both slip terms, and the stiffnesses themselves
        dks = b * 2.0 * tf * dtf / caf - a * 2.0 * tr * dtr / car
        if col == CAF:
            dks -= b * sec2f / (caf * caf)
        elif col == CAR:
            dks += a * sec2r / (car * car)
        dkappa = m * 2.0 * G * dG / (L * L) * ks + mg2 * dks
        dk = -lam * kappa * dkappa / (root_k * root_k * root_k) / L
        F_out[X, col] = dD * P_ + D * dPds * ds
        F_out[Y, col] = dD * Q_ + D * dQds * ds
        F_out[NU, col] = ds
        F_out[FYF, col] += k * (b * dr1 + dr2) + dk * rf
        F_out[FYR, col] += k * (a * dr1 - dr2) + dk * rr


def f(x: np.ndarray, u: np.ndarray, dt: float, params: VehicleParams) -> np.ndarray:
    """The process model x(k) = f(x(k-1), u, dT). Convenience wrapper: allocates."""
    x_out = np.empty(N_STATE)
    F = np.empty((N_STATE, N_STATE))
    f_and_jac(x, u, dt, params.as_array(), x_out, F)
    return x_out


def jac_f(x: np.ndarray, u: np.ndarray, dt: float, params: VehicleParams) -> np.ndarray:
    """df/dx (8x8). Convenience wrapper: allocates."""
    x_out = np.empty(N_STATE)
    F = np.empty((N_STATE, N_STATE))
    f_and_jac(x, u, dt, params.as_array(), x_out, F)
    return F


# --------------------------------------------------------------------------------------------
# Observation models. Each writes h(x) into ``z_out`` and dh/dx into ``H_out`` (rows x 8).
# They depend on the controls too: heading psi = nu - beta, and beta depends on delta.


def _beta_grad(x: np.ndarray, u: np.ndarray, p: np.ndarray, g_out: np.ndarray) -> tuple[float, float]:
    """beta(x, u) and V_G(x, u), writing d(beta)/dx into g_out[0, :] and dV_G/dx into g_out[1, :]."""
    a = p[0]
    b = p[1]
    L = a + b
    dsl = np.empty((3, N_STATE))
    G, tf, tr, _, _ = _slip_partials(x, u, dsl)
    q = (b * tf - a * tr) / L
    root = math.sqrt(1.0 + q * q)
    # beta = atan(q): d beta = dq / (1 + q^2) = dq / root^2
    # V_G = G * root: d V_G = dG * root + G * q / root * dq
    for j in range(N_STATE):
        dq = (b * dsl[1, j] - a * dsl[2, j]) / L
        g_out[0, j] = dq / (root * root)
        g_out[1, j] = dsl[0, j] * root + G * q / root * dq
    return math.atan(q), G * root


def h_pose(x: np.ndarray, u: np.ndarray, p: np.ndarray, z_out: np.ndarray, H_out: np.ndarray) -> None:
    """The paper's observation [x_G, y_G, psi] with psi = nu - beta (3 x 8)."""
    g = np.empty((2, N_STATE))
    beta, _ = _beta_grad(x, u, p, g)
    z_out[0] = x[X]
    z_out[1] = x[Y]
    z_out[2] = x[NU] - beta
    for j in range(N_STATE):
        H_out[0, j] = 0.0
        H_out[1, j] = 0.0
        H_out[2, j] = -g[0, j]
    H_out[0, X] = 1.0
    H_out[1, Y] = 1.0
    H_out[2, NU] = 1.0


def h_gnss_position(
    x: np.ndarray, u: np.ndarray, p: np.ndarray, lever: np.ndarray, z_out: np.ndarray, H_out: np.ndarray
) -> None:
    """Antenna position [east, north] (2 x 8). ``lever = [forward, left]`` (m) from G in the body
    frame; it turns with the heading psi = nu - beta."""
    g = np.empty((2, N_STATE))
    beta, _ = _beta_grad(x, u, p, g)
    psi = x[NU] - beta
    c = math.cos(psi)
    s = math.sin(psi)
    fw = lever[0]
    lf = lever[1]
    z_out[0] = x[X] + fw * c - lf * s
    z_out[1] = x[Y] + fw * s + lf * c
    de = -fw * s - lf * c  # d east / d psi
    dn = fw * c - lf * s  # d north / d psi
    for j in range(N_STATE):
        # d psi / dx_j = [j == NU] - d beta / dx_j
        dpsi = -g[0, j]
        H_out[0, j] = de * dpsi
        H_out[1, j] = dn * dpsi
    H_out[0, NU] += de
    H_out[1, NU] += dn
    H_out[0, X] += 1.0
    H_out[1, Y] += 1.0


def _yaw_grad(x: np.ndarray, u: np.ndarray, p: np.ndarray, g_out: np.ndarray) -> float:
    """Yaw rate of the steady turn, G*T/(a+b) (rad/s), writing d(yaw)/dx into g_out[:]."""
    L = p[0] + p[1]
    dsl = np.empty((3, N_STATE))
    G, tf, tr, _, _ = _slip_partials(x, u, dsl)
    T = tf + tr
    for j in range(N_STATE):
        g_out[j] = (dsl[0, j] * T + G * (dsl[1, j] + dsl[2, j])) / L
    return G * T / L


def h_gnss_velocity(
    x: np.ndarray, u: np.ndarray, p: np.ndarray, lever: np.ndarray, z_out: np.ndarray, H_out: np.ndarray
) -> None:
    """Course and speed over ground of the GNSS antenna, [course (rad, ENU), speed (m/s)] (2 x 8).

    The antenna sits at the lever arm r from G, so its velocity is v_G + yaw_rate x r: in a
    junction turn at 5 m/s and 0.4 rad/s, a 0.8 m arm turns the antenna's course 3.6 degrees
    away from G's. Singular at a standstill: use only above a minimum speed."""
    g = np.empty((2, N_STATE))
    beta, V = _beta_grad(x, u, p, g)
    gy = np.empty(N_STATE)
    yaw = _yaw_grad(x, u, p, gy)
    nu = x[NU]
    psi = nu - beta
    cp = math.cos(psi)
    sp = math.sin(psi)
    fw = lever[0]
    lf = lever[1]
    rx = fw * cp - lf * sp
    ry = fw * sp + lf * cp
    cn = math.cos(nu)
    sn = math.sin(nu)
    ve = V * cn - yaw * ry
    vn = V * sn + yaw * rx
    sp2 = ve * ve + vn * vn
    spd = math.sqrt(sp2)
    z_out[0] = math.atan2(vn, ve)
    z_out[1] = spd
    if spd < 1e-6:
        # standing still: the course is undefined; zero rows tell the caller nothing is known
        for j in range(N_STATE):
            H_out[0, j] = 0.0
            H_out[1, j] = 0.0
        return
    for j in range(N_STATE):
        dpsi = -g[0, j]
        dnu = 0.0
        if j == NU:
            dpsi += 1.0
            dnu = 1.0
        dV = g[1, j]
        dve = dV * cn - V * sn * dnu - gy[j] * ry - yaw * rx * dpsi
        dvn = dV * sn + V * cn * dnu + gy[j] * rx - yaw * ry * dpsi
        H_out[0, j] = (ve * dvn - vn * dve) / sp2
        H_out[1, j] = (ve * dve + vn * dvn) / spd


def h_heading(x: np.ndarray, u: np.ndarray, p: np.ndarray, z_out: np.ndarray, H_out: np.ndarray) -> None:
    """Heading of the body psi = nu - beta, for dual-antenna receivers (1 x 8)."""
    g = np.empty((2, N_STATE))
    beta, _ = _beta_grad(x, u, p, g)
    z_out[0] = x[NU] - beta
    for j in range(N_STATE):
        H_out[0, j] = -g[0, j]
    H_out[0, NU] += 1.0


#: the layout of ``derived``'s output
DERIVED = ("alpha_f", "alpha_r", "beta", "curvature", "speed", "yaw_rate", "heading", "var_heading", "var_speed",
           "antenna_x", "antenna_y")


def derived(x: np.ndarray, u: np.ndarray, p: np.ndarray, lever: np.ndarray, P: np.ndarray, out: np.ndarray) -> None:
    """Everything an output step reports beyond the state itself, in one call: the auxiliary
    quantities of ``aux``, the heading psi = nu - beta (wrapped) with its variance, the variance
    of the speed (both first order through their Jacobians, as the filter sees them), and the
    antenna position. Layout: ``DERIVED``."""
    af, ar, beta, rho, v, yaw = aux(x, u, p)
    g = np.empty((2, N_STATE))
    _beta_grad(x, u, p, g)
    var_psi = 0.0
    var_v = 0.0
    for i in range(N_STATE):
        hi = -g[0, i] + (1.0 if i == NU else 0.0)
        vi = g[1, i]
        for j in range(N_STATE):
            hj = -g[0, j] + (1.0 if j == NU else 0.0)
            var_psi += hi * P[i, j] * hj
            var_v += vi * P[i, j] * g[1, j]
    psi = x[NU] - beta
    c = math.cos(psi)
    sn = math.sin(psi)
    out[0] = af
    out[1] = ar
    out[2] = beta
    out[3] = rho
    out[4] = v
    out[5] = yaw
    out[6] = (psi + math.pi) % (2.0 * math.pi) - math.pi
    out[7] = var_psi
    out[8] = var_v
    out[9] = x[X] + lever[0] * c - lever[1] * sn
    out[10] = x[Y] + lever[0] * sn + lever[1] * c


def clamp_state(x: np.ndarray, nominal_radius: float, c_min: float, c_max: float, max_slip: float,
                r_rel_min: float, r_rel_max: float) -> None:
    """Hold the parameters in their physical domain, in place: stiffnesses in [c_min, c_max]
    (the model divides by them), |F_y| <= C * max_slip (a slip angle beyond the tyre's range
    means an update went astray), R within [r_rel_min, r_rel_max] x nominal, nu wrapped."""
    for i in (CAF, CAR):
        if x[i] < c_min:
            x[i] = c_min
        elif x[i] > c_max:
            x[i] = c_max
    lim = x[CAF] * max_slip
    if x[FYF] > lim:
        x[FYF] = lim
    elif x[FYF] < -lim:
        x[FYF] = -lim
    lim = x[CAR] * max_slip
    if x[FYR] > lim:
        x[FYR] = lim
    elif x[FYR] < -lim:
        x[FYR] = -lim
    lo = r_rel_min * nominal_radius
    hi = r_rel_max * nominal_radius
    if x[R] < lo:
        x[R] = lo
    elif x[R] > hi:
        x[R] = hi
    x[NU] = (x[NU] + math.pi) % (2.0 * math.pi) - math.pi


def textbook_turn_radius(params: VehicleParams, c_af: float, c_ar: float, speed: float, delta: float) -> float:
    """Steady-state turn radius (m) of the linear bicycle model (the textbook form with the
    understeer gradient K = m*(b/C_af - a/C_ar)/L): R = (L + K*V^2) / delta."""
    L = params.a + params.b
    K = params.mass * (params.b / c_af - params.a / c_ar) / L
    return (L + K * speed * speed) / delta
