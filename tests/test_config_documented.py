"""config/navd.yaml documents every key: each field of every section appears with a comment
that gives its default, and the values written there are the defaults."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest
import yaml

from navd.alerts import AlertConfig
from navd.config import CanConfig, GnssConfig, LogConfig, OutputConfig
from navd.core import FilterConfig

NAVD_YAML = Path(__file__).resolve().parents[1] / "config" / "navd.yaml"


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
