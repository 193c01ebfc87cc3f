"""What navd logs, and how it is encoded: the records a run hands its log, their MCAP messages.

A record is one call of ``NavLog``: ``(kind, args)``, kind the name of the method (``KINDS``)
and args its arguments. ``Pipeline`` returns a step's records in its ``Outputs``; the daemon
and the replay write them, after the received frame they follow, to a ``LogSink``: ``NavLog``
(this process) or ``LogProcess`` (a process of its own). Message encoding ``json`` everywhere,
schema encoding ``jsonschema`` (the schemas are in ``navd/schemas/``):

    topic              schema                 one message per              record kinds
    /can/rx            navd.CanFrameBatch     up to 10 ms of frames        can_rx, received()
    /can/tx            navd.CanFrameBatch     the same, frames sent        can_tx, can_tx_of
    /gnss/input        navd.GnssFix           fix as navd got it (+ raw)   gnss_fix
    /gnss/fix          foxglove.LocationFix   fix with a position          gnss_fix
    /nav/state         navd.State             output step                  state
    /nav/fix           foxglove.LocationFix   output step, on the map      state
    /nav/pose          foxglove.PoseInFrame   output step, frame "enu"     state
    /nav/alerts        navd.Alert             change of an alert           alert
    /nav/events        foxglove.Log           alert change or event        alert, event
    /nav/diagnostics   navd.Diagnostics       innovations, rejections      diagnostics, update_diagnostics
    /nav/status        navd.Status            status report                status

Times: a message's log and publish time are its own ``t`` (UTC epoch s, in ns); no wall clock
is read, so the same inputs give a byte-identical file. JSON: fixed key order, floats as their
shortest repr, NaN and inf as null. CAN frames go in columnar batches (``navd.log.canframes``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable, Protocol

from navd.errors import LogError

SCHEMA_DIR = Path(__file__).resolve().parent.parent / "schemas"

#: topic -> schema name (file ``navd/schemas/<schema>.json``)
TOPICS: dict[str, str] = {
    "/can/rx": "navd.CanFrameBatch",
    "/can/tx": "navd.CanFrameBatch",
    "/gnss/fix": "foxglove.LocationFix",
    "/gnss/input": "navd.GnssFix",
    "/nav/state": "navd.State",
    "/nav/fix": "foxglove.LocationFix",
    "/nav/pose": "foxglove.PoseInFrame",
    "/nav/alerts": "navd.Alert",
    "/nav/events": "foxglove.Log",
    "/nav/diagnostics": "navd.Diagnostics",
    "/nav/status": "navd.Status",
}

#: the record kinds, each a ``NavLog`` method, with its arguments:
#: can_rx (msg: a received can.Message), can_tx (frames: the can.Messages an output step sent),
#: can_tx_of (state, alerts, t, status: what a step's frames are made of, ``canframes.step_frames``),
#: state (state dict), alert (t, name, active, level, text), status (t, status dict),
#: gnss_fix (fix, raw sentence or None), diagnostics (t, dict), update_diagnostics
#: (navd.estimator.ekf.UpdateResult), event (t, level, message, name)
KINDS = ("can_rx", "can_tx", "can_tx_of", "state", "alert", "status", "gnss_fix", "diagnostics",
         "update_diagnostics", "event")

Record = tuple[str, tuple]


class LogSink(Protocol):
    """Where a run's records go: ``navd.log.NavLog`` or ``navd.log.LogProcess``."""

    def write(self, records: Iterable[Record]) -> None:
        """The records, in order."""

    def received(self, rows: Sequence[tuple], upto: int) -> None:
        """Frames ``rows[:upto]`` (``CAN_KEYS`` order; the same ``rows`` each call, ``upto``
        never going back) were received: the replay's frames, by index, logged before what
        is written next (a call per frame cost the replay more than its log)."""

    def flags(self) -> dict[str, Any]:
        """log_disk_full, log_dropped, log_dropped_frames, log_error."""

    def close(self) -> None:
        """Everything written, the file finished."""


#: keys of one CAN frame, in the order written (navd.CanFrame)
CAN_KEYS = ("t", "id", "extended", "dlc", "data", "channel", "error", "remote")

#: foxglove.LogLevel numbers
LOG_LEVELS = {"unknown": 0, "debug": 1, "info": 2, "warning": 3, "warn": 3, "error": 4,
              "critical": 5, "fatal": 5}


@lru_cache(maxsize=None)
def load_schema_bytes(name: str) -> bytes:
    """The JSON schema ``navd/schemas/<name>.json`` as stored in the log."""
    path = SCHEMA_DIR / f"{name}.json"
    try:
        return path.read_bytes()
    except OSError as exc:
        raise LogError(f"{path}: schema {name} cannot be read: {exc}") from exc


def load_schema(name: str) -> dict:
    """The JSON schema ``name`` (e.g. ``"foxglove.LocationFix"``) as a dict."""
    return json.loads(load_schema_bytes(name))


