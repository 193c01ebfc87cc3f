"""Fault drives of the estimator (issue 24, sections 2 and 5): a bounded cost for any time gap,
stale control inputs that stop driving the model, and an honest std through both.

Every drive is the simulator's ``paper`` run (rest to 60 mph, a sharp turn, a lock-up stop) with
its CAN frames cut or altered here, through the reference car's DBC and decoder. The fixes are
made here from the simulator's truth with white noise of exactly the std they claim (0.7 m,
0.1 m/s, 0.01 rad course, 0.3 deg dual-antenna heading): the simulated receiver's Gauss-Markov
bias is left out so that NEES measures the filter, not an unmodelled receiver (on the biased
fixes even the clean drive is never in its band). NEES of (x, y, heading) is taken after each
fix, as ``navd.analysis.evaluate.paper_experiment`` does after each pose."""

from __future__ import annotations

import dataclasses
import math

import can
import numpy as np
import pytest

from navd.estimator import control
from navd.estimator.backends import select as kernels
from navd.estimator import layout as L
from navd.estimator.core import CarModel, Estimator, FilterConfig
from navd.estimator.ekf import chi2_ppf, wrap_angle
from navd.analysis.evaluate import _frame, reference_config
from navd.estimator.inputs import GnssFix, PoseObservation, SteerAngle, WheelSpeeds
from navd.estimator.model import h_pose
from navd.app.pipeline import Pipeline
from navd.sim import load_dbc, simulate

pytestmark = pytest.mark.slow

BACKENDS = ["numpy"] + (["numba"] if kernels.numba_kernels() is not None else [])
SIG_POS, SIG_SPD, SIG_CRS, SIG_HDG = 0.7, 0.1, 0.01, math.radians(0.3)
NEES_LO, NEES_HI = chi2_ppf(0.025, 3), chi2_ppf(0.975, 3)


@pytest.fixture(scope="module")
def sim():
    return simulate("paper", seed=0)


@pytest.fixture(scope="module")
def control_ids():
    ids = {m.name: m.frame_id for m in load_dbc().messages}
    return {ids["STEERING"], ids["WHEEL_SPEEDS"]}


def white_fixes(sim, seed: int = 0) -> list[GnssFix]:
    """10 Hz fixes of the antenna from the truth, with white noise of the std they claim."""
    tr = sim.truth
    frame = _frame(sim)
    rng = np.random.default_rng(2000 + seed)
    t = tr["t"]
    ve, vn = np.gradient(tr["x_ant"], t), np.gradient(tr["y_ant"], t)
    out = []
    for k in range(10, len(t), 10):
        lat, lon, _ = frame.to_wgs84(tr["x_ant"][k] + rng.normal(0, SIG_POS), tr["y_ant"][k] + rng.normal(0, SIG_POS))
        spd = math.hypot(ve[k], vn[k])
        kw = {"speed": spd + rng.normal(0, SIG_SPD), "std_speed": SIG_SPD,
              "heading": wrap_angle(tr["psi"][k] + rng.normal(0, SIG_HDG)), "std_heading": SIG_HDG}
        if spd > 1.0:
            kw.update(course=wrap_angle(math.atan2(vn[k], ve[k]) + rng.normal(0, SIG_CRS)), std_course=SIG_CRS)
        out.append(GnssFix(float(t[k]), float(lat), float(lon), std_east=SIG_POS, std_north=SIG_POS, **kw))
    return out


@dataclasses.dataclass
class Run:
    t: np.ndarray  # the estimator's time at each sample (after each fix)
    err: np.ndarray  # position error of G (m)
    nees: np.ndarray  # of (x, y, heading)
    stale: list  # health()["inputs_stale"] at each sample
    reasons: list  # AlertEngine.degraded_reasons at each sample
    degraded: np.ndarray  # ESTIMATE_DEGRADED active
    est: Estimator

    def in_band(self, sel=None) -> float:
        sel = np.ones(len(self.t), bool) if sel is None else sel
        return float(np.mean((self.nees[sel] >= NEES_LO) & (self.nees[sel] <= NEES_HI)))


