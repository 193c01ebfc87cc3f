"""Honest uncertainty against bad GNSS (issue 24, section 5): the simulator's drives with their
receiver's NMEA altered as a lying or spoofed receiver would send it, through the NMEA parser and
the same ``Pipeline`` as the daemon, against the simulator's truth.

* a GST std of 1e-300 m for 2 s, and an HDOP of 0.0001 (no GST) for 2 s: floored to the
  source's ``min_std_m`` (``navd.gnss.sanity``);
* a position 50 km away for 15 s: a re-initialisation the wheels rule out is held back
  (``Estimator._jump_plausible``); a relocation the fixes keep for ``reinit_confirm_s`` is
  adopted, and a restart far from the persisted origin starts where the fixes are.

NEES of (x, y, heading of G) at every state output: the error against the truth through the
estimate's pose covariance (``navd.estimator.model.h_pose``'s Jacobian), as ``navd.analysis.evaluate`` does for the
paper's experiment. Its 95 % band holds far less than 80 % of the samples already on the clean
drives: 41 % on the slalom, 0 % on the paper's drive (seed 0). The simulated receiver's 1.2 m
bias, correlated over 60 s, is taken by the filter as white noise, so on fixes it is
overconfident in position (std 0.2 m, error 0.5-3.5 m); on dead reckoning it is the other way
(its std grows faster than its error). These tests hold each fault drive's NEES to its clean
drive's, where the clean one's says anything.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from navd.estimator import layout as L
from navd.gnss.sentences import nmea_checksum
from navd.estimator.ekf import chi2_ppf, wrap_angle
from navd.analysis.evaluate import reference_config
from navd.estimator.geo import LocalFrame
from navd.gnss.nmea import NmeaParser
from navd.estimator.model import h_pose
from navd.app.pipeline import Pipeline
from navd.sim import simulate

pytestmark = pytest.mark.slow

SLIDE_ALERTS = {"SKID", "SLIP_FRONT", "SLIP_REAR", "TRACTION_RISK_FRONT", "TRACTION_RISK_REAR"}
NEES_LO, NEES_HI = chi2_ppf(0.025, 3), chi2_ppf(0.975, 3)
SPOOF_NORTH_M = 50_000.0
#: the relocations: far beyond what the wheels allow, within the plane's 5 km of its origin
#: (farther, the plane itself is issue 24's section 3, another part)
MOVED_NORTH_M = 3_000.0


# ---------------------------------------------------------------------------------------------
# the receiver's sentences, altered
# ---------------------------------------------------------------------------------------------
def _fields(sentence: str) -> list[str]:
    return sentence[1:sentence.index("*")].split(",")


def _sentence(fields: list[str]) -> str:
    body = ",".join(fields)
    return f"${body}*{nmea_checksum(body):02X}"


def tiny_gst(t0: float, t1: float):
    """GST's std of latitude and longitude (and the range rms) 1e-300 m for fixes in [t0, t1) s."""
    def alter(t: float, s: str) -> str | None:
        if t0 <= t < t1 and s[3:6] == "GST":
            f = _fields(s)
            f[2] = f[6] = f[7] = "1e-300"
            return _sentence(f)
        return s
    return alter


def tiny_hdop(t0: float, t1: float):
    """No GST, and GGA's HDOP 0.0001, for fixes in [t0, t1) s."""
    def alter(t: float, s: str) -> str | None:
        if t0 <= t < t1:
            if s[3:6] == "GST":
                return None
            if s[3:6] == "GGA":
                f = _fields(s)
                f[8] = "0.0001"
                return _sentence(f)
        return s
    return alter


def spoof(t0: float, t1: float, d_north_m: float = SPOOF_NORTH_M):
    """GGA's and RMC's latitude moved d_north_m north (by 111,132 m a degree) in [t0, t1) s."""
    dlat = d_north_m / 111_132.0

    def alter(t: float, s: str) -> str | None:
        kind = s[3:6]
        if t0 <= t < t1 and kind in ("GGA", "RMC"):
            f = _fields(s)
            i = 2 if kind == "GGA" else 3
            deg = int(f[i][:2]) + float(f[i][2:]) / 60.0 + dlat
            f[i] = f"{int(deg):02d}{(deg - int(deg)) * 60:09.6f}"
            return _sentence(f)
        return s
    return alter


