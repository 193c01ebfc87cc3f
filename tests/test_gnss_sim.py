"""The NMEA parser and the geo conversion on the simulator's receiver (navd.sim), against its
truth: fix times, antenna positions, reported accuracy, emission latency."""

from __future__ import annotations

import numpy as np
import pytest

from navd.estimator.geo import LocalFrame
from navd.gnss.nmea import NmeaParser


@pytest.mark.slow
def test_sim_fixes_match_truth_antenna_track():
    from navd.sim import simulate

    r = simulate("slalom", seed=3)
    p = NmeaParser()
    fixes = []
    for t_emit, line in r.nmea:
        fixes += p.feed_line(line, float(t_emit))
    fixes += p.flush()
    assert p.dropped <= 2  # at most a GST after the set was learned short (no bad lines)
    good = [f for f in fixes if f.mode >= 2]
    assert len(good) > 550
    tr = r.truth
    frame = LocalFrame(float(tr["lat"][0]), float(tr["lon"][0]))
    assert frame.to_enu(float(tr["lat"][0]), float(tr["lon"][0]))[0] == pytest.approx(0.0, abs=1e-9)
    t = np.array([f.t for f in good])
    e, n, _ = frame.to_enu(np.array([f.lat for f in good]), np.array([f.lon for f in good]))
    xa = np.interp(t, tr["t"], tr["x_ant"])
    ya = np.interp(t, tr["t"], tr["y_ant"])
    de, dn = e - xa, n - ya
    # sim noise: 0.7 m white + 1.2 m Gauss-Markov per axis (1.39 m 1-sigma, as GST reports)
    for d in (de, dn):
        assert 0.3 < np.std(d) < 2.5 and abs(np.mean(d)) < 3.0
    assert np.sqrt(np.mean(de**2 + dn**2)) < 4.0
    assert {f.extra["std_from"] for f in good} == {"gst"}
    assert np.median([f.std_east for f in good]) == pytest.approx(1.39, abs=0.02)
    # the sentence time is the time of validity; the sim emits 0.1 s later
    lag = np.array([f.extra["t_arrival_first"] - f.t for f in good])
    assert np.median(lag) == pytest.approx(0.1, abs=0.01)
