"""navd.gnss.clock.GnssClock: fix times onto navd's clock, in sync and out of it."""

from __future__ import annotations

import math

import pytest

from navd.gnss.clock import GnssClock
from navd.estimator.inputs import GnssFix

T = 1_780_315_200.0  # a fix time (UTC epoch s)


def test_synced_clock_keeps_fix_times():
    c = GnssClock(latency_s=0.1, max_sync_error_s=1.0)
    # arrivals 0.1 s late plus 0..0.3 s of transport jitter: within 1 s of sync
    for i, jitter in enumerate((0.0, 0.3, 0.05, 0.2)):
        t = T + 0.1 * i
        assert c.map_time(t, t + 0.1 + jitter) == t
    assert c.synced and c.offset == 0.0 and c.resyncs == 0


def test_replay_offset_is_the_minimum_delay_minus_latency():
    # (tolerances 1e-3: the least delay may rise by drift_rate, 100 ppm, per second since it was seen)
    # canplayer re-stamps CAN at "now" (1000 s later) while gpsfake keeps the recorded times;
    # transport adds 0..40 ms to the 0.1 s latency
    c = GnssClock(latency_s=0.1)
    shift = 1000.0
    jitters = [0.04, 0.01, 0.03, 0.0, 0.02, 0.035]
    mapped = []
    for i, j in enumerate(jitters):
        t = T + 0.1 * i
        mapped.append(c.map_time(t, t + shift + 0.1 + j))
    assert not c.synced
    assert c.resyncs == 1  # the first out-of-sync fix established the mapping
    # after the 0-jitter fix the offset is exact: shift
    assert c.offset == pytest.approx(shift, abs=1e-3)
    assert mapped[-1] == pytest.approx(T + 0.5 + shift, abs=1e-4)
    # before it, the offset was the least jitter seen so far (0.04, then 0.01)
    assert mapped[0] == pytest.approx(T + shift + 0.04, abs=1e-3)
    assert mapped[1] == pytest.approx(T + 0.1 + shift + 0.01, abs=1e-3)


def test_least_delay_rises_only_at_the_drift_rate():
    """Seconds of fixes all delayed (a starved reader) must not drag the mapping late; a
    drifting computer clock (here 50 ppm slow against GNSS) is followed."""
    c = GnssClock(latency_s=0.0, drift_rate=1e-4)
    shift = 50.0
    c.map_time(T, T + shift)  # delay exactly shift
    for i in range(1, 200):  # 20 s of fixes all 0.2 s late
        c.map_time(T + 0.1 * i, T + 0.1 * i + shift + 0.2)
    # the least delay may have risen by at most 100 ppm of the 20 s
    assert c.offset == pytest.approx(shift, abs=20.1 * 1e-4 + 1e-9)
    # a clock drifting 50 ppm is followed within its drift over the window
    d = GnssClock(latency_s=0.0, drift_rate=1e-4)
    for i in range(0, 6000):  # 600 s
        t = T + 0.1 * i
        d.map_time(t, t + shift + 50e-6 * (0.1 * i))
    assert d.offset == pytest.approx(shift + 50e-6 * 599.9, abs=1e-6)


def test_one_late_fix_keeps_the_mapping_a_run_of_them_resyncs():
    c = GnssClock(latency_s=0.1, late_resync=5)
    c.map_time(T, T + 500.1)
    assert c.offset == pytest.approx(500.0) and c.resyncs == 1
    # one fix 3 s late (a descheduled reader): still mapped with the old offset
    assert c.map_time(T + 1, T + 1 + 503.1) == pytest.approx(T + 1 + 500.0, abs=1e-3)
    assert c.late == 1 and c.resyncs == 1
    assert c.map_time(T + 2, T + 2 + 500.12) == pytest.approx(T + 2 + 500.0, abs=1e-3)
    # the replay restarts 300 s later: after 5 late fixes in a row the mapping is rebuilt
    for i in range(3, 8):
        t = c.map_time(T + i, T + i + 800.1)
    assert c.resyncs == 2
    assert t == pytest.approx(T + 7 + 800.0, abs=1e-3)


def test_early_fix_resyncs_at_once_and_ntp_sync_returns_to_fix_times():
    c = GnssClock(latency_s=0.1)
    c.map_time(T, T + 500.1)
    # a fix earlier than the mapping allows: the clock jumped back, re-sync at once
    assert c.map_time(T + 1, T + 1 + 200.1) == pytest.approx(T + 1 + 200.0, abs=1e-6)
    assert c.resyncs == 2
    # the system clock gets synchronised (NTP): back to fix times as they are
    assert c.map_time(T + 2, T + 2.1) == T + 2
    assert c.synced and c.offset == 0.0 and c.resyncs == 3


def test_map_fix_keeps_gnss_time_and_nan_arrival():
    c = GnssClock(latency_s=0.1)
    f = GnssFix(t=T, lat=51.0, lon=-1.0, extra={"t_arrival": T + 20.1})
    g = c.map_fix(f)
    assert g.t == pytest.approx(T + 20.0) and g.extra["t_gnss"] == T and g.lat == 51.0
    # no arrival time: left alone
    h = GnssFix(t=T, lat=51.0, lon=-1.0)
    assert c.map_fix(h).t == T
    assert c.map_time(math.nan, T) != c.map_time(math.nan, T)  # NaN passes through


def test_bad_arguments():
    with pytest.raises(ValueError):
        GnssClock(latency_s=-0.1)
    with pytest.raises(ValueError):
        GnssClock(latency_s=0.1, max_sync_error_s=0.0)