# ---------------------------------------------------------------------------------------------
# a drive
# ---------------------------------------------------------------------------------------------
class Drive:
    """One simulated drive through the pipeline; per state output (columns of ``rows``): time
    (s from the drive's start), error of x, y (m) and heading (rad) of G against the truth in
    the plane of the simulator's origin, their NEES, and the estimate's lat, lon (deg)."""

    def __init__(self, sim, alter=None, frame: LocalFrame | None = None):
        cfg = reference_config()
        tr = sim.truth
        self.sim = sim
        self.pipe = pipe = Pipeline(cfg, frame=frame or LocalFrame(*sim.origin), gnss_expected=True)
        est = pipe.estimator
        parser = NmeaParser(uere_m=cfg.gnss.uere_m, default_std_m=cfg.gnss.default_std_m,
                            stamp_latency_s=cfg.car.gnss_antenna.stamp_latency_s, source="nmea")
        lines = []
        for (t_emit, s), t_valid in zip(sim.nmea, sim.nmea_valid):
            s = alter(t_valid - sim.t0, s) if alter is not None else s
            if s is not None:
                lines.append((float(t_emit), s))
        z, H = np.empty(3), np.empty((3, L.N_STATE))
        rows, changes = [], []
        self.levels = []  # (t, ESTIMATE_DEGRADED's level, its reasons) at every output

        def outputs(out):
            if out is None or out.state is None:
                return
            t = out.state["t"] - sim.t0
            for name, active, _ in out.alert_changes:
                changes.append((t, name, active))
            self.levels.append((t, est.alerts.levels["ESTIMATE_DEGRADED"], est.alerts.degraded_reasons))
            if not est.ctl.pos_init:
                return
            h_pose(est.ekf.x, est._controls(), est._p, z, H)
            Pz = H @ est.ekf.P @ H.T
            te = est.t
            e = np.array([z[0] - np.interp(te, tr["t"], tr["x"]), z[1] - np.interp(te, tr["t"], tr["y"]),
                          wrap_angle(z[2] - np.interp(te, tr["t"], tr["psi"]))])
            # the covariance navd reports: the filter's, plus the receiver's correlated error
            # that an estimate following the fixes carries (filter.gnss_bias_std_m)
            Po = Pz.copy()
            Po[0, 0] += est._bias_var[0]
            Po[1, 1] += est._bias_var[1]
            rows.append((te - sim.t0, e[0], e[1], e[2], float(e @ np.linalg.solve(Pz, e)),
                         out.state["lat"], out.state["lon"], float(e @ np.linalg.solve(Po, e))))

        frames = sim.can_frames
        i = j = 0
        while i < len(frames) or j < len(lines):
            if j >= len(lines) or (i < len(frames) and frames[i].timestamp <= lines[j][0]):
                outputs(pipe.on_frame(frames[i]))
                i += 1
            else:
                t, line = lines[j]
                for fix in parser.feed_line(line, t):
                    outputs(pipe.on_fix(fix, line, t_now=t))
                j += 1
        self.rows = np.array(rows)
        self.t = self.rows[:, 0]
        self.err = np.hypot(self.rows[:, 1], self.rows[:, 2])
        self.alerts = _intervals(changes, float(tr["t"][-1] - sim.t0))
        self.counters = est.counters

    def nees(self, t0: float = 2.0, t1: float = math.inf) -> np.ndarray:
        return self.rows[(self.t >= t0) & (self.t < t1), 4]

    def nees_out(self, t0: float = 2.0, t1: float = math.inf) -> np.ndarray:
        """NEES through the covariance navd reports (the filter's and the receiver's bias)."""
        return self.rows[(self.t >= t0) & (self.t < t1), 7]

    def nees_out_in_band(self, t0: float = 2.0, t1: float = math.inf) -> float:
        n = self.nees_out(t0, t1)
        return float(np.mean((n >= NEES_LO) & (n <= NEES_HI)))

    def nees_in_band(self, t0: float = 2.0, t1: float = math.inf) -> float:
        """The fraction of state outputs in [t0, t1) s whose NEES is inside its 95 % band."""
        nees = self.nees(t0, t1)
        return float(np.mean((nees >= NEES_LO) & (nees <= NEES_HI)))

    def nees_above(self, t0: float = 2.0, t1: float = math.inf) -> float:
        """... above it: the filter overconfident."""
        return float(np.mean(self.nees(t0, t1) > NEES_HI))

    def raised(self, name: str) -> list[tuple[float, float]]:
        return [(a, b) for n, a, b in self.alerts if n == name]