def run_drive(sim, frames: list, arrival: dict | None = None, backend: str | None = None,
              fixes: list | None = None) -> Run:
    """Feed the frames (in arrival order: ``arrival`` maps id(frame) to when it arrived, for a
    frame whose stamp is absurd) and the white fixes (50 ms after their time of validity)
    through the daemon's pipeline; sample after each fix from 2 s on."""
    tr = sim.truth
    cfg = reference_config()
    if backend is not None:
        cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, backend=backend))
    pipe = Pipeline(cfg, frame=_frame(sim), gnss_expected=True, defer_controls=True)
    est = pipe.estimator
    arrival = arrival or {}
    events = [(arrival.get(id(m), m.timestamp), 0, m) for m in frames]
    events += [(arrival.get(id(f), f.t + 0.05), 1, f) for f in (white_fixes(sim) if fixes is None else fixes)]
    events.sort(key=lambda e: (e[0], e[1]))
    rows, stale, reasons = [], [], []
    z, H = np.empty(3), np.empty((3, L.N_STATE))
    for _, kind, item in events:
        if kind == 0:
            pipe.on_frame(item)
            continue
        est.process(item)
        est.evaluate_alerts()
        t = est.t
        if not (est.ctl.pos_init and tr["t"][0] + 2.0 <= t <= tr["t"][-1]):
            continue
        h_pose(est.ekf.x, est._controls(), est._p, z, H)
        Pz = H @ est.ekf.P @ H.T
        e = np.array([z[0] - np.interp(t, tr["t"], tr["x"]), z[1] - np.interp(t, tr["t"], tr["y"]),
                      wrap_angle(z[2] - np.interp(t, tr["t"], tr["psi"]))])
        rows.append((t, math.hypot(e[0], e[1]), float(e @ np.linalg.solve(Pz, e)),
                     est.alerts.state()["ESTIMATE_DEGRADED"][0]))
        stale.append(est.health()["inputs_stale"])
        reasons.append(est.alerts.degraded_reasons)
    a = np.array(rows)
    return Run(a[:, 0], a[:, 1], a[:, 2], stale, reasons, a[:, 3].astype(bool), est)


@pytest.fixture(scope="module")
def clean(sim):
    return run_drive(sim, sim.can_frames)


def test_the_clean_drive_is_the_reference(clean):
    """The yardstick of the fault drives: NEES in its band 88 % of the time, error under 1.1 m,
    and no input stale, no gap, no time outlier."""
    assert clean.in_band() >= 0.85, clean.in_band()
    assert clean.err.max() < 1.1
    assert not any(clean.stale)
    c = clean.est.counters
    assert (c.gap_resets, c.time_outliers, c.time_steps) == (0, 0, 0)


def test_can_silent_4_s_while_accelerating(sim):
    """No CAN frame from 5 to 9 s, while the car accelerates from 3.9 to 15 m/s. Before: the
    wheel speed was held at 3.9 m/s, 77 fixes were gated, R went to 1.13 x nominal, the error
    reached 20 m and NEES was in its band 10 % of the time around the silence (64 % over the
    drive). Now the receiver's speed drives the model while the wheels are stale: no fix gated,
    the error stays under 1.1 m, NEES in its band as on the clean drive, and the core's health
    says which inputs are stale while they are."""
    t0 = sim.truth["t"][0]
    w0, w1 = t0 + 5.0, t0 + 9.0
    run = run_drive(sim, [m for m in sim.can_frames if not w0 <= m.timestamp < w1])
    assert run.in_band() >= 0.80, run.in_band()
    around = (run.t >= w0) & (run.t <= w1 + 3.0)
    assert run.in_band(around) >= 0.80, run.in_band(around)
    assert run.err.max() < 1.1, run.err.max()
    assert run.est.counters.gnss_gated == 0
    # stale from control_stale_s (0.5 s) after the last frame until the first one back
    cs = run.est.cfg.control_stale_s
    stale = np.array([bool(s) for s in run.stale])
    assert stale[(run.t > w0 + cs + 0.1) & (run.t < w1)].all()
    assert not stale[(run.t < w0 + cs - 0.1) | (run.t > w1 + 0.1)].any()
    assert {run.stale[i] for i in np.flatnonzero(stale)} == {"steer, wheels"}


def test_can_silent_learns_nothing_from_held_values(sim, clean):
    """R and the stiffnesses come out of the silence as they went in: the drive's learned
    values at the end are the clean drive's to 0.5 % (before: R 1.13 x nominal after it)."""
    t0 = sim.truth["t"][0]
    run = run_drive(sim, [m for m in sim.can_frames if not t0 + 5.0 <= m.timestamp < t0 + 9.0])
    a, b = run.est.learned(), clean.est.learned()
    for key in ("R", "C_af", "C_ar"):
        assert a[key] == pytest.approx(b[key], rel=0.005), (key, a, b)


