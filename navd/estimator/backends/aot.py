"""navd's kernels compiled ahead of time: numba's machine code, without numba at run time.

Why: systemd's ``MemoryDenyWriteExecute=yes`` forbids memory that is both writable and
executable, which a JIT needs, so the service could only run the estimator on numpy, about
five times the CPU of numba's code (systemd/README.md). ``navd build-kernels`` compiles the
numba backend's kernels (the very functions ``navd.estimator.backends.select`` binds, one source for every
backend) with numba's ahead-of-time compiler, ``numba.pycc``, into an ordinary extension
module beside navd's sources, ``navd/_kernels_aot.*.so``. Loading it is a plain ``dlopen`` of a
file: W^X allows that, and navd then imports neither numba nor llvmlite.

The module is stamped with a hash of the sources it was built from (``source_stamp``): a
module built from other sources (navd updated, the model edited) is refused with a warning
that says to build again, never run. ``navd.estimator.backends.select.get_kernels`` takes it as the ``aot``
backend: for ``auto`` when numba's JIT is off (``NAVD_NO_NUMBA=1``, as the unit sets it) or
unusable, before numpy; ``NAVD_NO_AOT=1`` leaves it out.

pycc compiles one signature per function and the functions it makes do not check the types of
their arguments (numba's JIT does, and compiles another version for another type). navd calls
its kernels only with the fixed-shape float64 arrays the estimator allocates once, in C order,
and Python floats and ints: ``ARGS`` below is that contract, and the tests run the estimator
on this backend against numba's JIT, number for number.
"""

from __future__ import annotations

import hashlib
import importlib
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

log = logging.getLogger("navd.kernels")

#: the module navd imports (``build`` writes it into navd's package directory)
MODULE = "navd._kernels_aot"
MODULE_NAME = MODULE.rsplit(".", 1)[1]
#: the build's stamp, also written beside the module (see ``build``)
STAMP_FILE = f"{MODULE_NAME}.stamp"

#: the sources compiled into the module: an edit of any of them makes a built module stale
SOURCES = ("estimator/model.py", "estimator/control.py", "estimator/backends/select.py", "estimator/layout.py",
           "estimator/backends/aot.py", "estimator/geo.py", "io/can/canpack.py", "io/candump.py")

# argument types, as numba spells them: 1-, 2- and 3-d C-ordered float64 arrays, a float, an int;
# and the int64 and uint8 arrays of the frame packer
_A1, _A2, _A3, _F, _I = "float64[::1]", "float64[:, ::1]", "float64[:, :, ::1]", "float64", "int64"
_I1, _I2, _U1 = "int64[::1]", "int64[:, ::1]", "uint8[::1]"

#: each kernel's arguments (the names of ``navd.estimator.backends.select``' docstring)
ARGS: dict[str, tuple[str, ...]] = {
    "f_and_jac": (_A1, _A1, _F, _A1, _A1, _A2),  # x, u, dt, p, x_out, F_out
    "h_pose": (_A1, _A1, _A1, _A1, _A2),  # x, u, p, z_out, H_out
    "h_gnss_position": (_A1, _A1, _A1, _A1, _A1, _A2),  # x, u, p, lever, z_out, H_out
    "h_gnss_velocity": (_A1, _A1, _A1, _A1, _A1, _A2),
    "h_course": (_A1, _A1, _A1, _A1, _A2),
    "h_speed": (_A1, _A1, _A1, _A1, _A2),
    "h_heading": (_A1, _A1, _A1, _A1, _A2),
    "clamp_state": (_A1, _F, _F, _F, _F, _F, _F),  # x, nominal_radius, c_min, c_max, max_slip, r_rel_*
    "derived": (_A1, _A1, _A1, _A1, _A2, _A1),  # x, u, p, lever, P, out
    "predict_cov": (_A1, _A2, _A2, _A2, _A2),  # x, P, F, Q, P_out
    "predict_step": (_A1, _A2, _A1, _F, _A1, _A1, _A2, _A1, _A2),  # x, P, u, dt, p, qdiag, F, x_out, P_out
    "update": (_A1, _A2, _A1, _A2, _A2, _A1, _A2, _A1),  # x, P, y, H, Rm, x_out, P_out, s_diag
    "chol_ok": (_A2,),  # P
    "controls": (_A1, _A1, _A1),  # h, k, u
    # x, P, h, t0, t, p, qdiag, qdiag_lock, k, u, F, x_tmp, P_tmp
    "predict_to": (_A1, _A2, _A1, _F, _F, _A1, _A1, _A1, _A1, _A1, _A2, _A1, _A2),
    # x, P, h, kind, t0, t, a, b, p, qdiag, qdiag_lock, k, u, F, x_tmp, P_tmp
    "apply_control": (_A1, _A2, _A1, _F, _F, _F, _F, _F, _A1, _A1, _A1, _A1, _A1, _A2, _A1, _A2),
    # x, P, h, t0, kinds, ts, avals, bvals, lo, hi, X, PP, HH, TB, acc, p, qdiag, qdiag_lock,
    # k, u, F, x_tmp, P_tmp
    "apply_entries": (_A1, _A2, _A1, _F, _A1, _A1, _A1, _A1, _I, _I, _A2, _A3, _A2, _A1, _A1, _A1, _A1, _A1,
                      _A1, _A1, _A2, _A1, _A2),
    "latlon_of_enu": (_A1, _A1, _A1),  # c, en, out
    "pack_frames": (_A1, _A2, _I2, _I2, _I1, _I1, _U1),  # vals, sigf, sigi, msgi, crc, counters, out
    # buf, lo, hi, hexval, t, ids, ext, dlc, d0, d1, chan, names
    "scan_candump": (_U1, _I, _I, _I1, _A1, _I1, _U1, _I1, _I1, _I1, _I1, _I1),
}