def _intervals(changes, t_end):
    on, out = {}, []
    for t, name, active in changes:
        if active:
            on[name] = t
        elif name in on:
            out.append((name, on.pop(name), t))
    return sorted(out + [(n, t0, t_end) for n, t0 in on.items()], key=lambda r: r[1])


@pytest.fixture(scope="module")
def paper():
    sim = simulate("paper", seed=0)
    return sim, Drive(sim)


@pytest.fixture(scope="module")
def slalom():
    sim = simulate("slalom", seed=0)
    return sim, Drive(sim)


@pytest.fixture(scope="module")
def urban():
    sim = simulate("urban", seed=0)
    return sim, Drive(sim)


# ---------------------------------------------------------------------------------------------
# a receiver claiming more than it can
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["gst", "hdop"])
@pytest.mark.parametrize("t0", [25.0, 32.0])
def test_a_receiver_claiming_a_tiny_std_for_2_s_changes_nothing(paper, kind, t0):
    """The paper's drive (dual antenna, the sharp turn at 25 s, the lock-up at 33 s) with a GST
    std of 1e-300 m or an HDOP of 0.0001 for the 20 fixes of 2 s. Believed as given (before the
    floor) they made a 92.9 m error at the lock-up (GST at 32 s), false TRACTION_RISK_FRONT and
    _REAR over 27.5-36 s and an 8.3 deg heading RMS (GST at 25 s), ESTIMATE_DEGRADED for
    7.6-10.6 s after a GST one, and NEES inside its band at 0-1.3 % of the samples. Floored to
    0.5 m: the errors and the alerts of the clean drive. (Its NEES is out of band at every
    sample, clean or not: seed 0 draws a 3.5 m receiver bias.)"""
    sim, clean = paper
    d = Drive(sim, (tiny_gst if kind == "gst" else tiny_hdop)(t0, t0 + 2.0))
    assert d.pipe.sanity.floored == 20
    fault = (d.t >= t0) & (d.t <= t0 + 10.0)
    assert d.err.max() <= clean.err.max() + 0.2, (d.err.max(), clean.err.max())
    assert d.err[fault].max() <= clean.err[(clean.t >= t0) & (clean.t <= t0 + 10.0)].max() + 0.2
    heading = np.degrees(np.sqrt(np.mean(d.rows[d.t >= 5.0, 3] ** 2)))
    assert heading < 0.5, heading
    # the same alerts: ESTIMATE_DEGRADED while the first fix's std is large, the lock-up's SKID
    assert [(n, round(a, 1)) for n, a, _ in d.alerts] == [(n, round(a, 1)) for n, a, _ in clean.alerts]
    assert {n for n, _, _ in d.alerts} == {"ESTIMATE_DEGRADED", "SKID"}


@pytest.mark.parametrize("kind", ["gst", "hdop"])
def test_a_receiver_claiming_a_tiny_std_all_drive_long(paper, kind):
    """The issue's case: every fix of the paper's drive with an HDOP of 0.0001 (no GST), or a
    GST std of 1e-300 m. Before the floor: a 27.3 m error (HDOP), 446 m and a non-finite
    covariance (GST), ESTIMATE_DEGRADED all drive long, a false SKID at 3.2 s and false
    TRACTION_RISK alerts (GST). Floored: within 0.2 m of the clean drive, its alerts only."""
    sim, clean = paper
    d = Drive(sim, (tiny_gst if kind == "gst" else tiny_hdop)(0.0, 1e9))
    assert d.pipe.sanity.floored == 420
    assert np.isfinite(d.rows).all()
    assert d.err.max() <= clean.err.max() + 0.2, (d.err.max(), clean.err.max())
    assert [(n, round(a, 1)) for n, a, _ in d.alerts] == [(n, round(a, 1)) for n, a, _ in clean.alerts]