def test_no_can_at_all_is_gnss_only_with_an_honest_std(sim, control_ids):
    """Not one steer or wheel frame. Before: the model stood still at the held zero speed,
    304 fixes were gated, the error reached 243 m while std_x said 0.1-1.5 m, NEES in its band
    5 % of the time. Now: GNSS-only, the error under 1 m, NEES in its band at least 80 % of
    the time, the inputs stale all along, the learned R and stiffnesses as they were when the
    inputs went stale."""
    run = run_drive(sim, [m for m in sim.can_frames if m.arbitration_id not in control_ids])
    assert run.in_band() >= 0.80, run.in_band()
    assert run.err.max() < 1.0, run.err.max()
    assert run.est.counters.gnss_gated == 0
    assert set(run.stale) == {"steer, wheels"}
    cfg = run.est.cfg
    # as they were at control_stale_s, 0.5 s into the drive at a standstill: the start's, to 0.1 %
    start = {"R": run.est.car.nominal_radius, "C_af": cfg.c_af, "C_ar": cfg.c_ar}
    assert run.est.learned() == pytest.approx(start, rel=1e-3)


def _absurd(sim, control_ids, jump: float) -> tuple[list, dict]:
    """The drive with one steer or wheel frame at 20 s stamped ``jump`` s off, where it arrived."""
    frames = list(sim.can_frames)
    k = next(i for i, m in enumerate(frames) if m.timestamp >= sim.truth["t"][0] + 20.0
             and m.arbitration_id in control_ids)
    m = frames[k]
    frames[k] = can.Message(timestamp=m.timestamp + jump, arbitration_id=m.arbitration_id, data=m.data,
                            is_extended_id=False, channel=m.channel)
    return frames, {id(frames[k]): m.timestamp}


@pytest.mark.parametrize("jump", [1e6, 1e8, -1e6])
def test_one_absurd_timestamp_is_dropped_and_counted(sim, control_ids, clean, jump):
    """One frame with one digit changed in its stamp. Before, +1e6 s predicted 2e7 steps
    (about 50 s here) and then dropped the rest of the drive as late (4,620 inputs; no state
    after 20 s); +1e8 s hung. Now it is held until the next input, which disagrees: dropped
    and counted, nothing predicted across it, the drive the clean drive's but for that frame."""
    frames, arrival = _absurd(sim, control_ids, jump)
    run = run_drive(sim, frames, arrival)
    c = run.est.counters
    assert (c.time_outliers, c.time_steps, c.gap_resets, c.late_dropped) == (1, 0, 0, 0)
    assert len(run.t) == len(clean.t) and run.t.max() <= sim.truth["t"][-1]
    assert run.in_band() >= 0.80, run.in_band()
    assert run.err.max() < 1.1
    np.testing.assert_allclose(run.err, clean.err, atol=0.05)


