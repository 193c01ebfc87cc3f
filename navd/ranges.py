"""The physical range of each numeric configuration key, kept beside the field it bounds.

A value can be a valid number and still break a run: ``filter.q_pos: .inf`` nulls every std,
``steering.ratio: 1e-300`` turns the steering wheel into a 1e300 rad road-wheel angle,
``filter.max_step_s: 1e-12`` splits one second into 1e12 prediction steps. So every numeric
field of a config dataclass is declared with ``ranged(default, lo, hi, unit)``: the loader
(``navd.config.build``) refuses a value outside ``[lo, hi]`` (both finite, both included), and
config/navd.yaml documents the same range beside the key (tests/test_config_documented.py
reads both). This module imports nothing of navd, so the estimator's classes can use it.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Optional

#: field metadata keys
RANGE = "range"
UNIT = "unit"


def ranged(default: Any = dataclasses.MISSING, lo: float = -math.inf, hi: float = math.inf, unit: str = "",
           **kw: Any) -> Any:
    """A dataclass field whose value must lie in ``[lo, hi]`` (in ``unit``; "" = dimensionless)."""
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ValueError(f"a range must be finite and ordered, got [{lo}, {hi}]")
    meta = dict(kw.pop("metadata", {}), **{RANGE: (lo, hi), UNIT: unit})
    return dataclasses.field(default=default, metadata=meta, **kw)


def fmt(x: float) -> str:
    """A bound or a value as written in config/navd.yaml: 0.05, 100000, 1e-300, inf."""
    if isinstance(x, int) and not isinstance(x, bool):
        return str(x)
    x = float(x)
    if math.isfinite(x) and x == int(x) and abs(x) < 1e15:
        return str(int(x))
    return repr(x)


def describe(f: dataclasses.Field) -> Optional[str]:
    """``[lo, hi] unit`` of a ranged field, None for a field without a range."""
    if RANGE not in f.metadata:
        return None
    lo, hi = f.metadata[RANGE]
    unit = f.metadata.get(UNIT, "")
    return f"[{fmt(lo)}, {fmt(hi)}]" + (f" {unit}" if unit else "")


def out_of_range(f: dataclasses.Field, value: Any) -> Optional[str]:
    """The reason ``value`` is refused for field ``f`` (``must be in [lo, hi] unit, got V``), or
    None when it is inside the range (or the field has none, or the value is not a number)."""
    if RANGE not in f.metadata or isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    lo, hi = f.metadata[RANGE]
    if lo <= value <= hi:  # False for NaN too
        return None
    return f"must be in {describe(f)}, got {fmt(value)}"
