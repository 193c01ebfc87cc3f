"""The DBC side of a config: loading a DBC (bounded, cached) and checking that every message and
signal a car profile names is in its DBC, and navd's own messages in the output DBC."""

from __future__ import annotations

import functools
import stat
from pathlib import Path
from typing import Any, Union

from navd.config.reasons import unknown
from navd.errors import ConfigError
from navd.textsafe import printable

#: navd's own output messages, as named in ``dbc/navd.dbc``; frame id = ``output.base_id`` +
#: index here, unless ``output.ids`` overrides it
OUTPUT_MESSAGES: tuple[str, ...] = (
    "NAVD_POS_LOCAL",
    "NAVD_POS_LAT",
    "NAVD_POS_LON",
    "NAVD_MOTION",
    "NAVD_TYRE_PARAMS",
    "NAVD_TYRE_FORCES",
    "NAVD_UNCERTAINTY",
    "NAVD_ALERTS",
    "NAVD_STATUS",
)

#: the repository's ``dbc/`` directory (navd's own DBC is shipped there)
DBC_DIR = Path(__file__).resolve().parents[2] / "dbc"
#: bytes: the largest DBC navd reads (opendbc's largest is about 1 MB)
MAX_DBC_BYTES = 16 * 1024 * 1024


@functools.lru_cache(maxsize=16)
def _load_dbc_cached(path: str, mtime_ns: int) -> Any:
    import cantools

    # strict=False: real DBCs (opendbc) have overlapping signals in messages navd never reads
    return cantools.database.load_file(path, strict=False)


def load_dbc(path: Path) -> Any:
    """Load a DBC once (cached by path and modification time); raises ConfigError if it fails."""
    try:
        st = path.stat()
    except OSError as exc:
        raise ConfigError(f"DBC file not found: {printable(str(path))} ({exc.strerror})", key="dbc") from None
    if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_DBC_BYTES:
        why = "not a regular file" if not stat.S_ISREG(st.st_mode) else f"more than {MAX_DBC_BYTES} bytes"
        raise ConfigError(f"cannot load DBC {printable(str(path))}: {why}", key="dbc")
    try:
        return _load_dbc_cached(str(path), st.st_mtime_ns)
    except Exception as exc:  # cantools raises several unrelated types on a bad file
        raise ConfigError(f"cannot load DBC {printable(str(path))}: {printable(str(exc), 300)}", key="dbc") from None


def find_message(db: Any, ref: Union[str, int]) -> Any:
    """The cantools message named ``ref`` (or with frame id ``ref``); KeyError if absent."""
    if isinstance(ref, int):
        return db.get_message_by_frame_id(ref)
    return db.get_message_by_name(ref)


def check_car_dbc(car: Any) -> None:
    """The messages and signals the profile (a CarConfig) names exist in its DBC, and checksums
    sit in the last byte (where navd.io.can.checksums computes them)."""
    db = load_dbc(car.dbc)
    inputs: list[tuple[str, Any]] = [("steering", car.steering), ("wheel_speeds", car.wheel_speeds)]
    if car.gnss_can is not None:
        inputs.append(("gnss_can", car.gnss_can))
    for section, cfg in inputs:
        try:
            msg = find_message(db, cfg.message)
        except KeyError:
            names = [m.name for m in db.messages]
            raise ConfigError(
                unknown(f"message in {car.dbc.name}", cfg.message, names), key=f"{section}.message"
            ) from None
        _check_signals(section, cfg, msg, car.dbc.name)


def _check_signals(section: str, cfg: Any, msg: Any, dbc_name: str) -> None:
    """Every signal of input ``section`` is in ``msg``; a checksum is the 8 bits of the last byte."""
    known = [s.name for s in msg.signals]

    def need(name: str, key: str) -> Any:
        if name not in known:
            raise ConfigError(unknown(f"signal of {msg.name} in {dbc_name}", name, known), key=f"{section}.{key}")
        return msg.get_signal_by_name(name)

    if section == "wheel_speeds":
        for wheel, sig in cfg.signals.items():
            need(sig, f"signals.{wheel}")
    elif section == "gnss_can":
        for key in ("lat", "lon", "accuracy"):
            if getattr(cfg, key):
                need(getattr(cfg, key), key)
    else:
        need(cfg.signal, "signal")
        for i, sig in enumerate(cfg.extra_signals):
            need(sig, f"extra_signals[{i}]")
    for i, sig in enumerate(getattr(cfg, "fault_signals", ())):
        need(sig, f"fault_signals[{i}]")
    if getattr(cfg, "counter", None):
        need(cfg.counter, "counter")
    if getattr(cfg, "checksum", None):
        s = need(cfg.checksum, "checksum")
        if s.length != 8 or _byte_of(s) != msg.length - 1:
            raise ConfigError(f"checksum signal {s.name} of {msg.name} must be the 8 bits of the last byte",
                              key=f"{section}.checksum")


def _byte_of(sig: Any) -> int:
    """Byte index holding an 8-bit, byte-aligned signal (-1 if it is not byte-aligned)."""
    if sig.start % 8 != (7 if sig.byte_order == "big_endian" else 0):
        return -1
    return sig.start // 8


def check_output_ids(car: Any, output: Any) -> None:
    """navd transmits only on its own ids: none of them may be an id it listens to."""
    db = load_dbc(car.dbc)
    listened = {}
    for section, ref in (("steering", car.steering.message), ("wheel_speeds", car.wheel_speeds.message)):
        listened[find_message(db, ref).frame_id] = section
    for name, fid in output.frame_ids.items():
        if fid in listened:
            raise ConfigError(
                f"frame id 0x{fid:X} of {name} is the car's {listened[fid]} message",
                key="output.base_id" if name not in output.ids else f"output.ids.{name}",
            )


def check_output_dbc(output: Any) -> None:
    """The output DBC (an OutputConfig's) loads and holds every message in OUTPUT_MESSAGES."""
    path = output.dbc_path
    try:
        db = load_dbc(path)
    except ConfigError as exc:
        raise ConfigError(exc.reason, key="output.dbc") from None
    names = {m.name for m in db.messages}
    for name in OUTPUT_MESSAGES:
        if name not in names:
            raise ConfigError(f"{path.name} lacks message {name}", key="output.dbc")
