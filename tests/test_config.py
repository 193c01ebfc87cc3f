"""Config loading: typed sections, defaults, relative paths, hash, and each kind of error with
its message and exit status 78 from ``python -m navd check-config``."""

from __future__ import annotations

import copy
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from navd import cli
from navd.config import CarConfig, Config, GnssSourceConfig, OutputConfig, load_config
from navd.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
RAV4_YAML = REPO / "config" / "examples" / "toyota-rav4.yaml"
RAV4_DBC = REPO / "dbc" / "toyota_nodsu_pt_generated.dbc"


def rav4_car() -> dict:
    return yaml.safe_load(RAV4_YAML.read_text())["car"]


def write(tmp_path: Path, doc: dict, name: str = "navd.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


@pytest.fixture
def base(tmp_path: Path) -> dict:
    car = rav4_car()
    car["dbc"] = str(RAV4_DBC)
    return {"car": car}


def test_rav4_example_loads_with_defaults():
    cfg = load_config(RAV4_YAML)
    car = cfg.car
    assert isinstance(car, CarConfig) and car.dbc == RAV4_DBC.resolve()
    assert car.steering.extra_signals == ("STEER_FRACTION",) and car.steering.timeout_s == pytest.approx(0.12)
    assert car.wheel_speeds.unit == "km/h" and car.geometry.wheelbase == pytest.approx(2.66)
    assert cfg.can.channel == "can0" and cfg.can.bitrate is None and cfg.can.reconnect_max_s == 5.0
    assert cfg.gnss.sources == (GnssSourceConfig(type="gpsd"),) and cfg.gnss.uere_m == 3.0
    assert cfg.output.frame_ids["NAVD_POS_LOCAL"] == 0x6A0 and cfg.output.frame_ids["NAVD_STATUS"] == 0x6A8
    assert (cfg.output.state_hz, cfg.output.alerts_hz, cfg.output.status_hz) == (50.0, 10.0, 1.0)
    assert cfg.log.compression == "zstd" and cfg.state_dir == Path("/var/lib/navd")
    assert set(cfg.source_files) == {"config", "car_dbc", "output_dbc"}
    assert cfg.source_files["car_dbc"] == RAV4_DBC.read_bytes()
    assert cfg.source_files["config"] == RAV4_YAML.read_bytes()


def test_car_file_relative_paths_ints_for_floats_and_hash(tmp_path: Path, base: dict):
    (tmp_path / "cars").mkdir()
    car = base["car"]
    car["geometry"]["mass"] = 1700  # an int where a float is asked
    write(tmp_path / "cars", {"car": car}, "mycar.yaml")
    doc = {"car": "cars/mycar.yaml", "log": {"dir": "logs"}, "state_dir": "state",
           "output": {"base_id": 0x500, "ids": {"NAVD_STATUS": 0x510}},
           "gnss": {"sources": [{"type": "nmea", "path": "drive.nmea"}], "origin": {"lat": 37, "lon": -122}}}
    cfg = load_config(write(tmp_path, doc))
    assert cfg.car.geometry.mass == 1700.0 and isinstance(cfg.car.geometry.mass, float)
    assert cfg.log.dir == tmp_path.resolve() / "logs" and cfg.state_dir == tmp_path.resolve() / "state"
    assert cfg.gnss.sources[0].path == tmp_path.resolve() / "drive.nmea"
    assert cfg.gnss.origin.alt == 0.0
    assert cfg.output.frame_ids["NAVD_MOTION"] == 0x503 and cfg.output.frame_ids["NAVD_STATUS"] == 0x510
    assert set(cfg.source_files) == {"config", "car", "car_dbc", "output_dbc"}
    # the hash is of the resolved config: same content, same hash; one value changed, another
    again = load_config(tmp_path / "navd.yaml")
    assert again.hash == cfg.hash and len(cfg.hash) == 64
    doc["output"]["state_hz"] = 25
    assert load_config(write(tmp_path, doc)).hash != cfg.hash


def test_default_config_without_file(base: dict):
    cfg = Config.default(car=base["car"], output=OutputConfig(state_hz=20.0))
    assert cfg.file is None and cfg.output.state_hz == 20.0 and cfg.can.interface == "socketcan"
    assert Config.default(car=cfg.car).car == cfg.car
    assert Config.default(car=RAV4_YAML).car.name == cfg.car.name


CASES = [
    # (mutation of the document, key in the message, words of the reason)
    (lambda d: d["car"]["steering"].update(ration=15), "car.steering.ration", "did you mean 'ratio'"),
    (lambda d: d.update(outptu={}), "outptu", "did you mean 'output'"),
    (lambda d: d["car"]["steering"].update(ratio=-15.5), "car.steering.ratio", "must be in [5, 40], got -15.5"),
    (lambda d: d["car"]["geometry"].update(a=-1.18), "car.geometry.a", "must be in [0.1, 10] m, got -1.18"),
    (lambda d: d["car"]["wheel_speeds"].update(nominal_radius=0), "car.wheel_speeds.nominal_radius", "must be in [0.1, 2] m, got 0"),
    (lambda d: d["car"]["wheel_speeds"].update(unit="kph"), "car.wheel_speeds.unit", "must be one of 'km/h', 'mph', 'm/s', got 'kph'"),
    (lambda d: d["car"]["steering"].update(ratio="fast"), "car.steering.ratio", "must be a number, got string 'fast'"),
    (lambda d: d.update(can={"receive_own_messages": 1}), "can.receive_own_messages", "must be a boolean, got integer 1"),
    (lambda d: d.update(gnss={"uere_m": True}), "gnss.uere_m", "must be a number, got boolean True"),
    (lambda d: d["car"].update(dbc="missing.dbc"), "car.dbc", "DBC file not found"),
    (lambda d: d["car"]["steering"].update(signal="STEER_ANGEL"), "car.steering.signal", "did you mean 'STEER_ANGLE'"),
    (lambda d: d["car"]["wheel_speeds"].update(message="WHEEL_SPEED"), "car.wheel_speeds.message", "did you mean 'WHEEL_SPEEDS'"),
    (lambda d: d["car"]["geometry"].pop("mass"), "car.geometry.mass", "required key missing"),
    (lambda d: d["car"]["steering"].update(checksum="CHECKSUM", checksum_algorithm="toyota"), "car.steering.checksum", "signal of STEER_ANGLE_SENSOR"),
    (lambda d: d["car"]["steering"].update(sign=2), "car.steering.sign", "must be one of 1, -1, got 2"),
    (lambda d: d.update(output={"base_id": 0x24}), "output.base_id", "0x25 of NAVD_POS_LAT"),
    (lambda d: d.update(output={"ids": {"NAVD_STATE": 0x700}}), "output.ids.NAVD_STATE", "did you mean"),
    (lambda d: d.update(log={"compression": "gzip"}), "log.compression", "got 'gzip'"),
    (lambda d: d.update(can={"reconnect_min_s": 2, "reconnect_max_s": 1.5}), "can.reconnect_max_s", "must be >= reconnect_min_s (2.0), got 1.5"),
    (lambda d: d.update(log={"max_file_mb": 512, "retention_mb": 100}), "log.retention_mb", "must be >= max_file_mb (512.0), got 100.0"),
    (lambda d: d.update(gnss={"sources": [{"type": "nmea"}]}), "gnss.sources[0].device", "needs a device or a path"),
    (lambda d: d.update(filter={"relax": 2.0}), "filter.relax", "must be in [0.01, 1], got 2"),
    (lambda d: d.update(alerts={"slip_degg": 2.0}), "alerts.slip_degg", "did you mean 'slip_deg'"),
]


@pytest.mark.parametrize("mutate,key,reason", CASES, ids=[c[1] for c in CASES])
def test_errors_name_file_key_reason(tmp_path: Path, base: dict, mutate, key, reason, capsys):
    doc = copy.deepcopy(base)
    mutate(doc)
    path = write(tmp_path, doc)
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    assert exc.value.key == key and exc.value.file == str(path.resolve())
    assert reason in exc.value.reason
    assert str(exc.value) == f"{path.resolve()}: {key}: {exc.value.reason}"
    # the CLI entry point python -m navd runs: one line on stderr, status 78 (EX_CONFIG)
    assert cli.main(["check-config", str(path)]) == 78
    out = capsys.readouterr()
    assert out.out == "" and out.err == f"error: {exc.value}\n"


def test_python_m_navd_check_config(tmp_path: Path, base: dict):
    """The real process, for a few cases at once (each start imports every command)."""
    cases = [CASES[i] for i in (0, 9)]
    paths = []
    for i, (mutate, _, _) in enumerate(cases):
        doc = copy.deepcopy(base)
        mutate(doc)
        paths.append(write(tmp_path, doc, f"case{i}.yaml"))
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    procs = [subprocess.Popen([sys.executable, "-m", "navd", "check-config", str(p)], cwd=REPO, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for p in [RAV4_YAML, *paths]]
    results = [(p.wait(timeout=60), *p.communicate()) for p in procs]
    rc, out, err = results[0]
    assert rc == 0, err
    for words in ("Toyota RAV4", "toyota_nodsu_pt_generated.dbc", "STEER_ANGLE_SENSOR 0x25",
                  "WHEEL_SPEEDS 0xAA", "0x6A0..0x6A8", "gpsd 127.0.0.1:2947"):
        assert words in out
    for (_, key, reason), path, (rc, out, err) in zip(cases, paths, results[1:]):
        assert rc == 78, err
        assert out == "" and "Traceback" not in err
        line = err.strip()
        assert line.startswith(f"error: {path.resolve()}: {key}: ") and reason in line


def test_error_inside_car_file_names_car_file(tmp_path: Path, base: dict):
    car = base["car"]
    car["geometry"]["b"] = 0
    write(tmp_path, {"car": car}, "car.yaml")
    path = write(tmp_path, {"car": "car.yaml"})
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    assert exc.value.file == str((tmp_path / "car.yaml").resolve()) and exc.value.key == "car.geometry.b"


def test_yaml_syntax_duplicate_key_and_missing_car(tmp_path: Path):
    p = tmp_path / "dup.yaml"
    p.write_text("car: a.yaml\ncan: {channel: can0, channel: can1}\n")
    with pytest.raises(ConfigError, match="duplicate key 'channel'"):
        load_config(p)
    p.write_text("can: {channel: can0}\n")
    with pytest.raises(ConfigError, match="car: required key missing"):
        load_config(p)
    p.write_text("car: [unclosed\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config(p)
    p.write_text("car: nowhere.yaml\n")
    with pytest.raises(ConfigError, match="car: cannot read .*nowhere.yaml"):
        load_config(p)


def test_shipped_configs_validate():
    """config/navd.yaml (the reference car) and every example validate."""
    examples = sorted((REPO / "config" / "examples").glob("*.yaml"))
    assert RAV4_YAML in examples
    for path in [REPO / "config" / "navd.yaml", *examples]:
        if path.name == "navd.yaml" and not (REPO / "config" / "examples" / "reference-car.yaml").exists():
            pytest.fail("config/examples/reference-car.yaml (the simulator's car) is missing")
        cfg = load_config(path)
        assert cfg.car.name
