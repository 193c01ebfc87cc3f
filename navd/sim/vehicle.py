"""The simulated car: a planar dynamic bicycle, deliberately richer than the filter's model.

State s (13), body frame x forward / y left, world ENU (x east, y north):

    X, Y      m      position of the centre of mass G (ENU)
    PSI       rad    heading of the body, counter-clockwise from east
    VX, VY    m/s    velocity of G in the body frame
    RYAW      rad/s  yaw rate
    WF, WR    rad/s  angular speed of the front / rear wheel (axle mean); never negative
    KF, KR    -      relaxed longitudinal slip (front, rear)
    AF, AR    rad    relaxed slip angle (front, rear) (precisely: tan of it)
    DFZ       N      load moved from the front to the rear axle by braking/accelerating

Why each part exists (the filter must not be tested against itself):

* tyres: a magic-formula curve on a combined, friction-ellipse slip: force magnitude
  ``mu*Fz*MF(s)`` with ``s = hypot(kappa/(mu*k_pk), alpha/(mu*a_pk))``, along the slip vector.
  Cornering and slip stiffness (``Fz*C*B/a_pk``, ``Fz*C*B/k_pk``) do not depend on ``mu``,
  as in the brush model; the peak slip does. A locked wheel (kappa = -1) leaves almost no
  lateral force, so the locked front axle slides straight on.
* slip relaxation (lengths ``sigma_k``, ``sigma_a``) and a low-speed damping make the slips
  states, so the car starts from rest and stands still without the 0/0 of kinematic slip.
* wheel dynamics with drive torque (front-wheel drive) and brake torque (Coulomb, with
  stiction at omega = 0): wheels spin and lock.
* longitudinal load transfer through a first-order pitch lag.
* a rolling radius that grows a little with speed: ``R0*(1 + kR*vx^2)``.

The step is RK4 at 1 kHz (``DT``). ``integrate`` is compiled with numba when it is
importable, else it runs as plain Python (same numbers; the 42 s `paper` run takes
about 4 s instead of 0.4 s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, asdict

import numpy as np

try:  # numba is optional (navd[fast]); the pure-Python path gives the same result
    from numba import njit as _njit

    def _jit(f):
        return _njit(cache=True, fastmath=False)(f)

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without numba
    def _jit(f):
        return f

    HAVE_NUMBA = False

DT = 1e-3  # s, integration step

# state indices
X, Y, PSI, VX, VY, RYAW, WF, WR, KF, KR, AF, AR, DFZ = range(13)
N_S = 13

# parameter vector indices (numba takes a flat float array)
(P_A, P_B, P_M, P_IZ, P_H, P_G, P_IWF, P_IWR, P_R0, P_KR, P_SIGK, P_SIGA, P_VLOW, P_KDX,
 P_KDY, P_CDA, P_CRR, P_TPITCH, P_MFC, P_MFB, P_MFE, P_KPK, P_APK, P_TMAX, P_PMAX,
 P_BFRONT, P_APKR) = range(27)
N_P = 27

# recorded columns (one row per integration step)
REC_COLS = ("t", "x", "y", "psi", "vx", "vy", "yaw_rate", "omega_f", "omega_r", "delta",
            "F_xf", "F_yf", "F_xr", "F_yr", "F_zf", "F_zr", "alpha_f", "alpha_r", "kappa_f",
            "kappa_r", "R_roll", "T_drive", "T_brake_f", "T_brake_r", "mu", "ax", "ay")
N_REC = len(REC_COLS)
RC = {name: i for i, name in enumerate(REC_COLS)}


@dataclass(frozen=True)
class CarParams:
    """The reference car's true parameters (SI units; the sim's truth, not the car's belief)."""

    a: float = 1.20            # m, G to front axle
    b: float = 1.45            # m, G to rear axle
    mass: float = 1500.0       # kg
    Iz: float = 2600.0         # kg m^2, yaw inertia about G
    h_cg: float = 0.55         # m, height of G (load transfer)
    g: float = 9.81            # m/s^2
    Iw_front: float = 2.2      # kg m^2, front axle: two wheels and the driveline
    Iw_rear: float = 1.8       # kg m^2, rear axle: two wheels
    R0: float = 0.3128         # m, true rolling radius at standstill (car's nominal: 0.316)
    kR: float = 3.0e-6         # s^2/m^2, R = R0*(1 + kR*vx^2): +0.2 % at 26.8 m/s
    sigma_k: float = 0.25      # m, longitudinal relaxation length
    sigma_a: float = 0.45      # m, lateral relaxation length
    v_low: float = 1.0         # m/s, below this the low-speed tyre damping fades in
    k_damp_x: float = 5000.0   # N/(m/s), low-speed longitudinal tyre damping per axle
    k_damp_y: float = 12000.0  # N/(m/s), low-speed lateral tyre damping per axle
    CdA: float = 0.70          # m^2, drag area (air density 1.2 kg/m^3)
    c_rr: float = 0.012        # rolling-resistance coefficient
    tau_pitch: float = 0.08    # s, lag of the load transfer
    mf_C: float = 1.45         # magic-formula shape: locked-wheel friction = sin(C*pi/2) = 0.77
    mf_E: float = -1.0         # magic-formula curvature
    kappa_peak: float = 0.10   # longitudinal slip of peak force at mu = 1
    alpha_peak: float = 0.18   # rad, front slip angle of peak force at mu = 1
    alpha_peak_rear: float = 0.15  # rad, rear: stiffer per newton of load, so the car understeers
    T_drive_max: float = 3000.0  # N m at the front axle
    P_max: float = 120e3       # W, engine power
    brake_front: float = 0.70  # front share of the driver's brake torque
    track: float = 1.55        # m (wheel speeds left/right only; the dynamics are planar bicycle)

    @property
    def mf_B(self) -> float:
        """B such that the curve peaks (MF = 1) at normalised slip 1."""
        target = math.tan(math.pi / (2.0 * self.mf_C))
        bb = target
        for _ in range(50):  # Newton on B - E*(B - atan B) = target
            f = bb - self.mf_E * (bb - math.atan(bb)) - target
            df = 1.0 - self.mf_E * (1.0 - 1.0 / (1.0 + bb * bb))
            bb -= f / df
        return bb

    def cornering_stiffness(self, Fz: float, rear: bool = False) -> float:
        """N/rad of one axle carrying Fz newtons, at small slip (independent of mu)."""
        apk = self.alpha_peak_rear if rear else self.alpha_peak
        return Fz * self.mf_C * self.mf_B / apk

    def slip_stiffness(self, Fz: float) -> float:
        """N per unit slip ratio of one axle carrying Fz newtons."""
        return Fz * self.mf_C * self.mf_B / self.kappa_peak

    def static_loads(self) -> tuple[float, float]:
        """(front, rear) axle loads at rest, N."""
        L = self.a + self.b
        w = self.mass * self.g
        return w * self.b / L, w * self.a / L

    def rolling_radius(self, v):
        """True rolling radius (m) at forward speed v (m/s)."""
        return self.R0 * (1.0 + self.kR * np.asarray(v) ** 2)

    def vector(self) -> np.ndarray:
        p = np.zeros(N_P)
        p[P_A], p[P_B], p[P_M], p[P_IZ], p[P_H], p[P_G] = (self.a, self.b, self.mass, self.Iz,
                                                          self.h_cg, self.g)
        p[P_IWF], p[P_IWR], p[P_R0], p[P_KR] = self.Iw_front, self.Iw_rear, self.R0, self.kR
        p[P_SIGK], p[P_SIGA], p[P_VLOW] = self.sigma_k, self.sigma_a, self.v_low
        p[P_KDX], p[P_KDY], p[P_CDA], p[P_CRR] = self.k_damp_x, self.k_damp_y, self.CdA, self.c_rr
        p[P_TPITCH], p[P_MFC], p[P_MFB], p[P_MFE] = self.tau_pitch, self.mf_C, self.mf_B, self.mf_E
        p[P_KPK], p[P_APK], p[P_TMAX], p[P_PMAX] = (self.kappa_peak, self.alpha_peak,
                                                   self.T_drive_max, self.P_max)
        p[P_BFRONT] = self.brake_front
        p[P_APKR] = self.alpha_peak_rear
        return p

    def as_dict(self) -> dict:
        d = asdict(self)
        d["mf_B"] = self.mf_B
        fzf, fzr = self.static_loads()
        d["C_af_static"] = self.cornering_stiffness(fzf)
        d["C_ar_static"] = self.cornering_stiffness(fzr, rear=True)
        return d


