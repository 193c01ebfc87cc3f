"""What the estimator reports: the estimate (``STATE_FIELDS``), its counters and ``health()``
(the facts the alerts and the status message need besides the state), and the parameters
worth keeping across restarts. ``Outputs`` is that part of ``navd.estimator.core.Estimator``."""

from __future__ import annotations

import math
from dataclasses import dataclass

from navd.estimator import layout as L
from navd.estimator.control import STALE_STEER, STALE_WHEELS

#: the fields of an estimate, in the order of the ``navd.State`` log schema
STATE_FIELDS = (
    "t", "x", "y", "lat", "lon", "heading", "course", "speed", "yaw_rate", "curvature", "beta",
    "R", "R_rel", "C_af", "C_ar", "F_yf", "F_yr", "alpha_f", "alpha_r",
    "std_x", "std_y", "std_heading", "std_speed", "std_R",
    "antenna_x", "antenna_y", "antenna_lat", "antenna_lon",
    "delta", "omega", "wheel_locked", "wheel_spin", "gnss_mode", "alpha_f_gnss", "alpha_r_gnss",
)


@dataclass
class CoreCounters:
    """What the core counted of its inputs (the filter's own counts: ``ekf.counters``)."""

    inputs: int = 0
    late_applied: int = 0
    late_dropped: int = 0
    nonfinite_inputs: int = 0
    reinits: int = 0
    reorigins: int = 0  # the local plane's origin moved under the car (GnssUpdate._reoriginate)
    lock_events: int = 0
    spin_events: int = 0
    gnss_fixes: int = 0
    gnss_gated: int = 0
    gnss_jumps_suspected: int = 0  # re-initialisations the car's motion ruled out (spoof?)
    gnss_relocations: int = 0  # ... adopted after all, the fixes agreeing for reinit_confirm_s
    gap_resets: int = 0  # gaps longer than max_gap_s, not predicted across: re-initialised
    time_outliers: int = 0  # inputs max_gap_s or more from the others' time, dropped
    time_steps: int = 0  # ... where the next input agreed: the time stepped (a gap reset)


