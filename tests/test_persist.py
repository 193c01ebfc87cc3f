"""navd.app.persist: learned parameters saved atomically, reloaded, and rejected when not sane."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest

from navd.config import load_config
from navd.app.persist import LEARNED_FILE, load_learned, save_learned

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cfg():
    return load_config(REPO / "config" / "examples" / "reference-car.yaml")


GOOD = {"R": 0.3131, "C_af": 81234.5, "C_ar": 95432.25}


def test_round_trip_exact(tmp_path, cfg):
    p = save_learned(tmp_path / "state", cfg, GOOD, now=123.0)
    assert p == tmp_path / "state" / LEARNED_FILE
    assert not list((tmp_path / "state").glob("*.tmp"))  # the temporary file was renamed
    assert load_learned(tmp_path / "state", cfg) == GOOD
    body = json.loads(p.read_text())
    assert body["car"] == cfg.car.name and body["saved_utc"] == 123.0 and body["format"] == 1


def test_missing_file_is_none(tmp_path, cfg):
    assert load_learned(tmp_path, cfg) is None
    assert load_learned(None, cfg) is None


def _write(tmp_path, body) -> None:
    (tmp_path / LEARNED_FILE).write_text(body if isinstance(body, str) else json.dumps(body))


@pytest.mark.parametrize("mutate, reason", [
    (lambda b: b["params"].update(R=0.316 * 1.31), "params.R"),       # > 1.3 x nominal
    (lambda b: b["params"].update(R=0.316 * 0.69), "params.R"),       # < 0.7 x nominal
    (lambda b: b["params"].update(C_af=4999.0), "params.C_af"),       # below filter.c_min
    (lambda b: b["params"].update(C_ar=2.0e6), "params.C_ar"),        # above filter.c_max
    (lambda b: b["params"].update(C_ar="big"), "params.C_ar"),
    (lambda b: b["params"].pop("R"), "params.R"),
    (lambda b: b.update(car="Toyota RAV4 2017 (comma2k19)"), "saved for car"),
    (lambda b: b.update(format=2), "format"),
], ids=["R-high", "R-low", "Caf-low", "Car-high", "Car-str", "R-missing", "other-car", "format"])
def test_insane_files_rejected_with_reason(tmp_path, cfg, caplog, mutate, reason):
    body = {"format": 1, "car": cfg.car.name, "saved_utc": 0.0, "params": dict(GOOD)}
    mutate(body)
    _write(tmp_path, body)
    with caplog.at_level(logging.WARNING, logger="navd.persist"):
        assert load_learned(tmp_path, cfg) is None
    assert reason in caplog.text and LEARNED_FILE in caplog.text and "defaults" in caplog.text


@pytest.mark.parametrize("text", ['{"format": 1, "car"', "", "[1, 2]",
                                  '{"format":1,"car":"navd reference car","params":{"R":NaN,"C_af":9e4,"C_ar":9e4}}'],
                         ids=["truncated", "empty", "list", "nan"])
def test_corrupt_files_rejected(tmp_path, cfg, text):
    _write(tmp_path, text)
    assert load_learned(tmp_path, cfg) is None


def test_bounds_are_inclusive(tmp_path, cfg):
    p = {"R": 0.316 * 1.3, "C_af": cfg.filter.c_min, "C_ar": cfg.filter.c_max}
    save_learned(tmp_path, cfg, p)
    assert load_learned(tmp_path, cfg) == pytest.approx(p)