@_jit
def _tyre(kap, alp, fz, mu, p, apk0):
    """Combined-slip axle force (Fx, Fy) in the wheel frame, N."""
    kpk = mu * p[P_KPK]
    apk = mu * apk0
    sx = kap / kpk
    sy = alp / apk
    s = math.sqrt(sx * sx + sy * sy)
    C = p[P_MFC]
    B = p[P_MFB]
    E = p[P_MFE]
    if s < 1e-9:
        g = mu * fz * C * B  # slope of mu*Fz*MF(s) at s = 0
        return g * sx, g * sy
    bs = B * s
    mag = mu * fz * math.sin(C * math.atan(bs - E * (bs - math.atan(bs))))
    return mag * sx / s, mag * sy / s


@_jit
def _deriv(s, delta, td, tbf, tbr, mu, p, ds, aux):
    """ds = f(s, u); aux = [Fxf, Fyf, Fxr, Fyr, Fzf, Fzr, ax, ay, R]."""
    # long: one numba kernel for the whole right-hand side (load transfer, slip, tyres, yaw), in
    # the order of the equations; split, each part would be a call per RK4 stage at 1 kHz
    a = p[P_A]
    b = p[P_B]
    m = p[P_M]
    L = a + b
    vx = s[VX]
    vy = s[VY]
    r = s[RYAW]
    wf = s[WF]
    wr = s[WR]
    cd = math.cos(delta)
    sd = math.sin(delta)
    # velocities of the wheel centres in each wheel's frame
    vfy_b = vy + a * r
    vf_long = vx * cd + vfy_b * sd
    vf_lat = -vx * sd + vfy_b * cd
    vr_long = vx
    vr_lat = vy - b * r
    R = p[P_R0] * (1.0 + p[P_KR] * vx * vx)
    fzf = m * p[P_G] * b / L - s[DFZ]
    fzr = m * p[P_G] * a / L + s[DFZ]
    if fzf < 100.0:
        fzf = 100.0
    if fzr < 100.0:
        fzr = 100.0
    fxf, fyf = _tyre(s[KF], s[AF], fzf, mu, p, p[P_APK])
    fxr, fyr = _tyre(s[KR], s[AR], fzr, mu, p, p[P_APKR])
    spd = math.sqrt(vx * vx + vy * vy)
    if spd < p[P_VLOW]:
        # low-speed damping: without it the tyre spring rings at standstill
        wlow = 0.5 * (1.0 + math.cos(math.pi * spd / p[P_VLOW]))
        fxf += p[P_KDX] * wlow * (wf * R - vf_long)
        fyf -= p[P_KDY] * wlow * vf_lat
        fxr += p[P_KDX] * wlow * (wr * R - vr_long)
        fyr -= p[P_KDY] * wlow * vr_lat
    # relaxed slips: sigma * d(kappa)/dt + |V| kappa = slip velocity
    vdf = abs(vf_long)
    if vdf < 0.3:
        vdf = 0.3
    vdr = abs(vr_long)
    if vdr < 0.3:
        vdr = 0.3
    ds[KF] = ((wf * R - vf_long) - vdf * s[KF]) / p[P_SIGK]
    ds[KR] = ((wr * R - vr_long) - vdr * s[KR]) / p[P_SIGK]
    ds[AF] = (-vf_lat - vdf * s[AF]) / p[P_SIGA]
    ds[AR] = (-vr_lat - vdr * s[AR]) / p[P_SIGA]
    # wheels: brake is Coulomb friction with stiction; a wheel never turns backwards
    rr_f = p[P_CRR] * fzf * R * math.tanh(wf / 0.5)
    rr_r = p[P_CRR] * fzr * R * math.tanh(wr / 0.5)
    nf = td - fxf * R - rr_f
    nr = -fxr * R - rr_r
    if wf > 1e-9:
        ds[WF] = (nf - tbf) / p[P_IWF]
    else:
        ds[WF] = max(0.0, nf - tbf) / p[P_IWF]
    if wr > 1e-9:
        ds[WR] = (nr - tbr) / p[P_IWR]
    else:
        ds[WR] = max(0.0, nr - tbr) / p[P_IWR]
    drag = 0.6 * p[P_CDA] * vx * abs(vx)
    fbx = fxf * cd - fyf * sd + fxr - drag
    fby = fxf * sd + fyf * cd + fyr
    mz = a * (fxf * sd + fyf * cd) - b * fyr
    ax = fbx / m
    ay = fby / m
    ds[VX] = ax + vy * r
    ds[VY] = ay - vx * r
    ds[RYAW] = mz / p[P_IZ]
    cp = math.cos(s[PSI])
    sp = math.sin(s[PSI])
    ds[X] = vx * cp - vy * sp
    ds[Y] = vx * sp + vy * cp
    ds[PSI] = r
    ds[DFZ] = (m * ax * p[P_H] / L - s[DFZ]) / p[P_TPITCH]
    aux[0] = fxf
    aux[1] = fyf
    aux[2] = fxr
    aux[3] = fyr
    aux[4] = fzf
    aux[5] = fzr
    aux[6] = ax
    aux[7] = ay
    aux[8] = R