def test_the_floor_holds_on_a_drive_without_a_dual_antenna(slalom):
    """The slalom (GNSS course only) with an HDOP of 0.0001 (or a GST std of 1e-300) for 2 s at
    30 s. Before the floor, HDOP: 18 fixes gated, ESTIMATE_DEGRADED for 2.4 s, a 3.1 m error;
    NEES in band at 24 % (GST 28 %) of the samples against the clean drive's 41 %, and over the
    10 s after the fault a median NEES of 18.1 (13.2) against 5.4. Floored: no gated fix, the
    clean drive's alerts and errors, in band at 33 %, median 9.9 after the fault: a 0.5 m claim
    from a receiver whose error is 1.4 m still makes the filter overconfident for a while."""
    sim, clean = slalom
    for alter in (tiny_hdop(30.0, 32.0), tiny_gst(30.0, 32.0)):
        d = Drive(sim, alter)
        assert d.pipe.sanity.floored == 20
        assert d.counters.gnss_gated == clean.counters.gnss_gated == 0
        assert d.err.max() <= clean.err.max() + 0.2, (d.err.max(), clean.err.max())
        assert d.raised("ESTIMATE_DEGRADED") == clean.raised("ESTIMATE_DEGRADED")
        assert not {n for n, _, _ in d.alerts} & SLIDE_ALERTS
        assert d.nees_in_band() >= clean.nees_in_band() - 0.1, (d.nees_in_band(), clean.nees_in_band())
        after, after_clean = np.median(d.nees(32.0, 42.0)), np.median(clean.nees(32.0, 42.0))
        assert after <= 2.0 * after_clean, (after, after_clean)


# ---------------------------------------------------------------------------------------------
# a spoofed position
# ---------------------------------------------------------------------------------------------
def test_a_spoof_50_km_away_for_15_s_is_not_adopted(slalom):
    """Fixes 50 km north for 15 s (25-40 s) of the slalom. Before: re-initialised onto the
    spoof after 10 s of gated fixes, 50 km off from 35.6 s to 50.6 s, ESTIMATE_DEGRADED
    clear for 4.4 s of that. Now the wheels rule the jump out: the estimate dead-reckons
    through (error under 3.5 m), ESTIMATE_DEGRADED holds from the first gated fix to the first
    accepted one after the spoof, at level 3 with its reason once the jump is refused, and the
    suspected spoof is counted once. NEES: before, above its band (overconfident) at 59 % of
    the samples from the spoof's start to 10 s after its end, against the clean drive's 23 %;
    now at 18 %. (In band over the whole drive: 30 % against 41 % clean: on dead reckoning the
    filter's std grows faster than its error, and 52 % of the spoof's samples are below the
    band.)"""
    sim, clean = slalom
    d = Drive(sim, spoof(25.0, 40.0))
    c = d.counters
    assert (c.gnss_jumps_suspected, c.gnss_relocations, c.reinits) == (1, 0, 0)
    assert d.err.max() < 3.5, d.err.max()
    (on, off), = [w for w in d.raised("ESTIMATE_DEGRADED") if w[0] > 10.0]
    assert 25.0 <= on <= 26.5 and 40.0 <= off <= 43.0, (on, off)
    suspected = [(t, lv) for t, lv, why in d.levels if "gnss jump suspected" in why]
    assert suspected and 35.0 <= suspected[0][0] <= 36.5 and suspected[-1][0] <= 41.0, suspected[:1]
    assert {lv for _, lv in suspected} == {3}
    assert not {n for n, _, _ in d.alerts} & SLIDE_ALERTS
    # not overconfident: no more often above the NEES band than the clean drive
    assert d.nees_above(25.0, 50.0) <= clean.nees_above(25.0, 50.0) + 0.05, \
        (d.nees_above(25.0, 50.0), clean.nees_above(25.0, 50.0))


def _latlon_error(d: Drive, north_m: float) -> np.ndarray:
    """Distance (m) of the estimate's lat/lon from the truth's moved north_m north."""
    tr = d.sim.truth
    lat = np.interp(d.t + d.sim.t0, tr["t"], tr["lat"]) + north_m / 111_132.0
    lon = np.interp(d.t + d.sim.t0, tr["t"], tr["lon"])
    k = math.pi / 180.0 * 6_371_008.8
    return np.hypot((d.rows[:, 5] - lat) * k, (d.rows[:, 6] - lon) * k * np.cos(np.radians(lat)))


