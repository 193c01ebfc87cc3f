"""The paper's Results, reproduced and beaten, against the simulator's truth (issue 3), and the
GNSS trouble scenarios (issue 5) at the level of the pipeline the daemon runs.

Every figure here comes from ``navd.analysis.evaluate`` (also printed by ``navd evaluate``): the
reference car's simulated CAN traffic through its DBC and the decoder, the simulated receiver's
NMEA through the parser as it arrives, the same ``Pipeline`` as the daemon."""

from __future__ import annotations


import numpy as np
import pytest

import dataclasses

from navd.analysis.evaluate import gnss_experiment, paper_experiment, reference_config, truth_spans
from navd.sim import simulate

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def paper():
    return paper_experiment(seed=0)


def test_paper_rms_error_beats_the_paper(paper):
    """RMS error at most 25 % of the observation noise over the whole drive, skid included; at
    most 15 %, 15 % and 20 % outside the skid (the paper: about 25 %, 29 %, 20 %)."""
    for k in ("x", "y", "heading"):
        assert paper.rms_frac[k] <= 0.25, (k, paper.rms_frac)
    assert paper.rms_frac_no_skid["x"] <= 0.15, paper.rms_frac_no_skid
    assert paper.rms_frac_no_skid["y"] <= 0.15, paper.rms_frac_no_skid
    assert paper.rms_frac_no_skid["heading"] <= 0.20, paper.rms_frac_no_skid


def test_paper_filter_is_consistent(paper):
    """NEES of (x, y, heading) inside its 95 % chi-square band at least 90 % of the time, and
    the filter's own standard deviation of the order of its real error."""
    assert paper.nees_in_band >= 0.90, paper.nees_in_band
    for k in ("x", "y", "heading"):
        assert 0.3 <= paper.std_frac[k] / paper.rms_frac[k] <= 3.0, (k, paper.std_frac, paper.rms_frac)


def test_paper_skid_alert_at_the_lock_up(paper):
    """SKID within 0.3 s of the simulated front-wheel lock-up, and not before it."""
    assert paper.lock_t is not None
    assert paper.skid_alert_t is not None
    assert 0.0 <= paper.skid_alert_t - paper.lock_t <= 0.3
    assert not paper.false_skid_before_lock
    assert [a[0] for a in paper.alerts].count("SKID") == 1


def _skid_errors(sim, g):
    tr = sim.truth
    st_t = np.array([s["t"] for s in g.states])
    ex = np.array([s["x"] for s in g.states]) - np.interp(st_t, tr["t"], tr["x"])
    ey = np.array([s["y"] for s in g.states]) - np.interp(st_t, tr["t"], tr["y"])
    ev = np.array([s["speed"] for s in g.states]) - np.interp(st_t, tr["t"], tr["speed"])
    sk = np.interp(st_t, tr["t"], tr["skid"]) > 0.5
    return np.hypot(ex, ey)[sk], ev[sk]


def test_the_skid_changes_how_the_filter_weighs_the_wheel():
    """With 10 Hz fixes, a filter that keeps trusting its locked wheel (slip handling off, R a
    slow random walk: the paper's filter) falls tens of metres behind the sliding car; navd's
    core drives the model with the still-rolling rear wheels and stays close."""
    sim = simulate("paper", seed=1)
    cfg = reference_config()
    naive = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, slip_handling=False, q_r=2e-4))
    pos, vel = _skid_errors(sim, gnss_experiment("paper", 1, sim=sim))
    pos_n, vel_n = _skid_errors(sim, gnss_experiment("paper", 1, sim=sim, config=naive))
    assert pos.max() < 3.0 and np.sqrt(np.mean(vel**2)) < 1.0, (pos.max(), vel)
    assert pos_n.max() > 10.0 and np.sqrt(np.mean(vel_n**2)) > 5.0, (pos_n.max(), vel_n)


@pytest.fixture(scope="module")
def paper_gnss():
    return [gnss_experiment("paper", seed) for seed in range(5)]


def test_realistic_gnss_estimate_better_than_raw_fixes(paper_gnss):
    """10 Hz NMEA with 0.7 m white noise, a 1.2 m slowly varying bias and 100 ms latency: the
    antenna estimate is closer to the truth than the raw fixes over five seeds, and never
    meaningfully worse on any one (a bias the filter cannot see dominates some draws)."""
    raw = np.array([g.raw_mean_err_m for g in paper_gnss])
    est = np.array([g.antenna_mean_err_m for g in paper_gnss])
    assert est.mean() < 0.92 * raw.mean(), (est, raw)
    assert np.all(est < raw + 0.15), (est, raw)


def test_realistic_gnss_position_and_heading_errors(paper_gnss):
    for g in paper_gnss:
        assert g.mean_err_m < 4.0
        assert g.heading_rms_deg < 0.5  # with the dual-antenna heading the paper scenario has
    assert np.mean([g.mean_err_m for g in paper_gnss]) < 2.0


SLIDE_ALERTS = {"SKID", "SLIP_FRONT", "SLIP_REAR", "TRACTION_RISK_FRONT", "TRACTION_RISK_REAR"}


@pytest.mark.parametrize("scenario", ["slalom", "urban"])
@pytest.mark.parametrize("seed", [0, 1])
def test_no_false_slide_alerts(scenario, seed):
    g = gnss_experiment(scenario, seed)
    raised = {a[0] for a in g.alerts} & SLIDE_ALERTS
    assert raised == set(), g.alerts
    assert g.mean_err_m < 2.0
    assert g.heading_rms_deg < 1.5  # GNSS course only (no dual antenna) in these scenarios