@pytest.mark.parametrize("step", [3600.0, -3600.0])
def test_a_real_step_of_the_time_resets_and_the_fixes_take_over(sim, step):
    """Every input from 20 s on stamped 1 h later (the clock stepped forward) or earlier (back,
    where before every later input was dropped as late): the second input on the new time
    confirms the step; the filter is not predicted across the hour but re-initialised
    (position and heading from the next fixes, R kept), counted, and ESTIMATE_DEGRADED raised;
    2 s later the error is as small as before."""
    t0 = sim.truth["t"][0]
    frames = [m if m.timestamp < t0 + 20.0 else
              can.Message(timestamp=m.timestamp + step, arbitration_id=m.arbitration_id, data=m.data,
                          is_extended_id=False, channel=m.channel) for m in sim.can_frames]
    pipe = Pipeline(reference_config(), frame=_frame(sim), gnss_expected=True, defer_controls=True)
    est = pipe.estimator
    fixes = white_fixes(sim)
    # in the order they arrived (their true times), with the stamps of the stepped clock
    events = sorted([(m0.timestamp, 0, m) for m0, m in zip(sim.can_frames, frames)]
                    + [(f.t + 0.05, 1, f if f.t < t0 + 20.0 else dataclasses.replace(f, t=f.t + step)) for f in fixes],
                    key=lambda e: (e[0], e[1]))
    r_before = None
    err_after = []
    tr = sim.truth
    for _, kind, item in events:
        if kind == 0:
            pipe.on_frame(item)
        else:
            est.process(item)
            est.evaluate_alerts()
            if est.t < t0 + 20.0:
                r_before = est.learned()["R"]
            elif est.t < t0 + step + 20.3:
                assert est.health()["last_reset_t"] >= t0 + step + 20.0
                assert est.alerts.state()["ESTIMATE_DEGRADED"][0]
            if t0 + step + 22.0 <= est.t <= t0 + step + 32.0:
                tt = est.t - step
                err_after.append(math.hypot(est.ekf.x[L.X] - np.interp(tt, tr["t"], tr["x"]),
                                            est.ekf.x[L.Y] - np.interp(tt, tr["t"], tr["y"])))
    c = est.counters
    assert (c.time_steps, c.gap_resets, c.time_outliers) == (1, 1, 0)
    # back: the history before the step is of the old clock, so the one fix valid 1 ms before
    # the first input on the new one (it arrives 50 ms late) has nothing to rewind to
    assert c.late_dropped == (0 if step > 0 else 1)
    assert est.ekf.counters.resets == 0  # not a numerical reset: the gap's own
    assert max(err_after) < 1.1, max(err_after)
    assert est.learned()["R"] == pytest.approx(r_before, rel=0.01)


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_kernel_resets_a_gap_in_one_step(backend):
    """predict_to over 1e8 s (2e9 steps of max_step_s): one gap reset, O(1). The position
    variance back to init_std_pos^2, the heading's to pi^2, the forces zero; R, the stiffnesses
    and their covariance kept."""
    est = Estimator(CarModel(), FilterConfig(backend=backend))
    est.process(SteerAngle(1.8e9, 0.01))
    est.process(WheelSpeeds(1.8e9, 10.0, 10.0, 10.0, 10.0))
    x, P = est.ekf.x, est.ekf.P
    x[L.FYF], x[L.FYR] = 800.0, 700.0
    P[L.R, L.CAF] = P[L.CAF, L.R] = 1.5
    kept = P[np.ix_([L.R, L.CAF, L.CAR], [L.R, L.CAF, L.CAR])].copy()
    r = x[L.R]
    args = (est._p, est._qdiag, est._qdiag_lock, est._k, est._u, est._F, est.ekf._x_tmp, est.ekf._P_tmp)
    code = est.k.predict_to(x, P, est.held, est.t, est.t + 1e8, *args)
    assert code == control.FLAG_GAP
    cfg = est.cfg
    assert P[L.X, L.X] == P[L.Y, L.Y] == cfg.init_std_pos**2 and P[L.NU, L.NU] == math.pi**2
    assert x[L.FYF] == x[L.FYR] == 0.0 and P[L.FYF, L.FYF] == cfg.init_std_force**2
    assert x[L.R] == r
    np.testing.assert_array_equal(P[np.ix_([L.R, L.CAF, L.CAR], [L.R, L.CAF, L.CAR])], kept)
    assert np.count_nonzero(P[L.X]) == 1


@pytest.mark.skipif("numba" not in BACKENDS, reason="numba not installed")
def test_stale_inputs_give_the_same_numbers_on_both_backends(sim, control_ids):
    """The stale path (predict_stale) is one source for both backends: the no-CAN drive's
    errors agree to a micrometre."""
    frames = [m for m in sim.can_frames if m.arbitration_id not in control_ids]
    a, b = run_drive(sim, frames, backend="numpy"), run_drive(sim, frames, backend="numba")
    np.testing.assert_allclose(a.err, b.err, atol=1e-6)


def run_pose_drive(sim, frames: list) -> Run:
    """The paper's experiment (``navd.analysis.evaluate.paper_experiment``): a pose (x, y, heading) every
    10 ms with 1 m and 2 deg of white noise, no speed measured at all; the frames as given.
    NEES after each pose from 1 s on."""
    tr = sim.truth
    pipe = Pipeline(reference_config(), frame=_frame(sim), gnss_expected=False)
    est = pipe.estimator
    rng = np.random.default_rng(1000)
    n = len(tr["t"])
    noise = rng.normal(size=(n, 3)) * [1.0, 1.0, math.radians(2.0)]
    events = sorted([(m.timestamp, 0, m) for m in frames] + [(float(tr["t"][k]), 1, k) for k in range(n)],
                    key=lambda e: (e[0], e[1]))
    rows, stale = [], []
    z, H = np.empty(3), np.empty((3, L.N_STATE))
    for t, kind, item in events:
        if kind == 0:
            pipe.on_frame(item)
            continue
        k = item
        est.process(PoseObservation(t, tr["x"][k] + noise[k, 0], tr["y"][k] + noise[k, 1],
                                    wrap_angle(tr["psi"][k] + noise[k, 2]), 1.0, math.radians(2.0)))
        if not (est.ctl.pos_init and t >= tr["t"][0] + 1.0):
            continue
        h_pose(est.ekf.x, est._controls(), est._p, z, H)
        Pz = H @ est.ekf.P @ H.T
        e = np.array([z[0] - tr["x"][k], z[1] - tr["y"][k], wrap_angle(z[2] - tr["psi"][k])])
        rows.append((t, math.hypot(e[0], e[1]), float(e @ np.linalg.solve(Pz, e))))
        stale.append(est.health()["inputs_stale"])
    a = np.array(rows)
    return Run(a[:, 0], a[:, 1], a[:, 2], stale, [], np.zeros(len(a), bool), est)