def test_a_relocation_the_fixes_keep_is_adopted_after_the_confirm_time(urban):
    """From 20 s of the urban drive on, every fix 3 km north: as after a ferry or a tow the
    wheels did not see (or a spoof that never ends). Held back as a suspected spoof at 30.6 s,
    adopted when the fixes have kept the offset for reinit_confirm_s (30 s) more: from then on
    the estimate is where the fixes say, as close to that truth as the clean drive to its own.
    (Before: adopted at 30.6 s, ESTIMATE_DEGRADED clear from 31.6 s.)"""
    sim, clean = urban
    d = Drive(sim, spoof(20.0, 1e9, MOVED_NORTH_M))
    c = d.counters
    assert (c.gnss_jumps_suspected, c.gnss_relocations, c.reinits) == (1, 1, 1)
    err = _latlon_error(d, MOVED_NORTH_M)
    jumped = d.t[np.argmax(err < 100.0)]
    assert 60.0 <= jumped <= 61.5, jumped
    late = d.t >= jumped + 5.0
    assert err[late].max() < clean.err[clean.t >= jumped + 5.0].max() + 0.5, err[late].max()
    # dead reckoning until then, ESTIMATE_DEGRADED all the while, cleared after the jump
    before = (d.t >= 20.0) & (d.t < jumped)
    assert d.err[before].max() < 6.0, d.err[before].max()
    (on, off), = [w for w in d.raised("ESTIMATE_DEGRADED") if w[0] > 10.0]
    assert 20.0 <= on <= 21.5 and jumped <= off <= jumped + 2.0, (on, off, jumped)


def test_a_restart_far_from_the_persisted_origin_starts_at_the_fixes(urban):
    """navd off while the car was carried 3 km (a ferry): it starts on its persisted origin,
    3 km from the car, and its first fix sets the position; no jump is suspected."""
    sim, clean = urban
    far = LocalFrame(sim.origin[0] - MOVED_NORTH_M / 111_132.0, sim.origin[1], sim.origin[2])
    d = Drive(sim, frame=far)
    assert (d.counters.gnss_jumps_suspected, d.counters.reinits) == (0, 0)
    err = _latlon_error(d, 0.0)
    assert err[d.t >= 5.0].max() < clean.err[clean.t >= 5.0].max() + 0.5, err[d.t >= 5.0].max()


# ---------------------------------------------------------------------------------------------
# the std navd reports, against the simulator's receiver and its correlated bias
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("drive", ["slalom", "urban"])
@pytest.mark.parametrize("fault", ["clean", "gst", "hdop", "spoof"])
def test_the_covariance_navd_reports_holds_its_errors(request, drive, fault):
    """NEES of (x, y, heading) through the covariance navd reports (``std_x``, ``std_y``: the
    filter's plus ``filter.gnss_bias_std_m``, the receiver's correlated error an estimate that
    follows the fixes carries). Before that term, on these drives' simulated receiver (1.2 m
    Gauss-Markov bias over 60 s), the reported std was 0.2 m against errors of 0.5-1.5 m and the
    NEES was above its band at 53 % (slalom) and 60 % (urban) of the clean drive's outputs. Now
    it is inside its band at 88 % and 81 % (seed 0), above it at 0 % and 2 %; the fault drives
    (a GST std of 1e-300 or an HDOP of 0.0001 for 2 s at 30 s, a 50 km spoof over 25-40 s) hold
    it as well: in band 78-95 %, above at most 2 %. Overconfidence is the failure that matters:
    a confident wrong position."""
    sim, clean = request.getfixturevalue(drive)
    alter = {"clean": None, "gst": tiny_gst(30.0, 32.0), "hdop": tiny_hdop(30.0, 32.0),
             "spoof": spoof(25.0, 40.0)}[fault]
    d = clean if alter is None else Drive(sim, alter)
    n = d.nees_out()
    assert d.nees_out_in_band() >= 0.75, d.nees_out_in_band()
    assert np.mean(n > NEES_HI) <= 0.05, np.mean(n > NEES_HI)
    # the filter's own covariance, without the receiver's bias, is the overconfident one
    assert np.mean(d.nees() > NEES_HI) >= 0.3, np.mean(d.nees() > NEES_HI)
