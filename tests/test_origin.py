"""navd.app.origin: configured origin first, else the persisted one; atomic and robust."""

from __future__ import annotations

import json

import pytest

from navd.config import GnssConfig, GnssSourceConfig, OriginConfig
from navd.errors import ConfigError
from navd.estimator.geo import LocalFrame
from navd.gnss.factory import make_sources
from navd.app.origin import ORIGIN_FILE, load_origin, resolve_origin, save_origin


def test_persist_and_resolve(tmp_path):
    assert resolve_origin(None, tmp_path) is None
    f = LocalFrame(37.720997667, -122.472305333, 33.4)
    p = save_origin(tmp_path / "state", f)
    assert json.loads(p.read_text()) == {"lat0": 37.720997667, "lon0": -122.472305333, "alt0": 33.4}
    g = resolve_origin(None, tmp_path / "state")
    assert (g.lat0, g.lon0, g.alt0) == (f.lat0, f.lon0, f.alt0)
    # the same point lands on the same x/y after a "restart"
    assert g.to_enu(37.7215, -122.4720) == pytest.approx(f.to_enu(37.7215, -122.4720), abs=1e-9)
    # configuration wins over the state directory
    h = resolve_origin(OriginConfig(lat=1.0, lon=2.0), tmp_path / "state")
    assert (h.lat0, h.lon0, h.alt0) == (1.0, 2.0, 0.0)
    assert not list((tmp_path / "state").glob("*.tmp"))


def test_corrupt_file_is_ignored_and_bad_config_named(tmp_path):
    (tmp_path / ORIGIN_FILE).write_text("{not json")
    assert load_origin(tmp_path) is None
    (tmp_path / ORIGIN_FILE).write_text('{"lat0": 95, "lon0": 0}')
    assert load_origin(tmp_path) is None
    with pytest.raises(ConfigError, match="gnss.origin"):
        resolve_origin(OriginConfig(lat="north", lon=2.0), tmp_path)  # built in code: the loader would refuse it


def test_make_sources_from_config(tmp_path):
    import queue

    cfg = GnssConfig(sources=(GnssSourceConfig(type="gpsd", host="127.0.0.1", port=2947),
                              GnssSourceConfig(type="nmea", device=str(tmp_path / "tty"), baudrate=38400),
                              GnssSourceConfig(type="can")),
                     latency_s=0.1, uere_m=4.0)
    srcs = make_sources(cfg, queue.Queue(), stamp_latency_s=0.1)
    assert [type(s).__name__ for s in srcs] == ["GpsdSource", "NmeaStreamSource"]
    assert srcs[0].stamp_latency_s == 0.1 and srcs[1].parser.stamp_latency_s == 0.1
    # the transport latency (gnss.latency_s) is not a stamping latency: not applied to the fix
    assert make_sources(cfg, queue.Queue())[0].stamp_latency_s == 0.0
    assert srcs[1].baudrate == 38400 and srcs[1].parser.uere_m == 4.0
    with pytest.raises(ConfigError, match=r"gnss.sources\[0\].type"):
        make_sources(GnssConfig(sources=(GnssSourceConfig(type="ublox"),)), queue.Queue())
    with pytest.raises(ConfigError, match=r"gnss.sources\[0\]"):
        make_sources(GnssConfig(sources=(GnssSourceConfig(type="nmea"),)), queue.Queue())
