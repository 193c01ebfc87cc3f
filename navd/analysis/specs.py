"""What the review reads of a log, and the check of each message against it.

A log may come from anywhere: every message of a topic the review reads is checked against
``SPECS`` (the fields it reads, their JSON types as in navd/schemas/, and bounds) before any of it
is used. One that does not fit is skipped and counted, by topic and reason (``LogData.skipped``),
never a traceback and never a number that distorts the facts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

#: log times and ``t`` fields (UTC epoch s) the review takes: 0 to the year 2286
MAX_TIME_S = 1e10
#: most components of one innovation (navd's kinds have 1 or 2)
MAX_INNOVATION_DIM = 16
#: most frames one /can/* batch may say it holds (navd's writer batches a few hundred)
MAX_BATCH_FRAMES = 1_000_000


@dataclass(frozen=True)
class _Field:
    """What the review takes in one field: ``kind`` (see ``_CHECKS``), whether it must be
    there (and not null), and for numbers the largest magnitude: a value beyond it is a corrupt
    record, not a drive (one speed of 1e308 makes the distance inf and flattens every plot)."""

    kind: str
    required: bool = False
    bound: float = math.inf


_JSON_TYPES = {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list",
               dict: "an object", type(None): "null"}


def _json_type(v: Any) -> str:
    """What a decoded JSON value is, in JSON's words (for a skip reason)."""
    return _JSON_TYPES.get(type(v), type(v).__name__)


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_num(v: Any, bound: float) -> str | None:
    if not _is_num(v):
        return f"{_json_type(v)}, not a number"
    if v != v:  # NaN (json reads the NaN literal): not given, as null
        return None
    if not abs(v) <= bound:
        return f"beyond {bound:g}" if math.isfinite(v) else "not finite"
    return None


def _check_time(v: Any, bound: float) -> str | None:
    if not _is_num(v):
        return f"{_json_type(v)}, not a time"
    if not 0.0 <= v <= MAX_TIME_S:  # NaN too
        return f"not a time in 0..{MAX_TIME_S:g} s"
    return None


def _check_int(v: Any, bound: float) -> str | None:
    if not isinstance(v, int) or isinstance(v, bool):
        return f"{_json_type(v)}, not an integer"
    return None if abs(v) <= bound else f"beyond {bound:g}"


def _check_str(v: Any, bound: float) -> str | None:
    return None if isinstance(v, str) else f"{_json_type(v)}, not a string"


def _check_name(v: Any, bound: float) -> str | None:
    return "empty" if v == "" else _check_str(v, bound)


def _check_bool(v: Any, bound: float) -> str | None:
    return None if isinstance(v, bool) else f"{_json_type(v)}, not a boolean"


def _check_level(v: Any, bound: float) -> str | None:
    if isinstance(v, str) or (isinstance(v, int) and not isinstance(v, bool) and abs(v) <= bound):
        return None
    return f"{_json_type(v)}, not a level name or number" if not _is_num(v) else f"beyond {bound:g}"


def _check_nums(v: Any, bound: float) -> str | None:
    if not isinstance(v, list):
        return f"{_json_type(v)}, not a list"
    if not 0 < len(v) <= MAX_INNOVATION_DIM:
        return "empty" if not v else f"more than {MAX_INNOVATION_DIM} components"
    for x in v:
        if x is not None and (why := _check_num(x, bound)):
            return f"a component is {why}"
    return None


def _check_stamp(v: Any, bound: float) -> str | None:
    if not isinstance(v, dict):
        return f"{_json_type(v)}, not a {{sec, nsec}} object"
    sec, nsec = v.get("sec"), v.get("nsec")
    if _check_int(sec, MAX_TIME_S) or sec < 0 or _check_int(nsec, 999_999_999) or nsec < 0:
        return "sec or nsec missing or out of range"
    return None


def _check_flags(v: Any, bound: float) -> str | None:
    if not isinstance(v, dict) or not all(isinstance(x, bool) for x in v.values()):
        return "not an object of booleans"
    return None


def _check_counts(v: Any, bound: float) -> str | None:
    if not isinstance(v, dict) or not all(
            isinstance(c, dict) and all(isinstance(n, int) and not isinstance(n, bool) and 0 <= n <= bound
                                        for n in c.values()) for c in v.values()):
        return "not an object of {verdict: count} objects"
    return None


