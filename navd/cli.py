"""navd's command line: one module per command in ``navd.commands`` (cantools' layout), each
with ``add_subparser(subparsers)`` that registers its parser and sets ``func(args) -> int``.
An error of navd's exception tree prints as ``error: ...`` and exits with the error's status
(``--debug`` adds the traceback), so no command handles exit codes itself.
"""

from __future__ import annotations

import argparse
import logging
import sys

from navd import __version__
from navd.commands import (build_kernels, check_config, demo, evaluate, install_service, replay, review, run,
                           sim)
from navd.errors import NavdError

#: the command modules, in the order ``navd --help`` lists them
COMMANDS = (demo, run, replay, sim, evaluate, review, check_config, install_service, build_kernels)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="navd",
        description=(
            "navd: vehicle navigation from CAN (steering, wheel speeds) and GNSS, fused in the "
            "Julier & Durrant-Whyte 8-state extended Kalman filter."
        ),
        epilog="Run 'navd COMMAND --help' for a command's options.",
    )
    parser.add_argument("--version", action="version", version=f"navd {__version__}")
    parser.add_argument("--debug", action="store_true", help="print tracebacks and debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS:
        module.add_subparser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.debug else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except NavdError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
