"""What the estimator is told: its tuning (the ``filter`` section) and the car's geometry.

Kept apart from ``navd.estimator.core`` so that reading a configuration does not load the
filter and its compiled kernels."""

from __future__ import annotations

from dataclasses import dataclass

from navd.ranges import ranged


@dataclass(frozen=True)
class FilterConfig:
    """Tuning of the filter (the ``filter`` configuration section). SI units.

    Process noise is given as the standard deviation a random walk gains per sqrt(second):
    Q = diag(q^2) * dt.
    """

    #: "auto" (numba when installed), "numba" or "numpy"
    backend: str = "auto"
    #: relaxation gain lambda of the tyre-force update (0 < lambda <= 1)
    relax: float = ranged(0.5, 0.01, 1, "")
    #: how far back (s) a late measurement may still be applied at its own time
    history_s: float = ranged(1.0, 0.05, 10, "s")
    #: the longest single prediction step (s); longer gaps are split
    max_step_s: float = ranged(0.05, 0.001, 0.5, "s")
    #: initial cornering stiffnesses (N/rad, per axle)
    c_af: float = ranged(100000.0, 1000, 5e6, "N/rad")
    c_ar: float = ranged(110000.0, 1000, 5e6, "N/rad")
    #: initial standard deviations
    init_std_pos: float = ranged(10.0, 0.01, 10000, "m")
    init_std_nu: float = ranged(0.5, 0.001, 3.2, "rad")
    init_std_r_rel: float = ranged(0.02, 0.001, 0.5, "")
    init_std_force: float = ranged(500.0, 1, 100000, "N")
    init_std_c_rel: float = ranged(0.15, 0.001, 1, "")
    #: process noise (std per sqrt(s))
    q_pos: float = ranged(0.05, 0, 10, "m/sqrt(s)")
    q_nu: float = ranged(0.02, 0, 1, "rad/sqrt(s)")
    q_r: float = ranged(0.003, 0, 0.1, "m/sqrt(s)")
    q_force: float = ranged(3000.0, 0, 100000, "N/sqrt(s)")
    q_c: float = ranged(1000.0, 0, 100000, "(N/rad)/sqrt(s)")
    #: R's process noise during a lock-up with no rolling wheel to tell the speed (m per sqrt(s))
    q_r_lock: float = ranged(0.3, 0, 1, "m/sqrt(s)")
    #: detect wheel lock and spin and drive the model with the wheels still rolling (off: trust
    #: the front wheels whatever they say, as the paper's filter does)
    slip_handling: bool = True
    #: wheel lock: front wheel speed below this fraction of the reference speed ...
    lock_ratio: float = ranged(0.5, 0.05, 0.95, "")
    #: ... with the reference above this speed (m/s)
    lock_min_speed: float = ranged(2.0, 0.1, 20, "m/s")
    #: the fastest plausible deceleration of a sliding car (m/s^2), for the reference speed
    lock_max_decel: float = ranged(10.0, 1, 30, "m/s^2")
    #: wheel spin: front wheel speed above spin_ratio x rear + spin_margin (m/s)
    spin_ratio: float = ranged(1.15, 1.01, 3, "")
    spin_margin: float = ranged(0.5, 0, 10, "m/s")
    #: gate probabilities (chi-square) per observation kind; 1.0 disables a gate
    gate_gnss_pos: float = ranged(0.9999, 0.5, 1, "")
    gate_course: float = ranged(0.999, 0.5, 1, "")
    gate_speed: float = ranged(0.999, 0.5, 1, "")
    gate_heading: float = ranged(0.999, 0.5, 1, "")
    gate_pose: float = ranged(0.99999, 0.5, 1, "")
    #: course over ground is used only above this speed (m/s)
    min_speed_for_course: float = ranged(3.0, 0, 30, "m/s")
    #: GNSS speed is used as an observation only above this speed (m/s) (Doppler speed at a
    #: standstill is noise and would teach R nonsense)
    min_speed_for_speed: float = ranged(1.0, 0, 30, "m/s")
    #: default 1-sigma of GNSS course (rad) and speed (m/s) when the receiver gives none
    gnss_std_course: float = ranged(0.02, 0.001, 3.2, "rad")
    gnss_std_speed: float = ranged(0.2, 0.01, 10, "m/s")
    #: re-initialise the position after this many consecutive gated GNSS positions spanning
    #: at least reinit_after_s (a persistent disagreement, e.g. after a long tunnel). Shorter
    #: spells of gated fixes are multipath, which the gate is there to reject: jumps of a few
    #: seconds must not move the estimate.
    reinit_after_gated: int = ranged(10, 1, 10000, "")
    reinit_after_s: float = ranged(10.0, 0.1, 600, "s")
    #: ... unless the car's own motion rules the jump out: a re-initialisation moving the
    #: estimate by more than reinit_max_jump_m + reinit_max_jump_frac x the path the wheels
    #: drove since the last accepted fix (+ 5 sigma of the position) is a suspected spoof. The
    #: estimate then dead-reckons on (ESTIMATE_DEGRADED) and jumps only once the fixes have
    #: kept one offset from it (the car's motion and theirs agreeing) for reinit_confirm_s
    #: and reinit_after_gated fixes: a relocation the wheels did not see (a ferry, a tow).
    reinit_max_jump_m: float = ranged(100.0, 1, 10000, "m")
    reinit_max_jump_frac: float = ranged(0.2, 0, 10, "")
    reinit_confirm_s: float = ranged(30.0, 1, 3600, "s")
    #: bounds the estimate is held within (stiffness N/rad; R relative to nominal)
    c_min: float = ranged(15000.0, 1000, 5e6, "N/rad")
    c_max: float = ranged(1.0e6, 1000, 5e6, "N/rad")
    #: the largest slip angle (rad) the linear-tyre state may express: |F_y| <= C * max_slip
    max_slip: float = ranged(0.3, 0.01, 1.5, "rad")
    r_rel_min: float = ranged(0.5, 0.1, 1, "")
    r_rel_max: float = ranged(5.0, 1, 10, "")
    #: a gap (s) between two inputs longer than this is not predicted across: the filter
    #: re-initialises as after a long outage (position and heading unknown until the next
    #: fixes, the learned R and stiffnesses kept). An input this far from the time of the
    #: others is held until the next input says the time really stepped; else dropped
    max_gap_s: float = ranged(5.0, 0.5, 60, "s")
    #: a steer angle or wheel speeds input older than this (s) no longer drives the model
    #: (``navd.estimator.control``'s stale inputs): ESTIMATE_DEGRADED says "can inputs stale"
    control_stale_s: float = ranged(0.5, 0.02, 10, "s")
    #: while the wheel speeds are stale and no GNSS speed is fresh: the speed's random walk
    #: (m/s^2 per sqrt(s), a plausible acceleration)
    q_acc_stale: float = ranged(1.0, 0, 20, "m/s^2/sqrt(s)")
    #: while the steer angle is stale: the tyre forces' random walk (N per sqrt(s))
    q_force_stale: float = ranged(3000.0, 0, 100000, "N/sqrt(s)")
    #: the slowly varying part of a receiver's error (multipath, atmosphere; metres per axis,
    #: correlated over tens of seconds) that no filter can average away: an estimate that
    #: follows the fixes carries it. It is added to the position std navd reports (never above
    #: the std the fixes claim, so an RTK receiver's centimetres stay centimetres); the
    #: filter's own covariance and its gain do not change
    gnss_bias_std_m: float = ranged(1.0, 0, 100, "m")

    def validate(self) -> list[tuple[str, str]]:
        """Problems as (key, reason): the relations between keys (each key's own range is its
        field's, navd.ranges, which the config loader checks first)."""
        out = []
        if self.backend not in ("auto", "numba", "aot", "numpy"):
            out.append(("backend", "must be auto, numba, aot or numpy"))
        if self.c_min >= self.c_max:
            out.append(("c_min", "must be below c_max"))
        if not self.max_gap_s > max(self.history_s, self.max_step_s):
            out.append(("max_gap_s", "must be above history_s and max_step_s"))
        return out


@dataclass(frozen=True)
class CarModel:
    """What the core needs of the car profile: geometry, mass, nominal wheel radius (m) and
    the GNSS antenna lever arm (m, forward and left of G)."""

    a: float = 1.2
    b: float = 1.4
    mass: float = 1500.0
    nominal_radius: float = 0.31
    antenna_forward: float = 0.0
    antenna_left: float = 0.0
