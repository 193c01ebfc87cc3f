"""The Foxglove schemas navd logs with are the published ones, and navd's messages obey them.

The three files are Foxglove's own (foxglove-sdk ``schemas/jsonschema``, release 3.2.6): their
SHA-256 is pinned here, so an edit shows. Messages written by ``NavLog`` (fixes with and without
a covariance, the estimate on the map, the pose, the events of an alert) validate; wrong ones
are refused, so the validation is not vacuous.
"""

from __future__ import annotations

import hashlib
import json
import math

import jsonschema
import pytest
from mcap.reader import make_reader

from navd.estimator.inputs import GnssFix
from navd.log import NavLog, load_schema
from navd.log.records import SCHEMA_DIR

#: sha256 of the official files (foxglove/foxglove-sdk, schemas/jsonschema/<name>.json)
PUBLISHED = {
    "foxglove.LocationFix": "06a184d3df0d339b559ed23c0a93869fa98b023f22f4b7a92adbe55c3ca86c38",
    "foxglove.Log": "9602ec5df10d88c9da8b73b1979f9eeaa32802de744ba1f7887dfc3a09b4d932",
    "foxglove.PoseInFrame": "9d74aeca46361e91f416f7acf145791d63c197e642518c797c838c5581895a5c",
}
T0 = 1_780_315_200.0


@pytest.mark.parametrize("name", sorted(PUBLISHED))
def test_schema_file_is_the_published_one(name):
    data = (SCHEMA_DIR / f"{name}.json").read_bytes()
    assert hashlib.sha256(data).hexdigest() == PUBLISHED[name]
    assert json.loads(data)["title"] == name


def test_location_fix_fields_as_published():
    loc = load_schema("foxglove.LocationFix")
    assert list(loc["properties"]) == ["timestamp", "frame_id", "latitude", "longitude", "altitude",
                                       "position_covariance", "position_covariance_type", "heading",
                                       "velocity", "color", "metadata"]
    # heading and velocity (added in foxglove-sdk 3.2.6) and metadata are optional
    assert "metadata" not in loc["required"] and "heading" not in loc["required"]


def _messages(tmp_path):
    path = tmp_path / "fox.mcap"
    log = NavLog(path, config_files={"config.yaml": b"a: 1\n"})
    log.gnss_fix(GnssFix(t=T0, lat=51.75, lon=-1.25, alt=60.0, std_east=1.5, std_north=2.0, speed=10.0,
                         course=0.3, heading=0.25, mode=3, source="nmea"), raw="$GPGGA")
    # a 2D fix without accuracy: covariance type UNKNOWN, altitude 0
    log.gnss_fix(GnssFix(t=T0 + 0.1, lat=51.75, lon=-1.25, alt=math.nan, std_east=math.nan, std_north=math.nan,
                         mode=2, source="gpsd"))
    st = {"t": T0 + 0.2, "x": 1.0, "y": 2.0, "lat": 51.75001, "lon": -1.25001, "heading": 3.0, "course": 3.0,
          "speed": 10.0, "yaw_rate": 0.0, "R": 0.31, "C_af": 1e5, "C_ar": 1e5, "F_yf": 0.0, "F_yr": 0.0,
          "alpha_f": 0.0, "alpha_r": 0.0, "std_x": 1.0, "std_y": 1.5, "std_heading": 0.1, "cov_xy": 0.2}
    log.state(st)
    log.alert(T0 + 0.3, "SKID", True, 3, "R/nominal 1.4")
    log.alert(T0 + 0.9, "SKID", False, 0)
    log.event(T0 + 1.0, "warning", "reset")
    log.close()
    out = []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if schema.name.startswith("foxglove."):
                out.append((schema.name, channel.topic, json.loads(message.data)))
    return out


def test_navlog_messages_validate(tmp_path):
    msgs = _messages(tmp_path)
    validators = {n: jsonschema.Draft7Validator(load_schema(n)) for n in PUBLISHED}
    by_topic: dict[str, int] = {}
    for name, topic, m in msgs:
        validators[name].validate(m)
        by_topic[topic] = by_topic.get(topic, 0) + 1
    assert by_topic == {"/gnss/fix": 2, "/nav/fix": 1, "/nav/pose": 1, "/nav/events": 3}
    fixes = [m for _, t, m in msgs if t == "/gnss/fix"]
    assert [f["position_covariance_type"] for f in fixes] == [2, 0]
    assert fixes[0]["position_covariance"][0] == pytest.approx(1.5**2)
    est = next(m for _, t, m in msgs if t == "/nav/fix")
    assert est["position_covariance_type"] == 3 and est["position_covariance"][1] == pytest.approx(0.2)
    pose = next(m for _, t, m in msgs if t == "/nav/pose")
    q = pose["pose"]["orientation"]
    assert 2 * math.atan2(q["z"], q["w"]) == pytest.approx(3.0)
    levels = [m["level"] for _, t, m in msgs if t == "/nav/events"]
    assert levels == [3, 0, 3]  # the SKID level 3 is foxglove WARNING(3); "warning" -> 3


@pytest.mark.parametrize("name,bad,n_errors", [
    ("foxglove.LocationFix", {"timestamp": {"sec": 1, "nsec": 2_000_000_000}, "frame_id": "enu", "latitude": 1.0,
                              "longitude": 2.0, "altitude": 0.0, "position_covariance": [0.0] * 8,
                              "position_covariance_type": 7}, 3),
    ("foxglove.PoseInFrame", {"timestamp": {"sec": 1, "nsec": 0}, "frame_id": "enu",
                              "pose": {"position": {"x": 0, "y": 0}, "orientation": {"x": 0, "y": 0, "z": 0}}}, 2),
    ("foxglove.Log", {"timestamp": {"sec": -1, "nsec": 0}, "level": 6, "message": "m", "name": "n", "file": "",
                      "line": -2}, 3),
])
def test_wrong_messages_are_refused(name, bad, n_errors):
    assert len(list(jsonschema.Draft7Validator(load_schema(name)).iter_errors(bad))) == n_errors
