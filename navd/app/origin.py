"""The origin of navd's local ENU plane: from configuration, else the first good fix, then
kept across restarts in the state directory (``<state_dir>/gnss_origin.json``) so that the
x/y of the state and the logs stay comparable from one run to the next."""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

from navd.app.persist import read_state_json, write_state_json
from navd.config import OriginConfig
from navd.errors import ConfigError
from navd.estimator.geo import LocalFrame

log = logging.getLogger("navd.gnss.origin")

ORIGIN_FILE = "gnss_origin.json"


def load_origin(state_dir: str | os.PathLike) -> LocalFrame | None:
    """The persisted origin, or None when there is none or it is unusable (then a warning says
    why, and a new one is taken from the next good fix: a corrupt file must not stop navd)."""
    p = Path(state_dir) / ORIGIN_FILE
    d = read_state_json(p, "GNSS origin")
    if d is None:
        return None
    vals = [d.get(k, 0.0 if k == "alt0" else None) for k in ("lat0", "lon0", "alt0")] if isinstance(d, dict) else None
    if vals is None or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                               for v in vals):
        log.warning("%s: GNSS origin ignored (not an object of finite lat0, lon0, alt0); starting fresh", p)
        return None
    try:
        return LocalFrame(*vals)
    except (ValueError, OverflowError) as exc:
        log.warning("%s: GNSS origin ignored (%s); starting fresh", p, exc)
        return None


def save_origin(state_dir: str | os.PathLike, frame: LocalFrame) -> Path:
    """Write the origin atomically (``navd.app.persist.write_state_json``)."""
    return write_state_json(Path(state_dir) / ORIGIN_FILE, frame.to_dict())


def resolve_origin(config_origin: OriginConfig | None, state_dir: str | os.PathLike | None) -> LocalFrame | None:
    """``gnss.origin`` if configured, else the persisted one, else None (the estimator takes
    the first good fix; save it with ``save_origin``)."""
    if config_origin is not None:
        try:
            return LocalFrame(float(config_origin.lat), float(config_origin.lon), float(config_origin.alt))
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"not a valid origin ({exc})", key="gnss.origin") from None
    if state_dir is None:
        return None
    return load_origin(state_dir)
