"""Learned parameters kept across restarts: ``<state_dir>/learned.json``.

What the estimator learns slowly (the rolling radius R in m, the cornering stiffnesses C_af
and C_ar in N/rad) is worth keeping: a restart otherwise starts again from the profile's
nominal values and takes minutes of driving to converge. The file::

    {"format": 1, "car": "<car.name>", "saved_utc": <epoch s>,
     "params": {"R": 0.3131, "C_af": 81234.0, "C_ar": 95432.0}}

Loading checks it before the filter sees it: the car name must match (a file from another
car profile is ignored), each value finite, R within ``R_BOUNDS`` x the profile's nominal
radius, the stiffnesses within [filter.c_min, filter.c_max]. A file that fails any check is
ignored as a whole with a warning naming the file and the reason, and navd starts from the
defaults: a bad file must never stop navd or seed the filter with nonsense.

Writes are atomic (temporary file, fsync, rename, fsync of the directory): a power cut leaves
the old file or the new one, never half of one.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from pathlib import Path
from typing import Any

log = logging.getLogger("navd.persist")

LEARNED_FILE = "learned.json"
FORMAT = 1
#: R must lie within these fractions of the nominal radius
R_BOUNDS = (0.7, 1.3)
PARAMS = ("R", "C_af", "C_ar")


def _get(cfg: Any, key: str, default: Any = None) -> Any:
    if isinstance(cfg, dict):
        return cfg.get(key, default)
    return getattr(cfg, key, default)


def check_learned(data: Any, *, car_name: str, nominal_radius: float, c_min: float, c_max: float) -> tuple[dict | None, str | None]:
    """(params, None) when ``data`` (the parsed file) is usable, else (None, reason)."""
    if not isinstance(data, dict):
        return None, "not a JSON object"
    if data.get("format") != FORMAT:
        return None, f"format {data.get('format')!r}, expected {FORMAT}"
    if data.get("car") != car_name:
        return None, f"saved for car {data.get('car')!r}, this is {car_name!r}"
    params = data.get("params")
    if not isinstance(params, dict):
        return None, "no 'params' object"
    out: dict[str, float] = {}
    for k in PARAMS:
        v = params.get(k)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return None, f"params.{k}: not a number ({v!r})"
        v = float(v)
        if not math.isfinite(v):
            return None, f"params.{k}: not finite ({v!r})"
        out[k] = v
    lo, hi = R_BOUNDS[0] * nominal_radius, R_BOUNDS[1] * nominal_radius
    if not lo <= out["R"] <= hi:
        return None, f"params.R: {out['R']} m outside {lo:.4f}..{hi:.4f} m ({R_BOUNDS[0]}..{R_BOUNDS[1]} x nominal)"
    for k in ("C_af", "C_ar"):
        if not c_min <= out[k] <= c_max:
            return None, f"params.{k}: {out[k]} N/rad outside [{c_min}, {c_max}] (filter.c_min, filter.c_max)"
    return out, None


def load_learned(state_dir: str | os.PathLike | None, config: Any) -> dict | None:
    """The learned parameters of ``<state_dir>/learned.json`` for ``config``'s car, or None
    (no file, or a file that fails the checks: then a warning says why)."""
    if state_dir is None:
        return None
    p = Path(state_dir) / LEARNED_FILE
    try:
        text = p.read_text()
    except FileNotFoundError:
        return None
    except OSError as exc:
        log.warning("%s: cannot read learned parameters (%s); using the defaults", p, exc)
        return None
    try:
        data = json.loads(text)
    except ValueError as exc:
        log.warning("%s: not valid JSON (%s); using the defaults", p, exc)
        return None
    params, reason = check_learned(
        data, car_name=config.car.name, nominal_radius=config.car.wheel_speeds.nominal_radius,
        c_min=float(_get(config.filter, "c_min", 0.0)), c_max=float(_get(config.filter, "c_max", math.inf)))
    if params is None:
        log.warning("%s: ignored (%s); using the defaults", p, reason)
        return None
    log.info("%s: learned parameters R %.4f m, C_af %.0f N/rad, C_ar %.0f N/rad",
             p, params["R"], params["C_af"], params["C_ar"])
    return params


def save_learned(state_dir: str | os.PathLike, config: Any, params: dict, now: float | None = None) -> Path:
    """Write ``params`` ({R, C_af, C_ar}) atomically; returns the file's path. OSError passes
    to the caller (the daemon logs it and goes on)."""
    d = Path(state_dir)
    d.mkdir(parents=True, exist_ok=True)
    p = d / LEARNED_FILE
    body = {"format": FORMAT, "car": config.car.name,
            "saved_utc": time.time() if now is None else float(now),
            "params": {k: float(params[k]) for k in PARAMS}}
    tmp = p.with_name(p.name + ".tmp")
    with open(tmp, "w") as fh:
        json.dump(body, fh, indent=1, allow_nan=True)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, p)
    try:
        fd = os.open(d, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass  # some filesystems refuse fsync on a directory; the rename is done
    return p


__all__ = ["LEARNED_FILE", "R_BOUNDS", "check_learned", "load_learned", "save_learned"]
