"""Values that are numbers but break a run (issue 24, section 4): every numeric config key has
a physical range (navd.ranges, beside the field), and a value outside it, infinite or absurdly
small, stops ``navd check-config`` and navd itself with exit status 78 and
``error: FILE: KEY: must be in [lo, hi] UNIT, got V``.

Before, these four passed check-config; replaying the simulated paper drive (42 s) with each:
``filter.q_pos: .inf`` gave null stds and a 537 m position error, ``steering.ratio: 1e-300``
266 m, ``output.state_hz: 1e-300`` one state for the drive, ``filter.max_step_s: 1e-12`` did
not end (killed after 60 s)."""

from __future__ import annotations

import copy
import dataclasses
import math
import typing
from pathlib import Path

import pytest
import yaml

from navd import cli
from navd.config import load_config
from navd.errors import ConfigError
from navd.ranges import RANGE, UNIT, describe, fmt

from test_config_documented import _strip, config_classes, numeric_fields

REPO = Path(__file__).resolve().parents[1]
REF_CAR = REPO / "config" / "examples" / "reference-car.yaml"


def base_doc() -> dict:
    car = yaml.safe_load(REF_CAR.read_text())["car"]
    car["dbc"] = str(REPO / "dbc" / "reference_car.dbc")
    return {"car": car}


def write(tmp_path: Path, doc: dict) -> Path:
    p = tmp_path / "navd.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


@pytest.mark.parametrize("section,key,value,message", [
    ("filter", "q_pos", math.inf, "filter.q_pos: must be in [0, 10] m/sqrt(s), got inf"),
    ("car.steering", "ratio", 1e-300, "car.steering.ratio: must be in [5, 40], got 1e-300"),
    ("output", "state_hz", 1e-300, "output.state_hz: must be in [0.1, 200] Hz, got 1e-300"),
    ("filter", "max_step_s", 1e-12, "filter.max_step_s: must be in [0.001, 0.5] s, got 1e-12"),
], ids=["q_pos-inf", "ratio-1e-300", "state_hz-1e-300", "max_step_s-1e-12"])
def test_the_issues_four_values_exit_78_naming_key_and_range(tmp_path, section, key, value, message, capsys):
    doc = base_doc()
    node = doc
    for part in section.split("."):
        node = node.setdefault(part, {})
    node[key] = value
    path = write(tmp_path, doc)
    assert cli.main(["check-config", str(path)]) == 78
    out = capsys.readouterr()
    assert out.out == "" and out.err == f"error: {path}: {message}\n"
    # navd run reads the config the same way, before it opens anything
    assert cli.main(["run", "--config", str(path), "--no-log", "--max-seconds", "1"]) == 78
    assert capsys.readouterr().err.endswith(f"error: {path}: {message}\n")


# --- every numeric key ---------------------------------------------------------------------------


def _where(path: str, name: str) -> tuple[list, str]:
    """Where in a config document field ``name`` of the class at ``path`` goes: the keys down to
    its mapping, and the dotted key the error names."""
    parts = path.split(".") if path else []
    keys: list = []
    shown: list[str] = []
    for p in parts:
        keys.append(p)
        shown.append(p)
        if p == "sources":  # a list: its first item
            keys.append(0)
            shown[-1] = "sources[0]"
    return keys, ".".join(shown + [name])


def _cases() -> list[tuple[str, str, dataclasses.Field]]:
    out = []
    for path, cls in config_classes():
        for f in numeric_fields(cls):
            out.append((path, cls, f))
    return out


CASES = _cases()


def _set(doc: dict, keys: list, name: str, value) -> None:
    node = doc
    for k in keys:
        if isinstance(k, int):
            while len(node) <= k:
                node.append({"type": "gpsd"})
            node = node[k]
        else:
            if node.get(k) is None:
                node[k] = [] if k == "sources" else {}
            node = node[k]
    if keys and keys[-1] == "origin":  # lat and lon are required together
        node.setdefault("lat", 51.75)
        node.setdefault("lon", -1.25)
    if keys and keys[-1] == "gnss_can":
        node.setdefault("message", "STEERING")
        node.setdefault("lat", "STEER_ANGLE")
        node.setdefault("lon", "STEER_ANGLE")
    if name == "ids":
        node[name] = {"NAVD_STATUS": value}
    else:
        node[name] = value


def _outside(cls: type, f: dataclasses.Field) -> list:
    """Values just outside the range, far outside it and (for floats) infinite."""
    lo, hi = f.metadata[RANGE]
    if _strip(typing.get_type_hints(cls)[f.name]) is int:
        return [lo - 1, hi + 1, -(2 ** 63), 2 ** 63]
    step = max(abs(lo), abs(hi), 1.0) * 1e-6
    return [math.inf, -math.inf, 1e308, -1e308, lo - step, hi + step]


@pytest.mark.parametrize("path,cls,f", CASES, ids=[f"{p}.{f.name}" if p else f.name for p, _, f in CASES])
def test_every_numeric_key_refuses_values_outside_its_range_and_takes_its_bounds(tmp_path, path, cls, f):
    keys, shown = _where(path, f.name)
    if f.name == "ids":
        shown += ".NAVD_STATUS"
    lo, hi = f.metadata[RANGE]
    for value in _outside(cls, f):
        doc = base_doc()
        _set(doc, keys, f.name, value)
        p = write(tmp_path, doc)
        with pytest.raises(ConfigError) as exc:
            load_config(p)
        assert exc.value.key == shown, (value, str(exc.value))
        assert exc.value.reason == f"must be in {describe(f)}, got {fmt(value)}", (value, str(exc.value))
    for value in (lo, hi):
        doc = base_doc()
        _set(doc, keys, f.name, value)
        try:
            cfg = load_config(write(tmp_path, doc))
        except ConfigError as exc:
            # a bound may still break a relation to another key (c_min below c_max, ...): that
            # is another message; the range itself takes its bounds
            assert not exc.reason.startswith("must be in ["), (value, str(exc))
        else:
            obj = cfg
            for k in keys:
                obj = obj[k] if isinstance(k, int) else getattr(obj, k)
            got = getattr(obj, f.name)
            assert (got["NAVD_STATUS"] if f.name == "ids" else got) == value