@_jit
def _record(row, t, s, delta, td, tbf, tbr, mu, aux, p):
    a = p[P_A]
    b = p[P_B]
    vx = s[VX]
    vy = s[VY]
    r = s[RYAW]
    row[0] = t
    row[1] = s[X]
    row[2] = s[Y]
    row[3] = s[PSI]
    row[4] = vx
    row[5] = vy
    row[6] = r
    row[7] = s[WF]
    row[8] = s[WR]
    row[9] = delta
    for i in range(6):
        row[10 + i] = aux[i]
    # kinematic slips, the textbook definitions; 0 where the car barely moves
    cd = math.cos(delta)
    sd = math.sin(delta)
    vfy_b = vy + a * r
    vf_long = vx * cd + vfy_b * sd
    vf_lat = -vx * sd + vfy_b * cd
    R = aux[8]
    if vf_long > 0.5:
        row[16] = -math.atan2(vf_lat, vf_long)
        row[18] = (s[WF] * R - vf_long) / vf_long
    else:
        row[16] = 0.0
        row[18] = 0.0
    if vx > 0.5:
        row[17] = -math.atan2(vy - b * r, vx)
        row[19] = (s[WR] * R - vx) / vx
    else:
        row[17] = 0.0
        row[19] = 0.0
    row[20] = R
    row[21] = td
    row[22] = tbf
    row[23] = tbr
    row[24] = mu
    row[25] = aux[6]
    row[26] = aux[7]


