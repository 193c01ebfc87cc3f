"""navd.gnss.nmea: epochs, times, accuracy and bad input, on hand-made sentences and on the
real RAV4 u-blox recording."""

from __future__ import annotations

import calendar
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navd.gnss.sentences import nmea_checksum
from navd.estimator.geo import LocalFrame
from navd.gnss.nmea import NmeaParser, parse_file
from navd.gnss.sentences import KNOT

REPO = Path(__file__).resolve().parents[1]
RAV4_NMEA = REPO.parent / "shared" / "data" / "comma2k19-rav4" / "gnss_ublox.nmea"
DAY = calendar.timegm((2018, 8, 2, 0, 0, 0))  # 020818


def s(body: str) -> str:
    """A sentence with its checksum."""
    return f"${body}*{nmea_checksum(body):02X}\r\n"


def gga(tod="161448.29", lat="3743.25986,N", lon="12228.33832,W", q="1", hdop="", alt="33.4", talker="GP"):
    return s(f"{talker}GGA,{tod},{lat},{lon},{q},08,{hdop},{alt},M,-25.0,M,,")


def rmc(tod="161448.29", status="A", lat="3743.25986,N", lon="12228.33832,W", kn="15.207", trk="2.14",
        date="020818", talker="GP"):
    return s(f"{talker}RMC,{tod},{status},{lat},{lon},{kn},{trk},{date},,,A")


needs_rav4 = pytest.mark.shared_data  # skipped without the data, except in CI (fails)


@needs_rav4
def test_rav4_every_epoch_one_fix():
    fixes, p = parse_file(RAV4_NMEA)
    lines = RAV4_NMEA.read_text().splitlines()
    assert len(fixes) == len(lines) // 2 == 579
    assert p.dropped == 0 and p.accepted == {"GGA": 579, "RMC": 579}
    f0 = fixes[0]
    # $GPGGA,161448.29,3743.25986,N,12228.33832,W ... $GPRMC ... 15.207 kn, 2.14 deg, 020818
    assert f0.t == pytest.approx(DAY + 16 * 3600 + 14 * 60 + 48.29, abs=1e-6)
    assert f0.lat == pytest.approx(37 + 43.25986 / 60, abs=1e-12)
    assert f0.lon == pytest.approx(-(122 + 28.33832 / 60), abs=1e-12)
    assert f0.alt == pytest.approx(33.4)
    assert f0.speed == pytest.approx(15.207 * 0.514444, rel=1e-5)
    assert f0.course == pytest.approx(math.radians(90 - 2.14), abs=1e-12)
    assert f0.mode == 3 and f0.std_east == f0.std_north == 2.5  # no HDOP in this file: default
    assert fixes[-1].t == pytest.approx(DAY + 16 * 3600 + 15 * 60 + 47.99, abs=1e-6)
    assert np.all(np.diff([f.t for f in fixes]) > 0.09)


@needs_rav4
def test_rav4_enu_steps_match_speed_times_dt():
    """Consecutive fixes in the local frame are as far apart as speed * dt says: checks the
    conversion, the knots and the times together (measured: ratio 1.00026, rms 0.012 m)."""
    fixes, _ = parse_file(RAV4_NMEA)
    frame = LocalFrame(fixes[0].lat, fixes[0].lon)
    e, n, _u = frame.to_enu(np.array([f.lat for f in fixes]), np.array([f.lon for f in fixes]))
    t = np.array([f.t for f in fixes])
    v = np.array([f.speed for f in fixes])
    c = np.array([f.course for f in fixes])
    d = np.hypot(np.diff(e), np.diff(n))
    vdt = 0.5 * (v[1:] + v[:-1]) * np.diff(t)
    assert d.sum() / vdt.sum() == pytest.approx(1.0, abs=2e-3)
    assert np.sqrt(np.mean((d - vdt) ** 2)) < 0.03  # m, per 0.1 s step
    # the direction of each step agrees with the course over ground
    step_dir = np.arctan2(np.diff(n), np.diff(e))
    dc = np.angle(np.exp(1j * (step_dir - 0.5 * (c[1:] + c[:-1]))))
    assert np.degrees(np.sqrt(np.mean(dc**2))) < 1.0