def to_ns(t: float) -> int:
    """UTC epoch seconds -> integer ns (MCAP log time); negative or NaN times become 0."""
    if not t > 0.0 or t == math.inf:
        return 0
    # whole seconds apart, so that the ns are those of the float itself (t * 1e9 would round
    # to a multiple of 256 ns at today's epoch)
    sec = int(t)
    return sec * 1_000_000_000 + round((t - sec) * 1e9)  # round() of a float is an int


def jsonable(v: Any) -> Any:
    """A JSON-ready copy of v: NaN/inf -> None, numpy scalars and arrays -> Python values."""
    tv = type(v)
    if tv is float:  # the common cases first, by exact type (a state is ~40 floats per output)
        return v if v - v == 0.0 else None
    if tv is str or tv is bool or tv is int or v is None:
        return v
    if tv is dict:
        out = {}
        for k, x in v.items():
            tx = type(x)
            if tx is float:
                out[k if type(k) is str else str(k)] = x if x - x == 0.0 else None
            elif tx is str or tx is bool or tx is int or x is None:
                out[k if type(k) is str else str(k)] = x
            else:
                out[k if type(k) is str else str(k)] = jsonable(x)
        return out
    if isinstance(v, float):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, (bool, int, str)):
        return v if not isinstance(v, int) or isinstance(v, bool) else int(v)
    if isinstance(v, Mapping):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, (bytes, bytearray)):
        return bytes(v).hex()
    tolist = getattr(v, "tolist", None)  # numpy scalar or array
    if tolist is not None:
        return jsonable(tolist())
    if hasattr(v, "__float__"):
        return jsonable(float(v))
    return str(v)


try:
    from json.encoder import c_make_encoder as _c_make_encoder
except ImportError:  # pragma: no cover - CPython always has it
    _c_make_encoder = None

# json.dumps with options builds a JSONEncoder and a C encoder per call: ~4 us of a state's
# 23 us. Built once: no circular check (navd's messages are trees), NaN refused as before.
_ENCODE = (_c_make_encoder(None, None, json.encoder.encode_basestring_ascii, None, ":", ",", False, False, False)
           if _c_make_encoder is not None else None)


try:
    import orjson as _orjson
except ImportError:  # pragma: no cover - a dependency of navd; json below gives the same data
    _orjson = None


