"""navd's compiled code built ahead of time: numba's machine code, without numba at run time.

systemd's ``MemoryDenyWriteExecute=yes`` forbids the writable and executable memory a JIT needs.
``navd build-kernels`` compiles what the service runs compiled (the estimator's kernels, the very
dispatchers ``jit`` binds, and the io helpers it hands to ``build``: the frame packer, the
candump scanner) with ``numba.pycc`` into one extension module beside navd's sources, stamped
with a hash of the sources it was built from; ``compiled.load`` maps it (a plain ``dlopen``,
which W^X allows) and refuses a module of other sources. pycc compiles one signature per
function and does not check argument types: ``ARGS`` (and each io helper's own) is the contract."""

from __future__ import annotations

import logging
import os
import tempfile
import time
from pathlib import Path
from typing import Callable, Mapping

from navd.estimator.backends.compiled import JIT_OPTIONS, MODULE_NAME, STAMP_FILE, package_dir, source_stamp

log = logging.getLogger("navd.kernels")

# argument types, as numba spells them: 1-, 2- and 3-d C-ordered float64 arrays, a float, an int
_A1, _A2, _A3, _F, _I = "float64[::1]", "float64[:, ::1]", "float64[:, :, ::1]", "float64", "int64"

#: each estimator kernel's arguments (the fields of ``select.Kernels``)
ARGS: dict[str, tuple[str, ...]] = {
    "f_and_jac": (_A1, _A1, _F, _A1, _A1, _A2),  # x, u, dt, p, x_out, F_out
    "h_pose": (_A1, _A1, _A1, _A1, _A2),  # x, u, p, z_out, H_out
    "h_gnss_position": (_A1, _A1, _A1, _A1, _A1, _A2),  # x, u, p, lever, z_out, H_out
    "h_gnss_velocity": (_A1, _A1, _A1, _A1, _A1, _A2),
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
}


def build(out_dir: str | os.PathLike | None = None, *, verbose: bool = False,
          also: Mapping[str, tuple[Callable, tuple[str, ...]]] | None = None) -> Path:
    """Compile the estimator's kernels, and ``also``'s functions (export name: the function and
    its argument types; ``navd build-kernels`` gives the io helpers), into ``compiled.MODULE``'s extension
    file in ``out_dir`` (default: navd's package directory) and return its path. Needs numba
    (navd's ``fast`` extra), setuptools and a C compiler; takes some 15-60 s. Raises
    ``navd.errors.EstimatorError`` saying what is missing or what failed."""
    from navd.errors import EstimatorError

    try:
        import numba
        from numba.pycc import CC
    except Exception as exc:  # noqa: BLE001 - ImportError, or numba failing under W^X
        raise EstimatorError(f"build-kernels needs numba (pip install 'navd[fast]'): {type(exc).__name__}: {exc}") \
            from exc
    from navd.estimator.backends.jit import compile_kernels

    out = Path(out_dir) if out_dir is not None else package_dir()
    kernels = compile_kernels(numba)  # the numba backend's dispatchers, bound to their siblings
    njit = numba.njit(**JIT_OPTIONS)
    exports = {name: (kernels[name], args) for name, args in ARGS.items()}
    exports.update({name: (njit(fn), args) for name, (fn, args) in (also or {}).items()})
    cc = CC(MODULE_NAME)
    cc.verbose = verbose
    for name, (disp, args) in exports.items():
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


__all__ = ["ARGS", "build"]
