"""navd.gnss.gpsd.GpsdSource against a real gpsd fed by gpsfake (tests/harness/gpsd.py):
the RAV4 u-blox fixes come through with their values and times; gpsd killed and restarted
mid-drive, the source reconnects and fixes keep coming."""

from __future__ import annotations

import math
import queue
import time
from pathlib import Path

import pytest

from navd.gnss.gpsd import SIGMA_PER_95_1D, SIGMA_PER_95_2D, GpsdSource, parse_iso_time, tpv_to_fix
from navd.gnss.nmea import parse_file

REPO = Path(__file__).resolve().parents[1]
RAV4_NMEA = REPO.parent / "shared" / "data" / "comma2k19-rav4" / "gnss_ublox.nmea"
needs_rav4 = pytest.mark.shared_data  # skipped without the data, except in CI (fails)


def _gpsfake():
    from harness.gpsd import GpsFake, free_port  # tests/ is on sys.path (conftest)

    return GpsFake, free_port


def drain(q: queue.Queue, until, timeout: float) -> list:
    out, deadline = [], time.monotonic() + timeout
    while not until(out) and time.monotonic() < deadline:
        try:
            out.append(q.get(timeout=0.05))
        except queue.Empty:
            pass
    return out


def wait_for(pred, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


@pytest.mark.gpsd
@pytest.mark.slow
@needs_rav4
def test_rav4_fixes_through_gpsd_equal_the_nmea():
    GpsFake, _ = _gpsfake()
    truth, _ = parse_file(RAV4_NMEA)
    by_t = {round(f.t, 3): f for f in truth}
    q: queue.Queue = queue.Queue()
    with GpsFake(RAV4_NMEA, cycle=0.002) as gf:
        src = GpsdSource(gf.host, gf.port, q).start()
        try:
            fixes = drain(q, lambda out: out and out[-1].t >= truth[-1].t - 1e-6, 30.0)
            assert src.state == "fix" and src.gpsd_version
        finally:
            src.stop()
    fixes = [f for f in fixes if f.mode >= 2]
    # gpsd reports one TPV per epoch; allow it to miss a handful at the very start
    assert len(fixes) >= len(truth) - 3
    matched = 0
    for f in fixes:
        ref = by_t.get(round(f.t, 3))
        assert ref is not None, f"gpsd time {f.t} is no NMEA epoch"
        # gpsd takes the date from RMC: the times are the sentences' UTC on 2018-08-02
        assert f.t == pytest.approx(ref.t, abs=1e-6)
        assert f.lat == pytest.approx(ref.lat, abs=1e-7) and f.lon == pytest.approx(ref.lon, abs=1e-7)
        assert f.alt == pytest.approx(ref.alt, abs=1e-3)  # gpsd's altMSL is GGA's altitude
        assert f.speed == pytest.approx(ref.speed, abs=1e-3)  # gpsd rounds to 1 mm/s
        assert f.course == pytest.approx(ref.course, abs=1e-5)
        assert f.std_east == 2.5 and f.extra["std_from"] == "default"  # no DOPs in this file
        matched += 1
    assert matched == len(fixes)


@pytest.mark.gpsd
@pytest.mark.slow
@needs_rav4
def test_gpsd_killed_and_restarted_source_reconnects():
    GpsFake, free_port = _gpsfake()
    port = free_port()
    q: queue.Queue = queue.Queue()
    src = GpsdSource("127.0.0.1", port, q, reconnect_min_s=0.05, reconnect_max_s=0.5, lost_after_s=1.0)
    try:
        with GpsFake(RAV4_NMEA, cycle=0.01, port=port):
            src.start()
            first = drain(q, lambda out: len(out) >= 20, 15.0)
            assert len(first) >= 20 and src.state == "fix"
        # gpsd is gone (process group killed): the source notices and says so
        assert wait_for(lambda: src.state == "lost", 3.0), src.state
        time.sleep(0.5)  # a few refused reconnects, with back-off
        refused = src.counters["connect_failures"]
        assert 1 <= refused <= 15
        with GpsFake(RAV4_NMEA, cycle=0.01, port=port):
            second = drain(q, lambda out: len(out) >= 20, 15.0)
            assert len(second) >= 20 and src.state == "fix"
        assert src.counters["connects"] == 2 and src.counters["disconnects"] >= 1
        # the replay starts over: the second session's fixes are the log's first epochs again
        assert second[0].t == pytest.approx(first[0].t, abs=0.5)
        assert all(math.isfinite(f.lat) for f in first + second)
    finally:
        t0 = time.monotonic()
        src.stop()
        assert time.monotonic() - t0 < 0.5


def test_no_gpsd_backs_off_and_stops_promptly():
    from harness.gpsd import free_port

    q: queue.Queue = queue.Queue()
    src = GpsdSource("127.0.0.1", free_port(), q, reconnect_min_s=0.05, reconnect_max_s=0.2).start()
    time.sleep(1.0)
    assert src.state == "connecting"
    n = src.counters["connect_failures"]
    assert 3 <= n <= 10  # 0.05, 0.1, 0.2, 0.2, ... : back-off, no spinning
    t0 = time.monotonic()
    src.stop()
    assert time.monotonic() - t0 < 0.5 and src.state == "stopped"
    assert q.empty() and "refused" in (src.last_error or "").lower()


def test_tpv_fields_absent_mean_unknown():
    tpv = {"class": "TPV", "mode": 3, "time": "2018-08-02T16:14:48.290Z", "lat": 37.5, "lon": -122.25,
           "altMSL": 33.4, "epx": 3.92, "epy": 1.96, "eph": 10.0, "speed": 7.8, "track": 90.0,
           "eps": 0.98, "epd": 19.6}
    f = tpv_to_fix(tpv, t_arrival=1.0, stamp_latency_s=0.1)
    assert f.t == pytest.approx(1533226488.29 - 0.1, abs=1e-6)
    assert f.std_east == pytest.approx(3.92 * SIGMA_PER_95_1D) and f.std_north == pytest.approx(1.0, rel=1e-4)
    assert f.std_speed == pytest.approx(0.5, rel=1e-4)
    assert f.std_course == pytest.approx(math.radians(10.0), rel=1e-4)
    assert f.course == pytest.approx(0.0, abs=1e-12)
    g = tpv_to_fix({"class": "TPV", "mode": 2, "time": "2018-08-02T16:14:48Z", "lat": 1.0, "lon": 2.0,
                    "eph": 2.447747}, t_arrival=1.0)
    assert g.std_east == pytest.approx(1.0, rel=1e-6) and g.mode == 2
    assert math.isnan(g.alt) and math.isnan(g.speed) and math.isnan(g.course) and math.isnan(g.std_speed)
    assert g.std_east == pytest.approx(2.447747 * SIGMA_PER_95_2D)
    h = tpv_to_fix({"class": "TPV", "mode": 1, "time": "2018-08-02T16:14:48Z"}, t_arrival=1.0)
    assert h.mode == 1 and math.isnan(h.lat)
    assert tpv_to_fix({"class": "TPV", "mode": 1}, t_arrival=1.0) is None
    assert parse_iso_time("2000-01-01T00:00:00.5Z") == 946684800.5


def test_gst_accuracy_and_one_fix_per_epoch():
    """gpsd's report stream as gpsd 3.22 sends it after a gap (seen inside UML): a GST with the
    receiver's 1-sigma errors, then for one epoch a GGA-only TPV (no track, a speed differenced
    from positions) followed by the complete TPV. navd takes the GST accuracy (not gpsd's DOP-based
    eph) and emits one fix for the epoch, the complete one."""
    import queue as _q

    from navd.gnss.gpsd import GpsdSource

    q: _q.Queue = _q.Queue()
    src = GpsdSource("127.0.0.1", 1, q)
    lines = [
        b'{"class":"GST","time":"2026-06-01T12:00:05.000Z","rms":1.9,"lat":1.39,"lon":1.21,"alt":2.0}',
        b'{"class":"TPV","mode":3,"time":"2026-06-01T12:00:05.100Z","lat":51.75,"lon":-1.25,"eph":14.1,"speed":19.4}',
        b'{"class":"TPV","mode":3,"time":"2026-06-01T12:00:05.100Z","lat":51.75,"lon":-1.25,"eph":14.1,'
        b'"speed":15.02,"track":90.0}',
    ]
    for ln in lines:
        src._handle(ln, 1780315205.2)
    src._flush_held(1780315205.2)
    fixes = []
    while not q.empty():
        fixes.append(q.get())
    assert len(fixes) == 1
    f = fixes[0]
    assert f.speed == pytest.approx(15.02) and f.course == pytest.approx(0.0, abs=1e-12)  # 90 deg = east
    assert (f.std_east, f.std_north) == (pytest.approx(1.21), pytest.approx(1.39))
    assert f.extra["std_from"] == "gst"
    assert src.counters["tpv_merged"] == 1
    # an epoch that is never completed goes out after HOLD_S, without gpsd's differenced speed
    src._handle(b'{"class":"TPV","mode":3,"time":"2026-06-01T12:00:05.200Z","lat":51.75,"lon":-1.25,"speed":18.0}',
                1780315205.3)
    src._flush_held(1780315205.3 + 0.05)
    assert q.empty()
    src._flush_held(1780315205.3 + 0.25)
    g = q.get_nowait()
    assert math.isnan(g.speed) and g.t == pytest.approx(f.t + 0.1)