@_jit
def integrate(s0, n, delta_cmd, v_target, a_ff, brake_f, brake_r, drive_cmd, mu_arr, cs_gain, p, t0):
    """Run n RK4 steps of DT. Inputs are arrays of length n+1 at the step rate:

    delta_cmd: road-wheel steer (rad); v_target, a_ff: the driver's target speed (m/s) and its
    derivative (m/s^2); brake_f/brake_r: open-loop brake torque (N m; >= 0 overrides the driver,
    < 0 leaves the driver in charge); drive_cmd: open-loop drive torque (N m; >= 0 overrides);
    mu_arr: road friction; cs_gain: the driver's counter-steer, delta += cs_gain * beta
    (beta = body side-slip angle, rad), which catches an oversteer slide. Returns the recorded rows (n+1, N_REC)."""
    # long: the RK4 loop with the driver and wheel-lock logic inline, one compiled kernel
    out = np.empty((n + 1, N_REC))
    s = s0.copy()
    k1 = np.empty(N_S)
    k2 = np.empty(N_S)
    k3 = np.empty(N_S)
    k4 = np.empty(N_S)
    tmp = np.empty(N_S)
    aux = np.empty(9)
    m = p[P_M]
    for k in range(n + 1):
        delta = delta_cmd[k]
        if cs_gain[k] != 0.0 and s[VX] > 1.0:
            delta += cs_gain[k] * math.atan2(s[VY], s[VX])
        mu = mu_arr[k]
        # the driver: a speed controller with feed-forward of drag and target acceleration
        v = s[VX]
        R = p[P_R0] * (1.0 + p[P_KR] * v * v)
        a_des = a_ff[k] + 1.2 * (v_target[k] - v)
        if a_des > 3.0:
            a_des = 3.0
        if a_des < -7.0:
            a_des = -7.0
        force = m * a_des + 0.6 * p[P_CDA] * v * abs(v) + p[P_CRR] * m * p[P_G]
        td = 0.0
        tb = 0.0
        if v_target[k] <= 0.0 and v < 0.5:
            tb = 2500.0  # holding the car at a standstill
        elif force >= 0.0:
            td = force * R
        else:
            tb = -force * R
        tbf = p[P_BFRONT] * tb
        tbr = (1.0 - p[P_BFRONT]) * tb
        if drive_cmd[k] >= 0.0:
            td = drive_cmd[k]
        if brake_f[k] >= 0.0:
            tbf = brake_f[k]
            td = 0.0
        if brake_r[k] >= 0.0:
            tbr = brake_r[k]
        # engine limits: torque at low speed, power at high speed
        if td > p[P_TMAX]:
            td = p[P_TMAX]
        wf = s[WF]
        if wf > 1.0 and td * wf > p[P_PMAX]:
            td = p[P_PMAX] / wf
        _deriv(s, delta, td, tbf, tbr, mu, p, k1, aux)
        _record(out[k], t0 + k * 1e-3, s, delta, td, tbf, tbr, mu, aux, p)
        if k == n:
            break
        h = 1e-3
        for i in range(N_S):
            tmp[i] = s[i] + 0.5 * h * k1[i]
        _deriv(tmp, delta, td, tbf, tbr, mu, p, k2, aux)
        for i in range(N_S):
            tmp[i] = s[i] + 0.5 * h * k2[i]
        _deriv(tmp, delta, td, tbf, tbr, mu, p, k3, aux)
        for i in range(N_S):
            tmp[i] = s[i] + h * k3[i]
        _deriv(tmp, delta, td, tbf, tbr, mu, p, k4, aux)
        for i in range(N_S):
            s[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        if s[WF] < 0.0:
            s[WF] = 0.0
        if s[WR] < 0.0:
            s[WR] = 0.0
    return out