def package_dir() -> Path:
    """navd's package directory: ``SOURCES`` are named from it, and the module is built into it."""
    return Path(__file__).resolve().parents[2]


def source_stamp() -> int:
    """A 60-bit hash of ``SOURCES`` as they are now (what a built module must carry)."""
    h = hashlib.sha256()
    for name in SOURCES:
        h.update(name.encode() + b"\0" + (package_dir() / name).read_bytes())
    return int(h.hexdigest()[:15], 16)


def build(out_dir: str | os.PathLike | None = None, *, verbose: bool = False) -> Path:
    """Compile the kernels into ``MODULE``'s extension file in ``out_dir`` (default: navd's
    package directory) and return its path. Needs numba (navd's ``fast`` extra), setuptools
    and a C compiler; takes some 15-60 s. Raises ``navd.errors.EstimatorError`` saying what
    is missing or what failed."""
    from navd.errors import EstimatorError

    try:
        import numba
        from numba.pycc import CC
    except Exception as exc:  # noqa: BLE001 - ImportError, or numba failing under W^X
        raise EstimatorError(f"build-kernels needs numba (pip install 'navd[fast]'): {type(exc).__name__}: {exc}") \
            from exc
    from navd.estimator.backends import select as kernels

    out = Path(out_dir) if out_dir is not None else package_dir()
    jit = kernels._compile_with(numba)  # the numba backend's dispatchers, bound to their siblings
    cc = CC(MODULE_NAME)
    cc.verbose = verbose
    for name, args in ARGS.items():
        disp = getattr(jit, name)
        sig = tuple(numba.types.Array(getattr(numba.types, a.split("[")[0]), a.count(",") + 1, "C") if "[" in a
                    else getattr(numba.types, a) for a in args)
        disp.compile(sig)  # the JIT says the return type (and refuses a wrong table at once)
        ret = disp.overloads[sig].signature.return_type
        cc.export(name, ret(*sig))(disp.py_func)
    stamp = source_stamp()
    ns: dict = {}
    exec(f"def source_stamp():\n    return {stamp}\n", ns)  # noqa: S102 - a literal of ours
    cc.export("source_stamp", numba.types.int64())(ns["source_stamp"])
    t0 = time.monotonic()
    try:
        out.mkdir(parents=True, exist_ok=True)
        # built aside, then renamed into place: a navd running on the old file keeps its
        # mapping of it (writing over a loaded .so in place would change its code under it)
        with tempfile.TemporaryDirectory(dir=out, prefix=".build-kernels-") as tmp:
            cc.output_dir = tmp
            cc.compile()
            built = [p for p in Path(tmp).iterdir() if p.name.startswith(MODULE_NAME + ".")]
            if len(built) != 1:  # pragma: no cover - pycc writes the one extension file
                raise EstimatorError(f"build-kernels: {len(built)} files {MODULE_NAME}.* after compiling")
            path = out / built[0].name
            os.replace(built[0], path)
            # the stamp beside the module too: load() checks it before it maps the file, since
            # an extension module, once loaded, cannot be loaded again in that process
            (Path(tmp) / STAMP_FILE).write_text(f"{stamp:x}\n")
            os.replace(Path(tmp) / STAMP_FILE, out / STAMP_FILE)
    except EstimatorError:
        raise
    except Exception as exc:  # noqa: BLE001 - a compiler or linker missing, a disk full...
        raise EstimatorError(f"build-kernels: compiling {MODULE_NAME} into {out} failed: "
                             f"{type(exc).__name__}: {exc}") from exc
    log.info("built %s in %.0f s", path, time.monotonic() - t0)
    return path


def _stale(where: object, built: int, stamp: int) -> None:
    log.warning("%s was built from other sources (stamp %x, these are %x): not used; run "
                "navd build-kernels again", where, built, stamp)


def load() -> object | None:
    """The built module, or None: not built, or built from other sources (with a warning),
    or ``NAVD_NO_AOT=1``."""
    if os.environ.get("NAVD_NO_AOT", "") not in ("", "0"):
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


__all__ = ["ARGS", "MODULE", "SOURCES", "build", "load", "source_stamp"]