def test_integers_refuse_infinity_by_type(tmp_path):
    doc = base_doc()
    doc["filter"] = {"reinit_after_gated": math.inf}
    with pytest.raises(ConfigError, match=r"filter.reinit_after_gated: must be an integer, got number inf"):
        load_config(write(tmp_path, doc))


def test_units_in_messages_are_the_fields_own(tmp_path):
    """One place: the message's range and unit are the field's metadata (checked against the
    text for a few keys, so a change of metadata format cannot pass unseen)."""
    by_name = {(p, f.name): f for p, _, f in CASES}
    f = by_name[("car.geometry", "mass")]
    assert (f.metadata[RANGE], f.metadata[UNIT]) == ((100, 100000), "kg")
    assert describe(f) == "[100, 100000] kg"
    doc = base_doc()
    doc["car"]["geometry"]["mass"] = 150000
    with pytest.raises(ConfigError) as exc:
        load_config(write(tmp_path, doc))
    assert str(exc.value).endswith("car.geometry.mass: must be in [100, 100000] kg, got 150000")
    doc = copy.deepcopy(base_doc())
    doc["output"] = {"ids": {"NAVD_STATUS": -1}}
    with pytest.raises(ConfigError) as exc:
        load_config(write(tmp_path, doc))
    assert str(exc.value).endswith("output.ids.NAVD_STATUS: must be in [0, 536870911], got -1")


def _walk_values(obj, path=""):
    """(dotted key, field, value) of every numeric field of a loaded config."""
    if not dataclasses.is_dataclass(obj):
        return
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        key = f"{path}.{f.name}" if path else f.name
        if dataclasses.is_dataclass(v):
            yield from _walk_values(v, key)
        elif isinstance(v, tuple) and v and dataclasses.is_dataclass(v[0]):
            for i, item in enumerate(v):
                yield from _walk_values(item, f"{key}[{i}]")
        elif RANGE in f.metadata:
            yield key, f, v


def test_seeded_fuzz_accepted_configs_hold_every_range_and_the_rest_is_a_config_error(tmp_path):
    """300 configs with one to three numeric keys set to random numbers (tiny, huge, infinite,
    NaN, negative, near the bounds) or to values of the wrong type: each either loads with every
    numeric key inside its range, or is a ConfigError naming the file with a short message;
    nothing else escapes."""
    import random

    rng = random.Random(24)
    cases = CASES
    accepted = refused = 0
    for _ in range(300):
        doc = base_doc()
        for _ in range(rng.randint(1, 3)):
            path, cls, f = rng.choice(cases)
            keys, _ = _where(path, f.name)
            lo, hi = f.metadata[RANGE]
            kind = rng.random()
            if kind < 0.4:
                value = rng.uniform(lo, hi)
                if _strip(typing.get_type_hints(cls)[f.name]) is int:
                    value = int(value)
            elif kind < 0.7:
                value = rng.choice([-1, 1]) * 10.0 ** rng.uniform(-320, 308)
            elif kind < 0.85:
                value = rng.choice([math.inf, -math.inf, math.nan, 2 ** 70, -(2 ** 70), 0, -0.0])
            else:
                value = rng.choice(["1e3", True, [1.0], {"v": 1}, None, "\x1b[31m" * 50])
            _set(doc, keys, f.name, value)
        p = write(tmp_path, doc)
        try:
            cfg = load_config(p)
        except ConfigError as exc:
            refused += 1
            assert exc.file == str(p) and exc.reason and len(str(exc)) < 600, str(exc)[:600]
            assert "\x1b" not in str(exc)
            continue
        accepted += 1
        for key, f, v in _walk_values(cfg):
            if v is None:
                continue
            lo, hi = f.metadata[RANGE]
            for x in (v.values() if isinstance(v, dict) else [v]):
                assert lo <= x <= hi and math.isfinite(x), (key, x)
    assert accepted > 50 and refused > 100, (accepted, refused)


@pytest.mark.parametrize("section,values,message", [
    ("alerts", {"slip_deg": 4.0, "slip_hysteresis_deg": 4.0}, "alerts.slip_hysteresis_deg: must be below slip_deg"),
    ("filter", {"c_min": 2e6}, "filter.c_min: must be below c_max"),
    ("filter", {"max_gap_s": 0.5, "history_s": 1.0}, "filter.max_gap_s: must be above history_s and max_step_s"),
], ids=["slip_hysteresis", "c_min", "max_gap_s"])
def test_relations_between_keys_stay_with_validate(tmp_path, section, values, message):
    """Each value in its range, the pair not: the class's validate() says so."""
    doc = base_doc()
    doc[section] = values
    with pytest.raises(ConfigError) as exc:
        load_config(write(tmp_path, doc))
    assert str(exc.value) == f"{tmp_path / 'navd.yaml'}: {message}"
