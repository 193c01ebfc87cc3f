"""A GNSS fix into the filter: the fix as an observation of the local plane (moving the plane's
origin under a car far from it), the position through its gate, re-initialisation after a
persistent disagreement unless the car's own motion rules the jump out (the spoof guard), then
course, speed and a dual-antenna heading.

``GnssUpdate`` is the part of ``navd.estimator.core.Estimator`` that does this; ``GnssState``
is what of it a rewind restores besides (x, P) and the held controls."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from navd.estimator import geo
from navd.estimator import layout as L
from navd.estimator.control import MAX_FIX_INTERVAL_S
from navd.estimator.ekf import wrap_angle
from navd.estimator.geo import LocalFrame
from navd.estimator.inputs import DEFAULT_FIX_STD_M, GnssFix

#: rad, the 1-sigma of a dual-antenna heading whose receiver gives none
DEFAULT_HEADING_STD = 0.01
#: a first course sets the heading, with gnss_std_course widened this many times
FIRST_COURSE_SIGMAS = 3
#: the spoof guard's allowance for the position's own uncertainty, in sigmas
JUMP_SIGMAS = 5.0


def claimed_std(std: float, default: float) -> float:
    """A receiver's 1-sigma where it claims a usable one, else ``default``."""
    return std if math.isfinite(std) and std > 0 else default


@dataclass
class GnssState:
    """The GNSS bookkeeping (``Estimator.ctl``) a rewind restores besides (x, P) and the held
    controls."""

    last_gnss_t: float = -math.inf  # last accepted position
    last_fix_t: float = -math.inf  # last fix that reached the core (accepted or gated)
    gnss_seen: bool = False
    gnss_gated_run: int = 0
    gnss_gated_since: float = math.nan
    pos_init: bool = False
    nu_init: bool = False
    # the slip angles a dual-antenna receiver measures (``GnssUpdate._measured_slip``)
    hdg_prev: float = math.nan
    hdg_prev_t: float = -math.inf
    alpha_f_gnss: float = math.nan
    alpha_r_gnss: float = math.nan
    slip_gnss_t: float = -math.inf
    # the path (m) the wheels drove since the last accepted position, and their speed at the
    # last fix (``GnssUpdate._jump_plausible``)
    odo_since_gnss: float = 0.0
    odo_speed: float = 0.0
    # a suspected spoof: the offset (m, east, north) of the fixes from the estimate, since
    # when and over how many fixes it held, and odo_since_gnss when it began
    jump_suspect: bool = False
    jump_e: float = math.nan
    jump_n: float = math.nan
    jump_since: float = math.nan
    jump_fixes: int = 0
    jump_odo: float = 0.0

    def copy(self) -> "GnssState":
        c = GnssState.__new__(GnssState)
        c.__dict__.update(self.__dict__)
        return c


