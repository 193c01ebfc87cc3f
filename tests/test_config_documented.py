"""config/navd.yaml documents every key: each field of every section appears with a comment
that gives its default, and the values written there are the defaults. Every numeric key of
every config class has a physical range (navd.ranges, in the field's metadata), and the range
written beside the key (config/navd.yaml; the car's keys in config/examples/reference-car.yaml,
the profile's schema) is that one, with its unit."""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from pathlib import Path

import pytest
import yaml

from navd.estimator.alerts import AlertConfig
from navd.config import CanConfig, Config, GnssConfig, LogConfig, OutputConfig
from navd.estimator.core import FilterConfig
from navd.ranges import RANGE, UNIT

REPO = Path(__file__).resolve().parents[1]
NAVD_YAML = REPO / "config" / "navd.yaml"
CAR_YAML = REPO / "config" / "examples" / "reference-car.yaml"


@pytest.mark.parametrize("section,cls", [("filter", FilterConfig), ("alerts", AlertConfig), ("can", CanConfig),
                                         ("gnss", GnssConfig), ("output", OutputConfig), ("log", LogConfig)])
def test_every_key_is_in_navd_yaml_with_its_default(section, cls):
    text = NAVD_YAML.read_text()
    doc = yaml.safe_load(text)
    assert section in doc, section
    lines = text.splitlines()
    for f in dataclasses.fields(cls):
        assert f.name in doc[section], f"{section}.{f.name} missing from config/navd.yaml"
        # the line of the key carries a comment saying its default
        pat = re.compile(rf"^\s+{re.escape(f.name)}:.*#.*default", re.I)
        assert any(pat.match(ln) for ln in lines), f"{section}.{f.name}: no comment with its default"
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        value = doc[section][f.name]
        if isinstance(default, (int, float)) and not isinstance(default, bool) and section in ("filter", "alerts"):
            assert value == pytest.approx(default), (section, f.name, value, default)
        elif isinstance(default, (bool, str)) and section in ("filter", "alerts"):
            assert value == default, (section, f.name, value, default)


# --- ranges --------------------------------------------------------------------------------------


def _strip(tp: typing.Any) -> typing.Any:
    """The type inside Optional[...] / tuple[X, ...] / dict[str, X]."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _strip(args[0]) if len(args) == 1 else tp
    if origin in (tuple, list):
        return _strip(typing.get_args(tp)[0])
    if origin is dict:
        return _strip(typing.get_args(tp)[1])
    return tp


def config_classes() -> list[tuple[str, type]]:
    """(dotted path, class) of every config dataclass, from Config down (list items without an
    index), and the filter and alerts sections (typed by their modules)."""
    out: list[tuple[str, type]] = []

    def walk(path: str, cls: type) -> None:
        out.append((path, cls))
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            sub = _strip(hints[f.name])
            if dataclasses.is_dataclass(sub) and f.metadata.get("yaml", True):
                walk(f"{path}.{f.name}" if path else f.name, sub)

    walk("", Config)
    out += [("filter", FilterConfig), ("alerts", AlertConfig)]
    return out


def numeric_fields(cls: type) -> list[dataclasses.Field]:
    hints = typing.get_type_hints(cls)
    return [f for f in dataclasses.fields(cls) if _strip(hints[f.name]) in (int, float)]


def test_every_numeric_field_of_every_config_class_has_a_finite_range_holding_its_default():
    classes = config_classes()
    names = {c.__name__ for _, c in classes}
    assert {"SteeringConfig", "GeometryConfig", "GnssSourceConfig", "OriginConfig", "FilterConfig",
            "AlertConfig", "LogConfig"} <= names
    n = 0
    for path, cls in classes:
        for f in numeric_fields(cls):
            assert RANGE in f.metadata, f"{path}.{f.name} ({cls.__name__}): no range"
            lo, hi = f.metadata[RANGE]
            assert math.isfinite(lo) and math.isfinite(hi) and lo <= hi, (path, f.name)
            default = f.default if f.default is not dataclasses.MISSING else None
            if isinstance(default, (int, float)):
                assert lo <= default <= hi, f"{path}.{f.name}: default {default} outside [{lo}, {hi}]"
            n += 1
    assert n > 90


_KEY = re.compile(r"^(?P<indent>\s*)(?P<dash>- )?(?P<hash># )?(?P<key>\w+):(?P<rest>.*)$")


def key_lines(text: str) -> dict[str, str]:
    """Dotted key -> its line, by indentation. A commented-out key (``# device: ...``) counts at
    the column of its ``#``; a list item's keys are its list's (``gnss.sources.port``)."""
    out: dict[str, str] = {}
    stack: list[tuple[int, str]] = []
    for ln in text.splitlines():
        m = _KEY.match(ln)
        if not m or (not m["hash"] and ln.lstrip().startswith("#")):
            continue
        if m["hash"] and not stack:
            continue  # a comment at the top level is prose
        col = len(m["indent"]) + (2 if m["dash"] else 0)
        while stack and stack[-1][0] >= col:
            stack.pop()
        path = ".".join([k for _, k in stack] + [m["key"]])
        out.setdefault(path, ln)
        stack.append((col, m["key"]))
    return out


_RANGE = re.compile(r"range \[(?P<lo>[^,\]]+), (?P<hi>[^\]]+)\](?P<unit>[^;]*)")


def _num(s: str) -> float:
    s = s.strip()
    return float(int(s, 0)) if s.lower().startswith(("0x", "-0x")) else float(s)


def test_every_range_is_documented_beside_its_key_with_its_unit():
    docs = {"navd": key_lines(NAVD_YAML.read_text()), "car": key_lines(CAR_YAML.read_text())}
    problems = []
    for path, cls in config_classes():
        doc = docs["car" if path.split(".")[0] == "car" else "navd"]
        for f in numeric_fields(cls):
            key = f"{path}.{f.name}"
            line = doc.get(key)
            if line is None:
                problems.append(f"{key}: not in {'reference-car' if path.startswith('car') else 'navd'}.yaml")
                continue
            comment = line.split("#", 2)[-1] if line.lstrip().startswith("#") else line.split("#", 1)[-1]
            m = _RANGE.search(comment)
            if m is None:
                problems.append(f"{key}: no 'range [lo, hi] unit' beside it: {line.strip()}")
                continue
            lo, hi = f.metadata[RANGE]
            unit = f.metadata[UNIT]
            if (_num(m["lo"]), _num(m["hi"]), m["unit"].strip()) != (float(lo), float(hi), unit):
                problems.append(f"{key}: documented range [{m['lo']}, {m['hi']}] {m['unit'].strip()!r}, "
                                f"the field's [{lo}, {hi}] {unit!r}")
    assert not problems, "\n".join(problems)


def test_key_lines_reads_nesting_lists_and_commented_keys():
    text = ("a:\n  b: 1  # x\n  c:\n    - t: 1\n      # d: 2   # y\n  # prose: not a key\n"
            "e: 3\n    # more prose\n")
    keys = key_lines(text)
    assert set(keys) == {"a", "a.b", "a.c", "a.c.t", "a.c.d", "a.prose", "e"}
    assert keys["a.c.d"].strip().startswith("# d: 2")