def test_position_only_observations_without_can(sim, control_ids):
    """No CAN, and no speed measured either: poses only (a receiver giving GGA and nothing
    else is the same). Before: the held zero speed pinned the model, 3,621 of the 4,201 poses
    were gated, the error reached 537 m, NEES in its band 5 % of the time. Now the position and the
    course random-walk as an unknown speed and yaw rate would move them: error under 5 m,
    NEES in its band at least 80 % of the time."""
    run = run_pose_drive(sim, [m for m in sim.can_frames if m.arbitration_id not in control_ids])
    assert run.in_band() >= 0.80, run.in_band()
    assert run.err.max() < 5.0, run.err.max()
    assert run.est.ekf.counters.gated_by_kind.get("pose", 0) < 50
    assert set(run.stale) == {"steer, wheels"}


def test_position_only_observations_through_a_can_silence(sim):
    """The paper's experiment with CAN silent from 5 to 9 s while the car accelerates. Before:
    3,313 poses gated, the error 367 m, NEES in its band 11 % of the time. Now under 1.5 m and
    at least 80 % (the clean drive: 0.54 m, 95 %)."""
    t0 = sim.truth["t"][0]
    run = run_pose_drive(sim, [m for m in sim.can_frames if not t0 + 5.0 <= m.timestamp < t0 + 9.0])
    assert run.in_band() >= 0.80, run.in_band()
    assert run.err.max() < 1.5, run.err.max()
    assert run.est.ekf.counters.gated_by_kind.get("pose", 0) < 50


def test_a_fix_dated_a_year_ahead_is_dropped_and_counted(sim, clean):
    """One fix at 20 s whose date is a year ahead (one RMC with a wrong date; before, it hung
    the replay as a predict of 6e8 steps): dropped, counted, the drive the clean drive's."""
    fixes = white_fixes(sim)
    k = next(i for i, f in enumerate(fixes) if f.t >= sim.truth["t"][0] + 20.0)
    arrival = {}
    fixes[k] = dataclasses.replace(fixes[k], t=fixes[k].t + 365 * 86400.0)
    arrival[id(fixes[k])] = fixes[k].t - 365 * 86400.0 + 0.05
    run = run_drive(sim, sim.can_frames, arrival, fixes=fixes)
    c = run.est.counters
    assert (c.time_outliers, c.time_steps, c.gap_resets) == (1, 0, 0)
    assert run.in_band() >= 0.80 and run.err.max() < 1.1
    assert len(run.t) == len(clean.t) and run.t.max() <= sim.truth["t"][-1]  # the filter's time never jumped


def test_an_absurd_first_input_does_not_become_the_time_base():
    """The very first input stamped 1e6 s ahead, then a drive on the right time: the drive's
    first two inputs say the time is theirs, so the filter steps back to it (one time step, one
    gap reset) and tracks the drive as if the absurd input had not been; O(1) throughout."""
    from test_core import CAR, drive  # the filter's own model as the truth

    inputs, truth = drive(n=600)
    est = Estimator(CAR, FilterConfig())
    est.process(SteerAngle(inputs[0].t + 1e6, 0.0))
    for inp in inputs:
        est.process(inp)
    c = est.counters
    assert (c.time_steps, c.gap_resets, c.time_outliers, c.late_dropped) == (1, 1, 0, 0)
    assert est.t == truth[-1][0]
    x_true = truth[-1][1]
    e = est.estimate()
    assert math.hypot(e["x"] - x_true[L.X], e["y"] - x_true[L.Y]) < 0.5