_CHECKS = {"num": _check_num, "time": _check_time, "int": _check_int, "str": _check_str, "name": _check_name,
           "bool": _check_bool, "level": _check_level, "nums": _check_nums, "stamp": _check_stamp,
           "flags": _check_flags, "counts": _check_counts}

_T = _Field("time", required=True)
_M = 1e8  # metres: ENU offsets and std, more than the Earth's circumference
_RAD = 1e6  # angles (an unwrapped heading may run past 2 pi; 1e6 rad is 160,000 turns)
_COUNT = 1e15
#: topic -> the fields the review reads of its messages (the types are navd/schemas/' own)
SPECS: dict[str, dict[str, _Field]] = {
    "/nav/state": {  # navd.State
        "t": _T, "x": _Field("num", bound=_M), "y": _Field("num", bound=_M), "lat": _Field("num", bound=90.0),
        "lon": _Field("num", bound=180.0), "speed": _Field("num", bound=1e3), "heading": _Field("num", bound=_RAD),
        "course": _Field("num", bound=_RAD), "R": _Field("num", bound=1e3), "R_rel": _Field("num", bound=1e3),
        "C_af": _Field("num", bound=1e9), "C_ar": _Field("num", bound=1e9), "alpha_f": _Field("num", bound=_RAD),
        "alpha_r": _Field("num", bound=_RAD), "std_x": _Field("num", bound=_M), "std_y": _Field("num", bound=_M),
        "std_speed": _Field("num", bound=_M), "wheel_locked": _Field("bool")},
    "/gnss/input": {  # navd.GnssFix
        "t": _T, "lat": _Field("num", bound=90.0), "lon": _Field("num", bound=180.0),
        "std_east": _Field("num", bound=_M), "std_north": _Field("num", bound=_M),
        "speed": _Field("num", bound=1e3), "course": _Field("num", bound=_RAD), "mode": _Field("int", bound=255)},
    "/nav/alerts": {  # navd.Alert
        "t": _T, "name": _Field("name", required=True), "active": _Field("bool", required=True),
        "level": _Field("level", bound=_COUNT), "text": _Field("str")},
    "/nav/events": {  # foxglove.Log
        "timestamp": _Field("stamp", required=True), "level": _Field("int", bound=255), "message": _Field("str")},
    "/nav/status": {  # navd.Status
        "t": _T, "inputs": _Field("flags"), "rejected_by_message": _Field("counts", bound=_COUNT),
        **{k: _Field("num", bound=_COUNT) for k in ("rejected_frames", "ignored_frames", "fixes_rejected",
                                                   "gate_rejections", "resets", "reinits", "late_dropped",
                                                   "log_dropped")}},
    "/nav/diagnostics": {"t": _T, "kind": _Field("str")},  # navd.Diagnostics
}
#: what a diagnostics message must hold besides SPECS' by what it is: a fix the sanity checks
#: refused, or a measurement update (one with an innovation)
DIAGNOSTICS_SPECS: dict[str, dict[str, _Field]] = {
    "gnss_rejected": {"reason": _Field("str")},
    "update": {"kind": _Field("name", required=True), "innovation": _Field("nums", required=True, bound=1e9),
               "innovation_std": _Field("nums", bound=1e9), "verdict": _Field("str"),
               "nis": _Field("num", bound=_COUNT)},
}


def _plan(spec: dict[str, _Field]) -> tuple:
    """``spec`` as the tuple ``problem`` walks: (key, required, bound, check, is a plain number)."""
    return tuple((k, r.required, r.bound, _CHECKS[r.kind], r.kind == "num") for k, r in spec.items())


#: the plans of SPECS and DIAGNOSTICS_SPECS, made once (a 60 s drive has 3,000 states to check)
_PLANS = {id(s): _plan(s) for s in (*SPECS.values(), *DIAGNOSTICS_SPECS.values())}


def problem(msg: Any, spec: dict[str, _Field]) -> str | None:
    """Why the message ``msg`` (decoded JSON) cannot be used as ``spec`` says (``"FIELD:
    reason"``), or None when it can."""
    if not isinstance(msg, dict):
        return f"{_json_type(msg)}, not an object"
    get = msg.get
    for key, required, bound, check, plain in _PLANS.get(id(spec)) or _plan(spec):
        v = get(key)
        if v is None:
            if required:
                return f"{key}: {'null' if key in msg else 'missing'}"
            continue
        if plain and type(v) is float and -bound <= v <= bound:  # the common case, without a call
            continue
        why = check(v, bound)
        if why is not None:
            return f"{key}: {why}"
    return None
