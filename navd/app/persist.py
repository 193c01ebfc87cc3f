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

Both state files (this one and ``navd.app.origin``'s ``gnss_origin.json``) are read by
``read_state_json`` and written by ``write_state_json``: whatever is at the path (any bytes, any
size, a FIFO, a device, a symlink to ``/dev/zero``) the reader returns None with a warning, in
bounded time and memory, and navd starts fresh.
"""

from __future__ import annotations

import json
import logging
import math
import os
import stat
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from navd.textsafe import printable

if TYPE_CHECKING:  # the daemon has loaded the config; state files alone need not import it
    from navd.config import Config

log = logging.getLogger("navd.persist")

LEARNED_FILE = "learned.json"
FORMAT = 1
#: R must lie within these fractions of the nominal radius
R_BOUNDS = (0.7, 1.3)
PARAMS = ("R", "C_af", "C_ar")
#: the largest state file read (bytes): a learned.json is ~150 bytes, an origin ~70
MAX_STATE_BYTES = 64 * 1024


def read_state_json(path: str | os.PathLike, what: str) -> Any | None:
    """The parsed JSON of the state file ``path``, or None: no file (silently), or anything
    else that is not a regular file of at most MAX_STATE_BYTES bytes of UTF-8 JSON (a warning
    naming the file, ``what`` it holds, and the reason).

    Opened with O_NONBLOCK and checked with fstat before a byte is read: a FIFO would block
    an open for reading until a writer comes, and a device (``/dev/zero``) never ends. At most
    MAX_STATE_BYTES + 1 bytes are read. A nesting too deep for the JSON parser
    (``[`` x 100000) is a RecursionError, caught here like any parse error."""
    p = Path(path)

    def bad(reason: str) -> None:
        log.warning("%s: %s ignored (%s); starting fresh", p, what, reason)

    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except FileNotFoundError:
        return None
    except OSError as exc:
        bad(f"cannot open: {exc.strerror or exc}")
        return None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            bad(f"not a regular file but {_file_type(st.st_mode)}")
            return None
        if st.st_size > MAX_STATE_BYTES:
            bad(f"{st.st_size} bytes, more than {MAX_STATE_BYTES}")
            return None
        chunks, n = [], 0
        while n <= MAX_STATE_BYTES:
            b = os.read(fd, MAX_STATE_BYTES + 1 - n)
            if not b:
                break
            chunks.append(b)
            n += len(b)
    except OSError as exc:
        bad(f"cannot read: {exc.strerror or exc}")
        return None
    finally:
        os.close(fd)
    if n > MAX_STATE_BYTES:  # grew while being read
        bad(f"more than {MAX_STATE_BYTES} bytes")
        return None
    try:
        text = b"".join(chunks).decode("utf-8")
    except UnicodeDecodeError as exc:
        bad(f"not UTF-8 (byte {exc.start})")
        return None
    try:
        data = json.loads(text)
        if data is None:  # None is this function's "nothing": a file holding null is said
            bad("JSON null")
        return data
    except RecursionError:
        bad("not valid JSON (nested too deep)")
    except ValueError as exc:  # JSONDecodeError; an integer of more than 4300 digits
        bad(f"not valid JSON ({printable(str(exc), 120)})")
    return None


def _file_type(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return f"of type 0o{stat.S_IFMT(mode):o}"


def write_state_json(path: str | os.PathLike, body: Any, *, indent: int | None = None) -> Path:
    """Write ``body`` as JSON to ``path`` atomically: a temporary file beside it (whatever was
    at the temporary name is removed first, and the new one is created exclusively, not
    following a symlink: a FIFO or a link planted there must not block or redirect the write),
    fsync, rename, fsync of the directory. OSError passes to the caller."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    try:
        os.unlink(tmp)
    except FileNotFoundError:
        pass
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    with os.fdopen(fd, "w") as fh:
        json.dump(body, fh, indent=indent, allow_nan=True)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, p)
    try:
        dfd = os.open(p.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass  # some filesystems refuse fsync on a directory; the rename is done
    return p


def check_learned(data: Any, *, car_name: str, nominal_radius: float, c_min: float, c_max: float) -> tuple[dict | None, str | None]:
    """(params, None) when ``data`` (the parsed file) is usable, else (None, reason)."""
    if not isinstance(data, dict):
        return None, "not a JSON object"
    if data.get("format") != FORMAT:
        return None, f"format {printable(repr(data.get('format')), 40)}, expected {FORMAT}"
    if data.get("car") != car_name:
        return None, f"saved for car {printable(repr(data.get('car')), 80)}, this is {car_name!r}"
    params = data.get("params")
    if not isinstance(params, dict):
        return None, "no 'params' object"
    out: dict[str, float] = {}
    for k in PARAMS:
        v = params.get(k)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return None, f"params.{k}: not a number ({printable(repr(v), 40)})"
        try:
            v = float(v)
        except OverflowError:  # an int beyond the floats
            v = math.inf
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


def load_learned(state_dir: str | os.PathLike | None, config: Config) -> dict | None:
    """The learned parameters of ``<state_dir>/learned.json`` for ``config``'s car, or None
    (no file, or a file that fails the checks: then a warning says why)."""
    if state_dir is None:
        return None
    p = Path(state_dir) / LEARNED_FILE
    data = read_state_json(p, "learned parameters")
    if data is None:
        return None
    params, reason = check_learned(
        data, car_name=config.car.name, nominal_radius=config.car.wheel_speeds.nominal_radius,
        c_min=config.filter.c_min, c_max=config.filter.c_max)
    if params is None:
        log.warning("%s: ignored (%s); using the defaults", p, reason)
        return None
    log.info("%s: learned parameters R %.4f m, C_af %.0f N/rad, C_ar %.0f N/rad",
             p, params["R"], params["C_af"], params["C_ar"])
    return params


def save_learned(state_dir: str | os.PathLike, config: Config, params: dict, now: float | None = None) -> Path:
    """Write ``params`` ({R, C_af, C_ar}) atomically; returns the file's path. OSError passes
    to the caller (the daemon logs it and goes on)."""
    body = {"format": FORMAT, "car": config.car.name,
            "saved_utc": time.time() if now is None else float(now),
            "params": {k: float(params[k]) for k in PARAMS}}
    return write_state_json(Path(state_dir) / LEARNED_FILE, body, indent=1)


__all__ = ["LEARNED_FILE", "MAX_STATE_BYTES", "R_BOUNDS", "check_learned", "load_learned", "read_state_json",
           "save_learned", "write_state_json"]
