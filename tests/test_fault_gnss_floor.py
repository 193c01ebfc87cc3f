"""The floor of the accuracy a receiver may claim (issue 24, section 5): each source's
``min_std_m``, applied by ``FixSanity.floor`` to every fix the pipeline takes, whatever its source."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import pytest
import yaml

from navd import cli
from navd.config import GnssConfig, GnssSourceConfig, load_config
from navd.errors import ConfigError
from navd.gnss.sanity import DEFAULT_MIN_STD_M, FixSanity
from navd.estimator.inputs import GnssFix

REPO = Path(__file__).resolve().parents[1]
RAV4_YAML = REPO / "config" / "examples" / "toyota-rav4.yaml"


def fix(std_e: float, std_n: float | None = None, source: str = "nmea", t: float = 10.0) -> GnssFix:
    return GnssFix(t=t, lat=37.72, lon=-122.47, std_east=std_e, std_north=std_e if std_n is None else std_n,
                   mode=3, source=source)


def config(tmp_path: Path, sources: list[dict]) -> Path:
    doc = yaml.safe_load(RAV4_YAML.read_text())
    doc["car"]["dbc"] = str(REPO / "dbc" / "toyota_nodsu_pt_generated.dbc")
    doc["gnss"] = {"sources": sources}
    p = tmp_path / "navd.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


def test_a_claim_below_the_floor_is_raised_to_it_per_source(tmp_path):
    cfg = load_config(config(tmp_path, [{"type": "gpsd", "min_std_m": 0.02},
                                        {"type": "nmea", "path": "x.nmea"}]))
    s = FixSanity(cfg.gnss)
    assert cfg.gnss.sources[1].min_std_m == DEFAULT_MIN_STD_M == 0.5
    # the NMEA receiver claims 1e-300 m (a GST std) and 0.0001 * 3 / sqrt(2) m (an HDOP)
    for claim in (1e-300, 0.0001 * 3.0 / math.sqrt(2.0)):
        f = s.floor(fix(claim, source="nmea:x.nmea"))
        assert (f.std_east, f.std_north) == (0.5, 0.5)
        assert (f.t, f.lat, f.lon, f.source) == (10.0, 37.72, -122.47, "nmea:x.nmea")
    # each axis on its own; the RTK gpsd source keeps its centimetres
    f = s.floor(fix(0.1, 3.0))
    assert (f.std_east, f.std_north) == (0.5, 3.0)
    f = s.floor(fix(1e-9, source="gpsd:/dev/ttyACM0"))
    assert (f.std_east, f.std_north) == (0.02, 0.02)
    assert s.floor(fix(0.03, source="gpsd:/dev/ttyACM0")).std_east == 0.03
    # a fix of no configured source type (fixes on CAN here) gets the lowest configured floor
    assert s.floor(fix(1e-6, source="can:GNSS_POS")).std_east == 0.02
    assert s.floored == 5
    # an honest claim passes as the same object: a clean drive's numbers do not move
    honest = fix(1.39)
    assert s.floor(honest) is honest
    # no claim, or an impossible one, is not floored: the checks reject it
    for bad in (0.0, -1.0, math.nan):
        g = fix(bad, t=20.0)
        assert s.floor(g) is g
        assert s.check(g) == "accuracy"
    assert s.floored == 5


def test_fixes_on_can_are_floored_with_the_can_source(tmp_path):
    s = FixSanity(GnssConfig(sources=(GnssSourceConfig(type="can", min_std_m=1.0), GnssSourceConfig(type="gpsd"))))
    assert s.floor(fix(0.2, source="can")).std_east == 1.0
    assert s.floor(fix(0.2, source="gpsd:x")).std_east == 0.5
    # without any source configured, the documented default
    assert FixSanity().floor(fix(1e-300, source="gnss")).std_north == DEFAULT_MIN_STD_M


@pytest.mark.parametrize("value", [0.0, -0.5, 0.0001, 1000.0, ".inf"])
def test_a_floor_out_of_range_is_a_config_error(tmp_path, value, capsys):
    p = config(tmp_path, [{"type": "gpsd"}])
    p.write_text(p.read_text().replace("type: gpsd", f"type: gpsd\n    min_std_m: {value}"))
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    assert exc.value.key == "gnss.sources[0].min_std_m"
    assert "[0.001, 100] m" in exc.value.reason
    assert cli.main(["check-config", str(p)]) == 78
    assert capsys.readouterr().err == f"error: {exc.value}\n"


def test_the_floor_is_documented_in_the_sample_config():
    doc = (REPO / "config" / "navd.yaml").read_text()
    line = next(ln for ln in doc.splitlines() if ln.strip().startswith("min_std_m:"))
    assert "m per axis" in line and "default 0.5" in doc[doc.index(line):doc.index(line) + 300]
    cfg = copy.deepcopy(yaml.safe_load(doc))
    assert cfg["gnss"]["sources"][0]["min_std_m"] == DEFAULT_MIN_STD_M


@pytest.mark.parametrize("source", ["nmea", "gpsd:/dev/ttyACM0", "can:GNSS_POS", "can"])
def test_the_pipeline_floors_every_fix_before_the_filter(source):
    """Whatever a fix's source, the pipeline hands the estimator the floored fix: the first fix
    sets the position with its std (plus the 0.8 m lever arm of the reference car's antenna),
    0.5 + 0.8 m here, not the 1e-300 + 0.8 m claimed; the fix's own object is left as given."""
    from navd.analysis.evaluate import reference_config
    from navd.app.pipeline import Pipeline

    pipe = Pipeline(reference_config(), gnss_expected=True)
    claimed = GnssFix(t=100.0, lat=51.752, lon=-1.2577, std_east=1e-300, std_north=1e-300, mode=3, source=source)
    pipe.on_fix(claimed)
    est = pipe.estimator
    assert est.ctl.pos_init
    assert math.sqrt(est.ekf.P[0, 0]) == pytest.approx(0.5 + 0.8)
    assert math.sqrt(est.ekf.P[1, 1]) == pytest.approx(0.5 + 0.8)
    assert claimed.std_east == 1e-300 and pipe.sanity.floored == 1