def test_wet_slide_raises_the_front_then_the_rear_slide_alerts():
    sim = simulate("wet-slide", seed=0)
    g = gnss_experiment("wet-slide", 0, sim=sim)
    tr = sim.truth
    # the slides: slip beyond 4 deg for longer than the alerts' slip_min_on_s (0.2 s); the front
    # also passes 4 deg for 0.15 s as the counter-steer catches the rear slide, too short to alert
    front = [w for w in truth_spans(tr["t"], np.degrees(np.abs(tr["alpha_f"])) > 4.0) if w[1] - w[0] > 0.2]
    rear = [w for w in truth_spans(tr["t"], np.degrees(np.abs(tr["alpha_r"])) > 4.0) if w[1] - w[0] > 0.2]
    # one front slide (the over-steered turn, ~19-22 s), then one rear slide (the handbrake, ~29 s)
    assert len(front) == 1 and len(rear) == 1 and front[0][1] < rear[0][0], (front, rear)
    (f_on, f_off), (r_on, r_off) = front[0], rear[0]
    by: dict = {}
    for name, a, b in g.alerts:
        by.setdefault(name, []).append((a, b))
    # SLIP_FRONT while the front slip angle is beyond 4 degrees (raised within 0.6 s of it), and
    # SLIP_REAR while the rear one is: each raised only in its own slide
    assert [a for a, _ in by.get("SLIP_FRONT", [])] and all(f_on <= a <= f_on + 0.6 for a, _ in by["SLIP_FRONT"]), \
        (f_on, by)
    assert [a for a, _ in by.get("SLIP_REAR", [])] and all(r_on <= a <= r_on + 0.6 for a, _ in by["SLIP_REAR"]), \
        (r_on, by)
    # and cleared within 1 s of the slide's end (slip_min_off_s 0.5 s, the 4 -> 3.5 deg hysteresis)
    assert all(b <= f_off + 1.0 for _, b in by["SLIP_FRONT"]) and all(b <= r_off + 1.0 for _, b in by["SLIP_REAR"])
    # the stiffness collapse under lateral excitation: TRACTION_RISK_FRONT in the front slide
    assert any(f_on - 0.5 <= a <= f_off for a, _ in by.get("TRACTION_RISK_FRONT", [])), (f_on, f_off, by)
    # no lock-up in this scenario: no SKID; and the estimate survives the slides
    assert "SKID" not in by
    assert g.max_err_m < 5.0
    # the dual-antenna slip angles against the truth (their yaw rate is over the last 0.1 s)
    t = np.array([s["t"] for s in g.states])
    for key, rms_max in (("alpha_f", 0.8), ("alpha_r", 1.2)):
        m = np.array([s[key + "_gnss"] for s in g.states])
        ok = np.isfinite(m)
        assert ok.sum() > 1500
        err = np.degrees(m[ok] - np.interp(t[ok] - 0.05, tr["t"], tr[key]))
        assert np.sqrt(np.mean(err**2)) < rms_max, key


@pytest.fixture(scope="module")
def trouble():
    sim = simulate("gnss-trouble", seed=0)
    return sim, gnss_experiment("gnss-trouble", 0, sim=sim)


def _errors(sim, g):
    st_t = np.array([s["t"] for s in g.states])
    ex = np.array([s["x"] for s in g.states]) - np.interp(st_t, sim.truth["t"], sim.truth["x"])
    ey = np.array([s["y"] for s in g.states]) - np.interp(st_t, sim.truth["t"], sim.truth["y"])
    return st_t, np.hypot(ex, ey)


def test_gnss_outage_dead_reckoning_and_gnss_lost(trouble):
    """15 s without fixes: the estimate continues on dead reckoning (error stays small),
    GNSS_LOST is raised after gnss_lost_s and cleared when the fixes return."""
    sim, g = trouble
    (ev,) = [e for e in sim.events if e["kind"] == "gnss_outage"]
    st_t, err = _errors(sim, g)
    during = (st_t >= ev["t_start"]) & (st_t <= ev["t_end"])
    assert err[during].max() < 3.0
    lost = [(a, b) for n, a, b in g.alerts if n == "GNSS_LOST"]
    assert len(lost) == 1
    a, b = lost[0]
    assert ev["t_start"] + 1.5 <= a <= ev["t_start"] + 2.5
    assert ev["t_end"] <= b <= ev["t_end"] + 1.0


def test_multipath_jumps_rejected(trouble):
    """Jumps of 8-15 m for 2-4 s: the estimate moves by less than 1 m at each (its error to the
    truth grows by less than 1 m), and they are not mistaken for lost GNSS."""
    sim, g = trouble
    st_t, err = _errors(sim, g)
    jumps = [e for e in sim.events if e["kind"] == "gnss_jump"]
    assert len(jumps) == 3
    for ev in jumps:
        before = (st_t >= ev["t_start"] - 1.0) & (st_t < ev["t_start"])
        during = (st_t >= ev["t_start"]) & (st_t <= ev["t_end"] + 1.0)
        assert err[during].max() - err[before].mean() < 1.0, ev
        assert not any(n == "GNSS_LOST" and ev["t_start"] <= a <= ev["t_end"] for n, a, _ in g.alerts)
        # but the rejections are reported
        assert any(n == "ESTIMATE_DEGRADED" and ev["t_start"] <= a <= ev["t_end"] for n, a, _ in g.alerts)


def test_gnss_trouble_raw_fix_error_is_over_the_fixes_only(trouble):
    """The outage's no-fix epochs are not fixes: the raw error is the mean over the fixes (it
    read NaN when they were counted), and with the multipath jumps in it the raw fixes are
    worse than navd's antenna estimate, which rejects the jumps."""
    _, g = trouble
    assert np.isfinite(g.raw_mean_err_m)
    assert g.antenna_mean_err_m < 0.6 * g.raw_mean_err_m, (g.antenna_mean_err_m, g.raw_mean_err_m)