def dumps(obj: Any) -> bytes:
    """Deterministic compact JSON of an already jsonable object (NaN/inf: null with orjson).

    orjson when installed (a dependency): the JSON encoding was the largest single cost of a
    replay with its log (0.29 s of 1.46 s for the 60 s RAV4 drive), and orjson is ~20x faster
    than the standard library on navd's messages. Keys keep their insertion order and floats
    their shortest round-trip form, so the output stays deterministic."""
    if _orjson is not None:
        return _orjson.dumps(obj)
    if _ENCODE is not None:
        return "".join(_ENCODE(obj, 0)).encode()
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def _stamp(t_ns: int) -> dict:
    sec, nsec = divmod(t_ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _finite(*vals: Any) -> bool:
    for v in vals:  # a loop, not all() over a generator: 0.4 of its 1 us, and it runs per step
        if type(v) is float:
            if v - v != 0.0:  # NaN or inf
                return False
        elif not (isinstance(v, (int, float)) and math.isfinite(v)):
            return False
    return True


def _num(v: Any) -> Any:
    """v, or None for a NaN or infinite float (as ``jsonable`` gives it)."""
    return None if type(v) is float and v - v != 0.0 else v


def _dumps_native(obj: Any) -> bytes | None:
    """``dumps(jsonable(obj))`` for an object of Python's own types (str keys; float, int,
    bool, str, None, lists, tuples, dicts of them), straight from orjson, which writes a
    NaN or an infinity as null as ``jsonable`` does; None for anything else (a numpy value,
    a key that is not a str: orjson refuses those), or without orjson."""
    if _orjson is None:
        return None
    try:
        return _orjson.dumps(obj)
    except TypeError:
        return None


def _json_of(obj: Any) -> bytes:
    """``dumps(jsonable(obj))``: straight from orjson when it takes obj as it is
    (``_dumps_native``), through jsonable's copy only when it does not."""
    data = _dumps_native(obj)
    return data if data is not None else dumps(jsonable(obj))


# ---- the messages of each record kind: (topic, log time ns, JSON) --------------------------
Message = tuple[str, int, bytes]

#: the fields of a ``navd.estimator.inputs.GnssFix`` on /gnss/input, in this order (then raw, extra)
_FIX_KEYS = ("t", "lat", "lon", "alt", "std_east", "std_north", "speed", "course", "heading",
             "std_speed", "std_course", "std_heading", "mode", "source")


def _location(t_ns: int, frame: str, lat: float, lon: float, alt: Any, sx: Any, sy: Any, cxy: Any,
              color: tuple) -> dict:
    cov = [0.0] * 9
    ctype = 0
    if _finite(sx, sy):
        cov[0], cov[4] = sx * sx, sy * sy
        ctype = 2  # DIAGONAL_KNOWN
        if _finite(cxy):
            cov[1] = cov[3] = cxy
            ctype = 3  # KNOWN (the up variance stays 0: navd estimates no height)
    return {"timestamp": _stamp(t_ns), "frame_id": frame, "latitude": lat, "longitude": lon,
            "altitude": alt if _finite(alt) else 0.0, "position_covariance": cov,
            "position_covariance_type": ctype,
            "color": {"r": color[0], "g": color[1], "b": color[2], "a": color[3]}}


def fix_messages(fix: Any, raw: str | None) -> list[Message]:
    """A GNSS fix (``navd.estimator.inputs.GnssFix``) and the raw sentence it came from:
    /gnss/input (every field, for replay) and, with a position (mode >= 2), /gnss/fix
    (covariance: diagonal std_east^2, std_north^2 in ENU)."""
    t_ns = to_ns(fix.t)
    d = {k: getattr(fix, k) for k in _FIX_KEYS}
    d["raw"] = raw
    if fix.extra:
        d["extra"] = fix.extra
    out = [("/gnss/input", t_ns, _json_of(d))]
    if fix.mode >= 2 and _finite(fix.lat, fix.lon):
        loc = _location(t_ns, "gnss", fix.lat, fix.lon, fix.alt, fix.std_east, fix.std_north,
                        None, (0.0, 0.8, 1.0, 1.0))
        if _finite(fix.heading):
            loc["heading"] = (math.pi / 2 - fix.heading) % (2 * math.pi)
        if _finite(fix.speed, fix.course):
            loc["velocity"] = {"x": fix.speed * math.cos(fix.course),
                               "y": fix.speed * math.sin(fix.course), "z": 0.0}
        out.append(("/gnss/fix", t_ns, dumps(loc)))
    return out


def state_messages(est: Mapping[str, Any]) -> list[Message]:
    """/nav/state (every key of est, NaN as null), and where lat/lon are known /nav/fix and
    /nav/pose (frame "enu": x east, y north in m; yaw = heading, rad counter-clockwise from east)."""
    t_ns = to_ns(est["t"])
    # the estimator's dict holds only Python floats, ints and bools: orjson takes it as it
    # is (jsonable's copy cost 4 us of a step's ~25)
    d = est
    data = _dumps_native(est)
    if data is None:  # numpy values, or keys that are not str
        d = jsonable(est)
        data = dumps(d)
    out = [("/nav/state", t_ns, data)]
    get = d.get
    lat, lon = _num(get("lat")), _num(get("lon"))
    if lat is not None and lon is not None:
        loc = _location(t_ns, "enu", lat, lon, get("alt"), get("std_x"), get("std_y"),
                        get("cov_xy"), (1.0, 0.3, 0.0, 1.0))
        out.append(("/nav/fix", t_ns, dumps(loc)))
    x, y, h = _num(get("x")), _num(get("y")), _num(get("heading"))
    if h is None:
        h = _num(get("course"))
    if x is not None and y is not None and h is not None:
        pose = {"timestamp": _stamp(t_ns), "frame_id": "enu",
                "pose": {"position": {"x": x, "y": y, "z": 0.0},
                         "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(h / 2), "w": math.cos(h / 2)}}}
        out.append(("/nav/pose", t_ns, dumps(pose)))
    return out


def event_message(t: float, level: str | int, message: str, name: str = "navd") -> Message:
    """A free-form event (reset, mode change) on /nav/events as foxglove.Log."""
    lvl = level if isinstance(level, int) and 0 <= level <= 5 else LOG_LEVELS.get(str(level).lower(), 0)
    t_ns = to_ns(t)
    return ("/nav/events", t_ns, dumps({"timestamp": _stamp(t_ns), "level": lvl, "message": message,
                                        "name": name, "file": "", "line": 0}))


def alert_messages(t: float, name: str, active: bool, level: str | int, text: str = "") -> list[Message]:
    """A change of alert ``name``: /nav/alerts and its line on /nav/events."""
    alert = ("/nav/alerts", to_ns(t), dumps({"t": jsonable(t), "name": name, "active": bool(active),
                                             "level": level, "text": text}))
    verb = "raised" if active else "cleared"
    return [alert, event_message(t, level, f"{name} {verb}" + (f": {text}" if text else ""), name="navd.alerts")]


def diagnostics_message(t: float, d: Mapping[str, Any]) -> Message:
    return ("/nav/diagnostics", to_ns(t), _json_of({"t": t, **d}))


def update_record(kind: str, verdict: str, nis: Any, gate: Any, innovation: Any, s_diag: Any) -> dict:
    """/nav/diagnostics' record of an update (``update_diagnostics``), its innovation and
    innovation variances as sequences of numbers (arrays or lists: the same record)."""
    return {"kind": kind, "verdict": verdict, "nis": nis, "gate": gate,
            "innovation": [float(v) for v in innovation],
            "innovation_std": [math.sqrt(v) if v >= 0 else math.nan for v in s_diag]}


def status_message(t: float, d: Mapping[str, Any], flags: Mapping[str, Any]) -> Message:
    """A status report with the log's own flags (log_*)."""
    body = {"t": t, **d}
    body.update(flags)
    return ("/nav/status", to_ns(t), _json_of(body))