class Outputs:
    """The outputs of ``Estimator``; each applies the deferred controls first (``flush``)."""

    def estimate(self) -> dict:
        """The current estimate as a dict with STATE_FIELDS (SI units, radians ENU)."""
        if self._deferred:
            self.flush()
        x = self.ekf.x
        P = self.ekf.P
        u = self._controls()
        d = self._derived
        self.k.derived(x, u, self._p, self._lever, P, d)
        af, ar, beta, rho, v, yaw, psi, var_psi, var_v, ant_x, ant_y = d.tolist()
        xs = x.tolist()
        r = xs[L.R] if not self.held[L.H_STALE] else self._learned_values()[0]
        out = {
            "t": self.t if self.t is not None else math.nan,
            "x": xs[L.X],
            "y": xs[L.Y],
            "lat": math.nan,
            "lon": math.nan,
            "heading": psi,
            "course": xs[L.NU],
            "speed": v,
            "yaw_rate": yaw,
            "curvature": rho,
            "beta": beta,
            "R": r,
            "R_rel": r / self.car.nominal_radius,
            "C_af": xs[L.CAF],
            "C_ar": xs[L.CAR],
            "F_yf": xs[L.FYF],
            "F_yr": xs[L.FYR],
            "alpha_f": af,
            "alpha_r": ar,
            "std_x": math.sqrt(max(float(P[L.X, L.X]), 0.0) + self._bias_var[0]),
            "std_y": math.sqrt(max(float(P[L.Y, L.Y]), 0.0) + self._bias_var[1]),
            "std_heading": math.sqrt(max(var_psi, 0.0)),
            "std_speed": math.sqrt(max(var_v, 0.0)),
            "std_R": math.sqrt(max(float(P[L.R, L.R]), 0.0)),
            "antenna_x": ant_x,
            "antenna_y": ant_y,
            "antenna_lat": math.nan,
            "antenna_lon": math.nan,
            "delta": float(u[L.DELTA]),
            "omega": float(u[L.OMEGA]),
            "wheel_locked": bool(self.held[L.H_LOCKED]),
            "wheel_spin": bool(self.held[L.H_SPINNING]),
            "gnss_mode": 0,
            "alpha_f_gnss": math.nan,
            "alpha_r_gnss": math.nan,
        }
        c = self.ctl
        if out["t"] - c.slip_gnss_t <= self.alerts.config.slip_gnss_max_age_s:
            out["alpha_f_gnss"], out["alpha_r_gnss"] = c.alpha_f_gnss, c.alpha_r_gnss
        if self.frame is not None:
            self._latlon_into(out, xs[L.X], xs[L.Y], ant_x, ant_y)
        return out

    def _latlon_into(self, out: dict, x: float, y: float, ant_x: float, ant_y: float) -> None:
        """The WGS84 lat/lon of the position and the antenna into ``out``, through the compiled
        ``latlon_of_enu`` with the constants of the frame (taken again when it moved)."""
        frame = self.frame
        if frame is not self._frame_of_c:
            self._frame_of_c, self._frame_c = frame, self.k.vector(frame.consts.tolist())
        en, ll = self._en, self._latlon
        en[0], en[1], en[2], en[3] = x, y, ant_x, ant_y
        self.k.latlon_of_enu(self._frame_c, en, ll)
        out["lat"], out["lon"], out["antenna_lat"], out["antenna_lon"] = ll if type(ll) is list else ll.tolist()

    def health(self) -> dict:
        """Facts the alerts and the status message need besides the state."""
        if self._deferred:
            self.flush()
        c = self.ctl
        t = self.t if self.t is not None else math.nan
        return {
            "gnss_seen": c.gnss_seen,
            "gnss_age_s": (t - c.last_fix_t) if c.gnss_seen else math.inf,
            "gnss_accepted_age_s": (t - c.last_gnss_t) if c.gnss_seen else math.inf,
            "gnss_gated_run": c.gnss_gated_run,
            "last_reset_t": self.last_reset_t,
            "position_initialised": c.pos_init,
            "heading_initialised": c.nu_init,
            "resets": self.ekf.counters.resets,
            "gate_rejections": self.ekf.counters.gated,
            "nonfinite_measurements": self.ekf.counters.nonfinite,
            "late_dropped": self.counters.late_dropped,
            "late_applied": self.counters.late_applied,
            "reinits": self.counters.reinits,
            "gnss_jump_suspect": c.jump_suspect,
            "gnss_jumps_suspected": self.counters.gnss_jumps_suspected,
            "gnss_relocations": self.counters.gnss_relocations,
            "gap_resets": self.counters.gap_resets,
            "time_outliers": self.counters.time_outliers,
            "time_steps": self.counters.time_steps,
            "inputs_stale": self._stale_inputs(),
        }

    def _stale_inputs(self) -> str:
        """Which control inputs no longer drive the model (``navd.estimator.control``'s stale
        inputs): "" when none, else "steer", "wheels" or "steer, wheels"."""
        st = int(self.held[L.H_STALE])
        return ", ".join(n for n, bit in (("steer", STALE_STEER), ("wheels", STALE_WHEELS)) if st & bit)

    def evaluate_alerts(self, est: dict | None = None) -> list[tuple[str, bool, int]]:
        """Update the alerts from an estimate (``estimate()`` if None); returns the changes."""
        if est is None:
            est = self.estimate()
        return self.alerts.update(est["t"], est, self.health())

    def learned(self) -> dict:
        """The parameters worth keeping across restarts."""
        self.flush()
        r, caf, car = self._learned_values()
        return {"R": r, "C_af": caf, "C_ar": car}

    def _learned_values(self) -> tuple[float, float, float]:
        """R, C_af, C_ar as learned: while an input is stale, the values put aside when it went
        stale (``navd.estimator.control``: R then carries the speed between GNSS speeds)."""
        x, h = self.ekf.x, self.held
        st = int(h[L.H_STALE])
        r = float(h[L.H_STALE_R]) if st & STALE_WHEELS else float(x[L.R])
        if st & STALE_STEER:
            return r, float(h[L.H_STALE_CAF]), float(h[L.H_STALE_CAR])
        return r, float(x[L.CAF]), float(x[L.CAR])
