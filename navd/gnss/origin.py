"""The origin of navd's local ENU plane: from configuration, else the first good fix, then
kept across restarts in the state directory (``<state_dir>/gnss_origin.json``) so that the
x/y of the state and the logs stay comparable from one run to the next."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from ..geo import LocalFrame

ORIGIN_FILE = "gnss_origin.json"


def _get(cfg: Any, key: str, default: Any = None) -> Any:
    if isinstance(cfg, Mapping):
        return cfg.get(key, default)
    return getattr(cfg, key, default)


def load_origin(state_dir: str | os.PathLike) -> LocalFrame | None:
    """The persisted origin, or None when there is none or it is unreadable (then a new one
    is taken from the next good fix: a corrupt file must not stop navd)."""
    p = Path(state_dir) / ORIGIN_FILE
    try:
        d = json.loads(p.read_text())
        return LocalFrame(float(d["lat0"]), float(d["lon0"]), float(d.get("alt0", 0.0)))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def save_origin(state_dir: str | os.PathLike, frame: LocalFrame) -> Path:
    """Write the origin atomically (temporary file, fsync, rename)."""
    d = Path(state_dir)
    d.mkdir(parents=True, exist_ok=True)
    p = d / ORIGIN_FILE
    tmp = p.with_suffix(".json.tmp")
    with open(tmp, "w") as fh:
        json.dump(frame.to_dict(), fh)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, p)
    return p


def resolve_origin(config_origin: Any, state_dir: str | os.PathLike | None) -> LocalFrame | None:
    """``gnss.origin`` ({lat, lon, alt}) if configured, else the persisted one, else None
    (the estimator takes the first good fix; save it with ``save_origin``)."""
    if config_origin is not None:
        lat, lon = _get(config_origin, "lat"), _get(config_origin, "lon")
        alt = _get(config_origin, "alt", 0.0) or 0.0
        try:
            return LocalFrame(float(lat), float(lon), float(alt))
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"not a valid origin ({exc})", key="gnss.origin") from None
    if state_dir is None:
        return None
    return load_origin(state_dir)
