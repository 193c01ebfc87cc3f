"""GNSS fixes carried on the car's CAN bus (``car.gnss_can``), decoded by ``CarDecoder`` beside
the steering and wheel speeds, on frames encoded with a DBC written here."""

from __future__ import annotations

import math

import can
import cantools
import pytest

from navd.config import Config
from navd.errors import ConfigError, DbcError
from navd.estimator.inputs import GnssFix
from navd.app.pipeline import Pipeline
from navd.io.can.decoder import CarDecoder

DBC = """VERSION ""

BU_: CAR GNSS NAVD

BO_ 256 STEERING: 8 CAR
 SG_ STEER_ANGLE : 7|16@0- (0.1,0) [-780|780] "deg" NAVD

BO_ 257 WHEEL_SPEEDS: 6 CAR
 SG_ WS_FL : 0|12@1+ (0.05,0) [0|200] "km/h" NAVD
 SG_ WS_FR : 12|12@1+ (0.05,0) [0|200] "km/h" NAVD

BO_ 1568 GNSS_POSITION: 8 GNSS
 SG_ LATITUDE : 0|32@1- (1e-07,0) [-90|90] "deg" NAVD
 SG_ LONGITUDE : 32|32@1- (1e-07,0) [-180|180] "deg" NAVD

BO_ 1570 GNSS_ALL: 8 GNSS
 SG_ LAT : 0|28@1- (1e-06,0) [-90|90] "deg" NAVD
 SG_ LON : 28|29@1- (1e-06,0) [-180|180] "deg" NAVD
 SG_ ACC : 57|6@1+ (0.5,0) [0|31.5] "m" NAVD
 SG_ VALID : 63|1@1+ (1,0) [0|1] "" NAVD
"""


@pytest.fixture(scope="module")
def dbc(tmp_path_factory):
    p = tmp_path_factory.mktemp("dbc") / "gnss.dbc"
    p.write_text(DBC)
    return cantools.database.load_file(str(p)), p


def car_with(path, gnss_can: dict) -> dict:
    return {
        "name": "gnss on can", "dbc": str(path),
        "steering": {"message": "STEERING", "signal": "STEER_ANGLE", "ratio": 15.0},
        "wheel_speeds": {"message": "WHEEL_SPEEDS", "signals": {"fl": "WS_FL", "fr": "WS_FR"},
                         "unit": "km/h", "nominal_radius": 0.3},
        "geometry": {"a": 1.2, "b": 1.4, "mass": 1400},
        "gnss_can": gnss_can,
    }


def test_lat_lon_accuracy_round_trip(dbc):
    database, path = dbc
    dec = CarDecoder(Config.default(car=car_with(path, {"message": "GNSS_ALL", "lat": "LAT", "lon": "LON",
                                                        "accuracy": "ACC", "period": 0.1})).car)
    assert dec.frame_ids["gnss_can"] == 1570
    m = database.get_message_by_name("GNSS_ALL")
    data = m.encode({"LAT": 37.721000, "LON": -122.472299, "ACC": 1.5, "VALID": 1})
    fix = dec.feed(can.Message(arbitration_id=1570, data=data, is_extended_id=False, timestamp=1000.25))
    assert isinstance(fix, GnssFix)
    assert fix.lat == pytest.approx(37.721000, abs=1e-6) and fix.lon == pytest.approx(-122.472299, abs=1e-6)
    assert fix.std_east == fix.std_north == pytest.approx(1.5)
    assert fix.t == 1000.25 and fix.mode == 2 and fix.source == "can"


def test_by_frame_id_and_bad_frames(dbc):
    database, path = dbc
    dec = CarDecoder(Config.default(car=car_with(path, {"message": 1568, "lat": "LATITUDE",
                                                        "lon": "LONGITUDE"})).car)
    data = database.get_message_by_frame_id(1568).encode({"LATITUDE": -33.8600001, "LONGITUDE": 151.2100001})
    fix = dec.feed(can.Message(arbitration_id=1568, data=data, is_extended_id=False, timestamp=5.0))
    assert fix.lat == pytest.approx(-33.8600001, abs=1e-7) and fix.lon == pytest.approx(151.2100001, abs=1e-7)
    # no accuracy signal: the default std (2.5 m, gnss.default_std_m's default), as NMEA without one
    assert fix.std_east == fix.std_north == 2.5 and math.isnan(fix.speed)
    assert dec.feed(can.Message(arbitration_id=1568, data=b"\x01\x02", is_extended_id=False, timestamp=5.1)) is None  # short
    assert dec.feed(can.Message(arbitration_id=0x25, data=bytes(8), is_extended_id=False, timestamp=5.2)) is None
    assert dec.counts["GNSS_POSITION"]["length"] == 1 and dec.ignored == 1


def test_no_or_zero_accuracy_is_the_configured_default_and_the_pipeline_uses_the_fixes(dbc):
    """Without an accuracy signal, or with one that says 0 (receivers' "unknown"), a fix gets
    ``gnss.default_std_m``: used, not rejected as a fix without accuracy (0 was taken as the std,
    and every such fix rejected)."""
    database, path = dbc
    car = car_with(path, {"message": "GNSS_ALL", "lat": "LAT", "lon": "LON", "accuracy": "ACC"})
    cfg = Config.default(car=car, gnss={"default_std_m": 4.0, "sources": [{"type": "can"}]})
    pipe = Pipeline(cfg)
    m = database.get_message_by_name("GNSS_ALL")
    for k in range(20):
        data = m.encode({"LAT": 48.0 + 1e-5 * k, "LON": 11.0, "ACC": 0, "VALID": 1})
        pipe.on_frame(can.Message(arbitration_id=1570, data=data, is_extended_id=False, timestamp=100.0 + 0.1 * k))
    assert pipe.fixes_rejected == 0 and pipe.sanity.accepted == 20
    assert pipe.decoder.feed(can.Message(arbitration_id=1570, data=data, is_extended_id=False,
                                         timestamp=103.0)).std_east == 4.0


@pytest.mark.parametrize(
    "gnss_can, match",
    [({"message": "GNSS_ALL", "lat": "LAT", "lon": "LON", "accuracy": "HDOP"}, "car.gnss_can.accuracy: unknown"),
     ({"message": "NOPE", "lat": "LAT", "lon": "LON"}, "NOPE"),
     ({"message": "GNSS_ALL", "lat": "LAT", "lon": "LONGITUDE"}, "car.gnss_can.lon"),
     ({"message": "GNSS_ALL", "lat": "LAT"}, "car.gnss_can.lon: required key missing")],
)
def test_mapping_errors_name_the_key(dbc, gnss_can, match):
    with pytest.raises((ConfigError, DbcError), match=match):
        Config.default(car=car_with(dbc[1], gnss_can))