def test_stamp_latency_and_arrival_time():
    p = NmeaParser(stamp_latency_s=0.1)
    out = p.feed_line(gga(), 1000.5) + p.feed_line(rmc(), 1000.6) + p.flush()
    assert len(out) == 1
    f = out[0]
    assert f.t == pytest.approx(DAY + 58488.29 - 0.1, abs=1e-6)
    assert f.extra["t_arrival"] == 1000.6 and f.extra["t_arrival_first"] == 1000.5
    assert f.extra["utc"] == pytest.approx(DAY + 58488.29, abs=1e-6)


def test_full_epoch_combines_all_sentence_types():
    p = NmeaParser(uere_m=4.0, default_std_m=9.0)
    lines = [
        rmc(tod="120000.00", kn="10.0", trk="45.0"),
        s("GPVTG,44.0,T,,M,10.1,N,18.0,K,A"),
        gga(tod="120000.00", hdop="0.9"),
        s("GPGSA,A,3,01,02,03,04,05,06,,,,,,,1.8,1.2,1.4"),
        s("GNHDT,30.0,T"),
    ]
    out = []
    for ln in lines:
        out += p.feed_line(ln, 5.0)
    out += p.flush()
    assert len(out) == 1
    f = out[0]
    assert f.mode == 3
    assert f.std_east == f.std_north == pytest.approx(1.2 * 4.0 / math.sqrt(2))  # GSA HDOP wins
    assert f.speed == pytest.approx(18.0 / 3.6)  # VTG km/h is the finest speed field
    assert f.course == pytest.approx(math.radians(90 - 44.0))
    assert f.heading == pytest.approx(math.radians(90 - 30.0))
    assert f.extra["pdop"] == 1.8 and f.extra["vdop"] == 1.4 and f.extra["nsat"] == 8
    assert f.extra["sentences"] == ["GGA", "GSA", "HDT", "RMC", "VTG"]


def test_learned_epoch_emits_on_last_sentence():
    """After a few epochs the parser knows the set (GGA, RMC, HDT) and emits each fix as soon
    as its last sentence is in, without waiting for the next epoch."""
    p = NmeaParser()
    emitted_at = []
    for k in range(8):
        tod = f"1000{k:02d}.00"
        for j, ln in enumerate([gga(tod=tod), rmc(tod=tod), s(f"GPHDT,{10 + k}.0,T")]):
            for f in p.feed_line(ln, float(k)):
                emitted_at.append((k, j, f))
    # epochs 0..2 go out when the next epoch's GGA arrives (j == 0 of k+1); later ones on HDT
    assert [(k, j) for k, j, _ in emitted_at[:3]] == [(1, 0), (2, 0), (3, 0)]
    assert all(j == 2 for _, j, _f in emitted_at[3:]) and len(emitted_at) == 8
    for idx, (_, _, f) in enumerate(emitted_at):
        assert f.t == pytest.approx(DAY + 36000 + idx, abs=1e-6)
        assert f.heading == pytest.approx(math.radians(90 - (10 + idx)))  # its own epoch's HDT
    assert p.dropped == 0


