"""navd.gnss.can.CanFixDecoder on frames encoded with a DBC written here."""

from __future__ import annotations

import math

import can
import cantools
import pytest

from navd.config import GnssCanConfig
from navd.errors import DbcError
from navd.gnss.can import CanFixDecoder

DBC = """VERSION ""

BU_: GNSS NAVD

BO_ 1568 GNSS_POSITION: 8 GNSS
 SG_ LATITUDE : 0|32@1- (1e-07,0) [-90|90] "deg" NAVD
 SG_ LONGITUDE : 32|32@1- (1e-07,0) [-180|180] "deg" NAVD

BO_ 1569 GNSS_QUALITY: 8 GNSS
 SG_ ACCURACY : 0|16@1+ (0.01,0) [0|655.35] "m" NAVD
 SG_ SPEED : 16|16@1+ (0.01,0) [0|655.35] "m/s" NAVD
 SG_ TRACK : 32|16@1+ (0.01,0) [0|359.99] "deg" NAVD
 SG_ FIX_VALID : 48|1@1+ (1,0) [0|1] "" NAVD

BO_ 1570 GNSS_ALL: 8 GNSS
 SG_ LAT : 0|28@1- (1e-06,0) [-90|90] "deg" NAVD
 SG_ LON : 28|29@1- (1e-06,0) [-180|180] "deg" NAVD
 SG_ ACC : 57|6@1+ (0.5,0) [0|31.5] "m" NAVD
 SG_ VALID : 63|1@1+ (1,0) [0|1] "" NAVD
"""


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    p = tmp_path_factory.mktemp("dbc") / "gnss.dbc"
    p.write_text(DBC)
    return cantools.database.load_file(str(p)), p


def test_lat_lon_accuracy_round_trip(db):
    database, path = db
    dec = CanFixDecoder(GnssCanConfig(message="GNSS_ALL", lat="LAT", lon="LON", accuracy="ACC", period=0.1), path,
                        valid="VALID", latency_s=0.05)
    assert dec.frame_id == 1570
    m = database.get_message_by_name("GNSS_ALL")
    data = m.encode({"LAT": 37.721000, "LON": -122.472299, "ACC": 1.5, "VALID": 1})
    fix = dec.feed(can.Message(arbitration_id=1570, data=data, is_extended_id=False, timestamp=1000.25))
    assert fix is not None
    assert fix.lat == pytest.approx(37.721000, abs=1e-6) and fix.lon == pytest.approx(-122.472299, abs=1e-6)
    assert fix.std_east == fix.std_north == pytest.approx(1.5)
    assert fix.t == pytest.approx(1000.20) and fix.extra["t_arrival"] == 1000.25
    assert fix.mode == 2 and fix.source == "can:GNSS_ALL"
    # VALID = 0: a no-fix report
    nofix = dec.feed(can.Message(arbitration_id=1570, data=m.encode({"LAT": 0, "LON": 0, "ACC": 0, "VALID": 0}),
                                 timestamp=1000.35))
    assert nofix.mode == 1 and nofix.std_east == 2.5  # accuracy 0: the default
    assert dec.counts == {"frames": 2, "fixes": 2, "no-fix": 1}


def test_by_frame_id_and_bad_frames(db):
    database, _ = db
    dec = CanFixDecoder(GnssCanConfig(message=1568, lat="LATITUDE", lon="LONGITUDE"), database)
    data = database.get_message_by_frame_id(1568).encode({"LATITUDE": -33.8600001, "LONGITUDE": 151.2100001})
    fix = dec.feed(can.Message(arbitration_id=1568, data=data, timestamp=5.0))
    assert fix.lat == pytest.approx(-33.8600001, abs=1e-7) and fix.lon == pytest.approx(151.2100001, abs=1e-7)
    assert math.isnan(fix.speed) and fix.extra["std_from"] == "default"
    assert dec.feed(can.Message(arbitration_id=1568, data=b"\x01\x02", timestamp=5.1)) is None  # short
    assert dec.feed(can.Message(arbitration_id=0x25, data=bytes(8), timestamp=5.2)) is None
    assert dec.counts["decode_error"] == 1 and dec.counts["other-id"] == 1


@pytest.mark.parametrize(
    "config, match",
    [(GnssCanConfig(message="NOPE", lat="LAT", lon="LON"), "NOPE"),
     (GnssCanConfig(message="GNSS_ALL", lat="LAT", lon="LONGITUDE"), "car.gnss_can.lon"),
     # built in code, not by the loader (which requires lon)
     (GnssCanConfig(message="GNSS_ALL", lat="LAT", lon=None), "car.gnss_can.lon: missing")],
)
def test_mapping_errors_name_the_key(db, config, match):
    with pytest.raises(DbcError, match=match):
        CanFixDecoder(config, db[0])
