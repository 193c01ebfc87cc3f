"""``navd build-kernels [--out DIR]``: compile the estimator's kernels ahead of time.

For a car computer whose navd runs under systemd: the unit's ``MemoryDenyWriteExecute=yes``
leaves numba's JIT no memory to run in, and the estimator falls back to numpy at about five
times the CPU. This builds numba's machine code once, at install, into an extension module
beside navd's sources (``navd.estimator.backends.aot``); the service loads it as any extension is loaded. Run it
again after every update of navd: a module built from other sources is never used.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path


def build(out_dir: str | os.PathLike | None = None, *, verbose: bool = False) -> Path:
    """Everything navd runs compiled, into one module: the estimator's kernels, and the io
    helpers (the state frames' packer, on the daemon's per-step path; the replay's candump
    scanner), each helper's function and argument types declared beside it."""
    from navd.estimator.backends import aot
    from navd.io import candump_scan
    from navd.io.can import canpack

    return aot.build(out_dir, verbose=verbose, also={"pack_frames": (canpack.pack_frames, canpack.ARGS),
                                                     "scan_candump": (candump_scan.scan_lines, candump_scan.ARGS)})


def _run(args: argparse.Namespace) -> int:
    from navd.estimator.backends import compiled

    where = args.out or compiled.package_dir()
    print(f"compiling navd's kernels ahead of time into {where} (numba.pycc; 15-60 s) ...", flush=True)
    t0 = time.monotonic()
    path = build(args.out, verbose=args.verbose)
    print(f"built {path} in {time.monotonic() - t0:.0f} s (stamp {compiled.source_stamp():x}); "
          f"navd uses it when numba's JIT is off (NAVD_NO_NUMBA=1, as the systemd unit sets it)")
    return 0


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "build-kernels",
        help="compile the estimator's kernels ahead of time (for systemd's W^X)",
        description=__doc__.split("\n\n", 1)[1].rsplit("\n", 1)[0] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", metavar="DIR", default=None,
                        help="write the module here instead of navd's package directory "
                             "(navd only loads it from there)")
    parser.add_argument("-v", "--verbose", action="store_true", help="print the compiler's steps")
    parser.set_defaults(func=_run)