def test_bad_lines_counted_dropped_never_raise():
    p = NmeaParser()
    good = gga(tod="010203.00")
    bad = [
        (good.replace("*", "*0").rstrip() + "0", "garbage"),
        (good[:-5] + "*00\r\n" if not good.endswith("*00\r\n") else good[:-5] + "*01\r\n", "checksum"),
        (good[:30], "truncated"),
        ("$GPGGA,01", "truncated"),
        ("hello world", "garbage"),
        (b"$GPGGA,\xff\xfe*00", "non-ascii"),
        ("$GPGGA,0102é*00", "non-ascii"),
        (s("XXGGA,010203.00,3743.0,N,12228.0,W,1,,,1,M,,M,,"), "talker"),
        (s("GPGGA,010203.00,37A3.0,N,12228.0,W,1,,,1,M,,M,,"), "malformed"),
        (s("GPGGA,010203.00,3763.0,N,12228.0,W,1,,,1,M,,M,,"), "malformed"),  # 63 minutes
        (s("GPGGA,256103.00,3743.0,N,12228.0,W,1,,,1,M,,M,,"), "malformed"),  # hour 25
        (s("GPRMC,010203.00,A,3743.0,N,12228.0,W,1.0,2.0,320818,,,A"), "malformed"),  # day 32
        (s("GPGGA,010203.00"), "malformed"),
        ("$GP\x00GA,1*00", "garbage"),
        ("$*00", "garbage"),  # an empty body: its checksum is 00 indeed
    ]
    for line, _ in bad:
        assert p.feed_line(line, 0.0) == []
    expected: dict[str, int] = {}
    for _, reason in bad:
        expected[reason] = expected.get(reason, 0) + 1
    assert dict(p.counts) == expected
    assert p.feed_line("", 0.0) == [] and p.feed_line("\r\n", 0.0) == []  # blank: not counted
    assert p.dropped == len(bad)
    # and the parser still works
    out = p.feed_line(good, 3700.0) + p.feed_line(rmc(tod="010203.00"), 3700.0) + p.flush()
    assert len(out) == 1 and out[0].lat == pytest.approx(37 + 43.25986 / 60)
    assert p.ignored == {}
    p.feed_line(s("GPGSV,3,1,11,03,03,111,00,04,15,270,00,06,01,010,00,13,06,292,00"), 0.0)
    assert p.ignored == {"GSV": 1} and p.dropped == len(bad)


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=120) | st.text(max_size=120))
def test_fuzz_never_raises(junk):
    p = NmeaParser()
    assert p.feed_line(junk, 0.0) == []  # nothing open: no line alone completes an epoch
    assert p.dropped + sum(p.ignored.values()) + sum(p.accepted.values()) <= 1
    p.feed_line(gga(), 0.0)
    p.feed_line(junk, 0.0)
    assert len(p.flush()) <= 1


@pytest.mark.parametrize("talker", ["GP", "GN", "GL", "GA", "BD"])
def test_talkers(talker):
    p = NmeaParser()
    out = p.feed_lines([gga(talker=talker), rmc(talker=talker)])
    assert len(out) == 1 and out[0].mode == 3


def test_hemispheres_signs():
    p = NmeaParser()
    out = p.feed_lines([gga(lat="3351.6000,S", lon="15112.6000,E"), rmc(lat="3351.6000,S", lon="15112.6000,E")])
    assert out[0].lat == pytest.approx(-33.86) and out[0].lon == pytest.approx(151.21)


def test_no_fix_epochs_carry_mode():
    p = NmeaParser()
    out = p.feed_lines([
        s("GPGGA,120000.00,,,,,0,00,99.99,,,,,,"),
        s("GPRMC,120000.00,V,,,,,,,020818,,,N"),
        s("GPGGA,120001.00,3743.0,N,12228.0,W,1,05,2.0,10.0,M,,M,,"),
        s("GPRMC,120001.00,V,3743.0,N,12228.0,W,0.0,,020818,,,N"),
    ])
    assert len(out) == 2
    assert out[0].mode <= 1 and math.isnan(out[0].lat)
    assert out[1].mode <= 1  # RMC says void even though GGA has a position
    assert out[1].std_east == pytest.approx(2.0 * 3.0 / math.sqrt(2))


def test_gga_only_date_from_arrival_across_midnight():
    """GGA has no date: the UTC day comes from the arrival time, nearest to it, so a fix
    stamped 23:59:59.9 that arrives at 00:00:00.05 belongs to the day before."""
    p = NmeaParser(expected={"GGA"})
    day = DAY + 86400
    f1 = p.feed_line(gga(tod="235959.90"), day + 0.05)
    f2 = p.feed_line(gga(tod="000000.00"), day + 0.15)
    assert len(f1) == len(f2) == 1
    assert f1[0].t == pytest.approx(day - 0.1, abs=1e-6)
    assert f2[0].t == pytest.approx(day, abs=1e-6)


def test_gga_only_after_rmc_rolls_the_date_over():
    p = NmeaParser(expected={"GGA"})
    # one RMC gives the date 02/08/18 (the arrival clock is nonsense on purpose: a replay)
    out = p.feed_lines([rmc(tod="235959.80"), gga(tod="235959.80")], t_arrival=7.0)
    out += p.feed_lines([gga(tod="235959.90"), gga(tod="000000.00"), gga(tod="000000.10")], t_arrival=7.0)
    t = [f.t for f in out]
    np.testing.assert_allclose(np.diff(t), 0.1, atol=1e-6)
    assert t[-1] == pytest.approx(DAY + 86400 + 0.1, abs=1e-6)


def test_knots_constant():
    assert KNOT == pytest.approx(0.514444, rel=1e-6)
