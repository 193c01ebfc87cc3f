"""navd.gnss.sanity.FixSanity: each reason on a fix built to trip it, and the counters."""

from __future__ import annotations

import math

import pytest

from navd.config import GnssConfig
from navd.estimator.inputs import GnssFix
from navd.gnss.sanity import FixSanity

LAT, LON = 37.72, -122.47
DLAT_PER_M = 1.0 / 111_000.0


def fix(t, dn=0.0, **kw):
    base = dict(t=t, lat=LAT + dn * DLAT_PER_M, lon=LON, std_east=2.0, std_north=2.0, speed=10.0, mode=3)
    base.update(kw)
    return GnssFix(**base)


def test_reasons():
    s = FixSanity(GnssConfig(max_speed=100.0), max_std_m=50.0, max_age_s=1.0)
    assert s.check(fix(10.0)) is None
    assert s.check(fix(10.1, mode=1)) == "no-fix"
    assert s.check(fix(10.1, mode=0, lat=math.nan, lon=math.nan)) == "no-fix"
    assert s.check(fix(10.1, lat=91.0)) == "range"
    assert s.check(fix(10.1, lon=-180.5)) == "range"
    assert s.check(fix(10.1, lat=math.nan)) == "range"
    assert s.check(fix(10.1, alt=50_000.0)) == "range"
    assert s.check(fix(10.1, std_east=60.0)) == "accuracy"
    assert s.check(fix(10.1, std_north=math.nan)) == "accuracy"
    assert s.check(fix(10.1, std_north=0.0)) == "accuracy"
    assert s.check(fix(10.1, speed=101.0)) == "speed"
    assert s.check(fix(10.0)) == "time-backwards"  # same time again
    assert s.check(fix(9.9)) == "time-backwards"
    assert s.check(fix(10.1, extra={"t_arrival": 11.2})) == "stale"
    assert s.check(fix(10.1, 1.0, extra={"t_arrival": 10.3})) is None
    assert s.accepted == 2
    assert dict(s.counts) == {"no-fix": 2, "range": 4, "accuracy": 3, "speed": 1, "time-backwards": 2, "stale": 1}


def test_implied_speed_jump_and_recovery():
    s = FixSanity()
    assert s.check(fix(0.0)) is None
    # 0.1 s later, 40 m away: 400 m/s even after 3 sigma slack (8.5 m)
    assert s.check(fix(0.1, 40.0)) == "speed"
    assert s.check(fix(0.2, 2.0)) is None  # back on track: compared with the last good one
    # 20 m in 0.1 s with 8.5 m slack: 115 m/s -> rejected; 15 m: 65 m/s -> kept
    assert s.check(fix(0.3, 22.0)) == "speed"
    assert s.check(fix(0.4, 17.0)) is None


def test_bad_reference_is_forgotten_after_five():
    s = FixSanity()
    assert s.check(fix(0.0, 5000.0)) is None  # a wild first fix
    reasons = [s.check(fix(0.1 * k, 0.0)) for k in range(1, 8)]
    assert reasons[:5] == ["speed"] * 5
    assert reasons[5] is None and reasons[6] is None


def test_bad_config():
    with pytest.raises(ValueError, match="max_speed"):
        FixSanity(GnssConfig(max_speed=0))