class GnssUpdate:
    """The GNSS fix handling of ``Estimator`` (whose attributes it uses: ``ekf``, ``k``,
    ``ctl``, ``cfg``, ``car``, ``frame``, ``held``, ``counters``, ``history``)."""

    def _gnss(self, fix: GnssFix) -> None:
        """One fix at its time of validity, the filter predicted to it."""
        if not (math.isfinite(fix.lat) and math.isfinite(fix.lon)) or fix.mode < 2:
            self.ekf.counters.nonfinite += 1
            return
        self.counters.gnss_fixes += 1
        e, n = self._in_plane(fix)
        std_e = claimed_std(fix.std_east, DEFAULT_FIX_STD_M)
        std_n = claimed_std(fix.std_north, std_e)
        u = self._controls()
        self._note_fix(fix, u)
        if not self.ctl.pos_init:
            self._first_position(fix, e, n, std_e, std_n)
        elif self._position_update(fix, e, n, std_e, std_n, u):
            self._velocity_updates(fix, u)
            if math.isfinite(fix.heading):
                self._heading_update(fix, u)

    def _in_plane(self, fix: GnssFix) -> tuple[float, float]:
        """The fix's (east, north) m in the local plane; the first fix becomes the origin when
        there is none, and a fix far from it moves it (``_reoriginate``)."""
        if self.frame is None:
            self.frame = LocalFrame(fix.lat, fix.lon, 0.0 if not math.isfinite(fix.alt) else fix.alt)
        e, n, up = self.frame.to_enu(fix.lat, fix.lon, 0.0)
        if not self.frame.near(e, n, up):
            e, n = self._reoriginate(fix, e, n)
        return e, n

    def _note_fix(self, fix: GnssFix, u: np.ndarray) -> None:
        """What every fix tells besides its updates: the GNSS speed for the slip logic, that
        GNSS is seen, and the wheels' path since the last fix (the trapezoid of their speed at
        the two fixes), for the spoof guard."""
        c = self.ctl
        if math.isfinite(fix.speed):
            self.held[L.H_GNSS_SPEED] = fix.speed
            self.held[L.H_GNSS_SPEED_T] = fix.t
        c.gnss_seen = True
        v = abs(float(u[L.OMEGA]) * float(self.ekf.x[L.R]))
        v = v if math.isfinite(v) else 0.0
        if fix.t - c.last_fix_t > 0.0:
            c.odo_since_gnss += 0.5 * (v + c.odo_speed) * (fix.t - c.last_fix_t)
        c.odo_speed = v
        c.last_fix_t = fix.t

    def _take_bias(self, std_e: float, std_n: float) -> None:
        """The receiver's correlated error a position that follows the fixes carries (reported
        in its std, ``estimate``): gnss_bias_std_m, at most what the fix claims."""
        b2 = self.cfg.gnss_bias_std_m**2
        self._bias_var = (min(b2, std_e**2), min(b2, std_n**2))

    def _position_from_fix(self, e: float, n: float, std: float, t: float) -> None:
        """The position set from the fix: its std widened by the antenna's lever arm, which an
        unknown heading can put anywhere around the car."""
        lever = math.hypot(self.car.antenna_forward, self.car.antenna_left)
        self._init_position(e, n, std + lever, t)
        self.ctl.last_gnss_t = t

    def _first_position(self, fix: GnssFix, e: float, n: float, std_e: float, std_n: float) -> None:
        """The first fix (or the first after a gap) sets the position, and the heading when
        its course is defined."""
        cfg = self.cfg
        self._position_from_fix(e, n, max(std_e, std_n), fix.t)
        self._take_bias(std_e, std_n)
        if math.isfinite(fix.course) and math.isfinite(fix.speed) and fix.speed > cfg.min_speed_for_course:
            self._init_heading(fix.course, cfg.gnss_std_course * FIRST_COURSE_SIGMAS)

    def _position_update(self, fix: GnssFix, e: float, n: float, std_e: float, std_n: float, u: np.ndarray) -> bool:
        """The antenna's position through its gate. A run of gated fixes long enough
        (reinit_after_gated, reinit_after_s) re-initialises the position, if the spoof guard
        allows the jump. Returns False when gated: the fix's velocity and heading are then not
        used either."""
        c, cfg = self.ctl, self.cfg
        z = np.array([e, n])
        hx = np.empty(2)
        H = self._H[2]
        self.k.h_gnss_position(self.ekf.x, u, self._p, self._lever, hx, H)
        res = self._update("gnss_pos", fix.t, z, hx, H, self._noise(std_e**2, std_n**2), gate=cfg.gate_gnss_pos)
        if res.accepted:
            self._take_bias(std_e, std_n)
            c.last_gnss_t = fix.t
            c.gnss_gated_run = 0
            c.gnss_gated_since = math.nan
            c.odo_since_gnss = 0.0
            c.jump_suspect = False
            return True
        if res.verdict != "gated":
            return True
        self.counters.gnss_gated += 1
        if c.gnss_gated_run == 0:
            c.gnss_gated_since = fix.t
        c.gnss_gated_run += 1
        if (c.gnss_gated_run >= cfg.reinit_after_gated and fix.t - c.gnss_gated_since >= cfg.reinit_after_s
                and self._jump_plausible(e - float(hx[0]), n - float(hx[1]), max(std_e, std_n), fix.t)):
            # a persistent disagreement: trust the receiver again rather than never recovering
            self.counters.reinits += 1
            self._position_from_fix(e, n, max(std_e, std_n), fix.t)
            c.gnss_gated_run = 0
        return False

    def _velocity_updates(self, fix: GnssFix, u: np.ndarray) -> None:
        """Course and speed over ground, the antenna's (h_gnss_velocity carries the lever arm).
        The first defined course sets the heading."""
        cfg = self.cfg
        speed_ok = math.isfinite(fix.speed) and fix.speed > cfg.min_speed_for_course
        hv = np.empty(2)
        Hv = np.empty((2, L.N_STATE))
        self.k.h_gnss_velocity(self.ekf.x, u, self._p, self._lever, hv, Hv)
        if hv[1] < 0.5 * cfg.min_speed_for_course:
            # the model says (nearly) standing while the receiver says moving: the course is
            # undefined in the model; the position updates will bring the speed
            speed_ok = False
        if math.isfinite(fix.course) and speed_ok:
            if not self.ctl.nu_init:
                self._init_heading(fix.course, cfg.gnss_std_course * FIRST_COURSE_SIGMAS)
            else:
                std = claimed_std(fix.std_course, cfg.gnss_std_course)
                self._update("course", fix.t, np.array([fix.course]), hv[:1], Hv[:1].copy(), self._noise(std**2),
                             angles=(0,), gate=cfg.gate_course)
        if math.isfinite(fix.speed) and fix.speed > cfg.min_speed_for_speed:
            std = claimed_std(fix.std_speed, cfg.gnss_std_speed)
            self.k.h_gnss_velocity(self.ekf.x, u, self._p, self._lever, hv, Hv)
            self._update("speed", fix.t, np.array([fix.speed]), hv[1:], Hv[1:].copy(), self._noise(std**2),
                         gate=cfg.gate_speed)

    def _heading_update(self, fix: GnssFix, u: np.ndarray) -> None:
        """A dual-antenna receiver's heading of the body; and the slip angles it measures."""
        self._measured_slip(fix)
        std = claimed_std(fix.std_heading, DEFAULT_HEADING_STD)
        hx1 = np.empty(1)
        H1 = self._H[1]
        self.k.h_heading(self.ekf.x, u, self._p, hx1, H1)
        self._update("heading", fix.t, np.array([fix.heading]), hx1, H1, self._noise(std**2), angles=(0,),
                     gate=self.cfg.gate_heading)

    def _jump_plausible(self, de: float, dn: float, std: float, t: float) -> bool:
        """The spoof guard: may a due re-initialisation move the antenna by (de, dn) m to the
        fix now? Yes when the car's own motion allows it: within reinit_max_jump_m +
        reinit_max_jump_frac x the wheels' path since the last accepted fix (a dead-reckoned
        estimate drifts with the path, and no faster) + JUMP_SIGMAS sigma of the position.
        Else a suspected spoof (ESTIMATE_DEGRADED through ``health``), adopted only when the
        fixes keep that offset for reinit_after_gated fixes and reinit_confirm_s: the car
        carried elsewhere (a ferry, a tow), or the estimate wrong after an outage."""
        c = self.ctl
        cfg = self.cfg
        P = self.ekf.P
        sigma = math.sqrt(max(float(P[L.X, L.X]), float(P[L.Y, L.Y]), 0.0))
        if math.hypot(de, dn) <= (cfg.reinit_max_jump_m + cfg.reinit_max_jump_frac * c.odo_since_gnss
                                  + JUMP_SIGMAS * sigma):
            c.jump_suspect = False
            return True
        if c.jump_suspect and math.hypot(de - c.jump_e, dn - c.jump_n) <= (
                JUMP_SIGMAS * std + cfg.reinit_max_jump_frac * (c.odo_since_gnss - c.jump_odo) + JUMP_SIGMAS * sigma):
            c.jump_fixes += 1
            if c.jump_fixes >= cfg.reinit_after_gated and t - c.jump_since >= cfg.reinit_confirm_s:
                c.jump_suspect = False
                self.counters.gnss_relocations += 1
                return True
            return False
        if not c.jump_suspect:
            self.counters.gnss_jumps_suspected += 1
        # a new offset (or the first): the fixes must hold it from here
        c.jump_suspect = True
        c.jump_e, c.jump_n, c.jump_since, c.jump_fixes, c.jump_odo = de, dn, t, 1, c.odo_since_gnss
        return False

    def _measured_slip(self, fix: GnssFix) -> None:
        """Both axles' slip angles straight from a dual-antenna fix, with no tyre model: the
        antenna's velocity carried to each axle by the yaw rate (the heading's change since the
        previous fix), against the body's heading (and the steer, at the front). In a rear
        slide the model's linear tyres cannot follow, this can; the SLIP alerts take it while
        fresh. Signs as ``model.aux``: alpha_r > 0 when the rear slides out of a left turn."""
        c = self.ctl
        psi, t = fix.heading, fix.t
        dt = t - c.hdg_prev_t
        prev = c.hdg_prev
        c.hdg_prev, c.hdg_prev_t = psi, t
        if not (0.0 < dt <= MAX_FIX_INTERVAL_S and math.isfinite(prev) and math.isfinite(fix.course)
                and math.isfinite(fix.speed) and fix.speed > self.cfg.min_speed_for_course):
            return
        r = wrap_angle(psi - prev) / dt
        car = self.car
        lf, ll = car.antenna_forward, car.antenna_left
        rel = fix.course - psi
        vx = fix.speed * math.cos(rel) + r * ll
        vy = fix.speed * math.sin(rel)
        c.alpha_r_gnss = -math.atan2(vy - r * (car.b + lf), vx)
        c.alpha_f_gnss = wrap_angle(float(self.held[L.H_DELTA]) - math.atan2(vy + r * (car.a - lf), vx))
        c.slip_gnss_t = t

    def _reoriginate(self, fix: GnssFix, e: float, n: float) -> tuple[float, float]:
        """Move the local plane's origin under the car: a fix at (e, n) (m, this plane) is more
        than ``geo.REORIGIN_M`` from it. Returns the fix's (e, n) in the plane now used.

        Far from its origin the plane drifts off the ground (d^3 / 2R^2: 12 km at 1,000 km).
        Before the position is initialised the fix becomes the origin. After, the origin moves
        to the ground under the estimate, if the estimate itself is far (a far fix alone, a
        spoof, moves nothing): the state and every history row go through the map between the
        planes (``LocalFrame.moved_to``: x' = J (x - x_car), the course turned by J), P through
        its Jacobian T (J on the position, d nu' / d nu = det J / |J (cos nu, sin nu)|^2 on the
        course; the course's dependence on the position, under 1e-9 rad/m, is left out)."""
        frame = self.frame
        if not self.ctl.pos_init:
            self.frame = LocalFrame(fix.lat, fix.lon, frame.alt0 if not math.isfinite(fix.alt) else fix.alt)
        else:
            x = self.ekf.x
            x_car, y_car = float(x[L.X]), float(x[L.Y])
            bound = geo.REORIGIN_M  # read where LocalFrame.near reads it (a test lowers it)
            if x_car * x_car + y_car * y_car <= bound * bound:
                return e, n
            self.frame, J = frame.moved_to(x_car, y_car)
            det = float(J[0, 0] * J[1, 1] - J[0, 1] * J[1, 0])
            T = np.eye(L.N_STATE)
            T[L.POS, L.POS] = J
            h = self.history
            for xr, Pr in [(x, self.ekf.P)] + [(h.x[i], h.P[i]) for i in range(h.lo, h.hi)]:
                xr[L.POS] = J @ (xr[L.POS] - (x_car, y_car))
                nu = float(xr[L.NU])
                w = J @ (math.cos(nu), math.sin(nu))
                xr[L.NU] = nu + wrap_angle(math.atan2(w[1], w[0]) - nu)
                T[L.NU, L.NU] = det / float(w @ w)
                Pr[:] = T @ Pr @ T.T
        self.counters.reorigins += 1
        e, n, _ = self.frame.to_enu(fix.lat, fix.lon, 0.0)
        return e, n

    def _init_position(self, e: float, n: float, std: float, t: float) -> None:
        """The position set to an absolute one (of the antenna, once the heading is known),
        with no correlation to the rest of the state."""
        x = self.ekf.x
        P = self.ekf.P
        lf = self.car.antenna_forward
        ll = self.car.antenna_left
        if self.ctl.nu_init:
            # the fix is of the antenna: step back along the lever arm
            psi = x[L.NU]
            e -= lf * math.cos(psi) - ll * math.sin(psi)
            n -= lf * math.sin(psi) + ll * math.cos(psi)
        x[L.X] = e
        x[L.Y] = n
        P[L.POS, :] = 0.0
        P[:, L.POS] = 0.0
        P[L.X, L.X] = P[L.Y, L.Y] = std * std
        self.ctl.pos_init = True
        self.ctl.odo_since_gnss = 0.0  # the wheels' path since a position the estimate took
        self.ctl.jump_suspect = False

    def _init_heading(self, nu: float, std: float) -> None:
        """The course set to an absolute one, with no correlation to the rest of the state."""
        x = self.ekf.x
        P = self.ekf.P
        x[L.NU] = wrap_angle(nu)
        P[L.NU, :] = 0.0
        P[:, L.NU] = 0.0
        P[L.NU, L.NU] = std * std
        self.ctl.nu_init = True
