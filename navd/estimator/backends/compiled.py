"""navd's compiled code, wherever it comes from: numba's JIT where navd may run it, else the
module ``navd build-kernels`` built ahead of time (``aot``), else nothing (the caller's Python
or numpy path, which gives the same numbers).

One place for the estimator's kernels and the io helpers (the candump scanner, the frame
packer) alike: one ``NAVD_NO_NUMBA`` / ``NAVD_NO_AOT`` switch, one attempt to import numba per
process (under systemd's W^X it raises, said once), one stamp check of the built module. It
imports nothing of navd, so the io helpers take it without the estimator; it lives here
because the estimator imports only itself (tests/test_code_layout.py).
"""

from __future__ import annotations

import hashlib
import importlib
import logging
import os
import sys
from pathlib import Path
from typing import Callable

log = logging.getLogger("navd.kernels")

#: numba's options for every function navd compiles. error_model="numpy": a division by zero
#: gives inf/nan instead of raising, which spares a branch per division (2 us of the 5 us of an
#: update); every division has a guarded denominator, and the finiteness checks after each
#: step catch anything that slips through
JIT_OPTIONS = {"cache": True, "fastmath": False, "nogil": True, "error_model": "numpy"}

#: the module ``navd build-kernels`` builds into navd's package directory
MODULE = "navd._kernels_aot"
MODULE_NAME = MODULE.rsplit(".", 1)[1]
#: the build's stamp, also written beside the module
STAMP_FILE = f"{MODULE_NAME}.stamp"
#: the sources compiled into the module: an edit of any of them makes a built module stale
SOURCES = ("estimator/model.py", "estimator/control.py", "estimator/layout.py", "estimator/geo.py",
           "estimator/backends/jit.py", "estimator/backends/aot.py", "estimator/backends/compiled.py",
           "io/can/canpack.py", "io/candump_scan.py")


def _off(var: str) -> bool:
    return os.environ.get(var, "") not in ("", "0")


_NUMBA: object | None = None
_NUMBA_TRIED = False


def numba() -> object | None:
    """The numba module, or None: not installed, ``NAVD_NO_NUMBA=1``, or unusable (said once)."""
    global _NUMBA, _NUMBA_TRIED
    if not _NUMBA_TRIED:
        _NUMBA_TRIED = True
        if not _off("NAVD_NO_NUMBA"):
            try:
                import numba as nb

                _NUMBA = nb
            except ImportError:
                pass
            except Exception as exc:  # noqa: BLE001 - any failure here must leave navd on numpy
                # e.g. under systemd's MemoryDenyWriteExecute=yes llvmlite cannot map executable
                # memory and the import itself raises; or numba's cache finds no writable folder
                log.warning("numba unusable (%s: %s): the estimator runs on the kernels navd build-kernels "
                            "built, else on numpy", type(exc).__name__, exc)
    return _NUMBA


def jit(fn: Callable) -> Callable | None:
    """``fn`` compiled by numba's JIT (at its first call, from numba's disk cache when it can),
    or None when numba is not there."""
    nb = numba()
    return None if nb is None else nb.njit(**JIT_OPTIONS)(fn)  # type: ignore[attr-defined]


def package_dir() -> Path:
    """navd's package directory: ``SOURCES`` are named from it, and the module is built into it."""
    return Path(__file__).resolve().parents[2]


def source_stamp() -> int:
    """A 60-bit hash of ``SOURCES`` as they are now (what a built module must carry)."""
    h = hashlib.sha256()
    for name in SOURCES:
        h.update(name.encode() + b"\0" + (package_dir() / name).read_bytes())
    return int(h.hexdigest()[:15], 16)


def _stale(where: object, built: int, stamp: int) -> None:
    log.warning("%s was built from other sources (stamp %x, these are %x): not used; run "
                "navd build-kernels again", where, built, stamp)


def load() -> object | None:
    """The built module, or None: not built, or built from other sources (with a warning),
    or ``NAVD_NO_AOT=1``."""
    if _off("NAVD_NO_AOT"):
        return None
    stamp = source_stamp()
    try:
        built_stamp = int((package_dir() / STAMP_FILE).read_text().strip(), 16)
    except (OSError, ValueError):
        return None  # not built (or a build that did not finish)
    if built_stamp != stamp:
        _stale(package_dir() / MODULE_NAME, built_stamp, stamp)
        return None
    try:
        mod = importlib.import_module(MODULE)
    except ImportError:
        return None
    except Exception as exc:  # noqa: BLE001 - a broken file must leave navd on numpy
        log.warning("%s unusable (%s: %s): run navd build-kernels again", MODULE, type(exc).__name__, exc)
        return None
    built = mod.source_stamp()
    if built != stamp:  # a module swapped under its stamp file
        _stale(getattr(mod, "__file__", MODULE), built, stamp)
        sys.modules.pop(MODULE, None)
        return None
    return mod


_AOT: object | None = None
_AOT_TRIED = False


def aot_module() -> object | None:
    """``load()``, once per process (its warnings said once)."""
    global _AOT, _AOT_TRIED
    if not _AOT_TRIED:
        _AOT_TRIED = True
        _AOT = load()
    return _AOT


def aot(name: str) -> Callable | None:
    """The built module's function ``name``, or None when there is no usable module."""
    return getattr(aot_module(), name, None)


__all__ = ["JIT_OPTIONS", "MODULE", "SOURCES", "aot", "aot_module", "jit", "load", "numba", "source_stamp"]
