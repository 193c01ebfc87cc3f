"""navd's command line: one module per command in ``navd.commands`` (cantools' layout).

Each command module has ``add_subparser(subparsers)`` which registers its parser and sets
``func(args) -> int``. Errors from navd's exception tree print as ``error: ...`` and exit with
the error's status; ``--debug`` adds the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from navd import __version__
from navd.errors import NavdError

#: the command modules, in the order ``navd --help`` lists them
COMMANDS = (
    "demo",
    "run",
    "replay",
    "sim",
    "evaluate",
    "review",
    "check_config",
    "install_service",
    "build_kernels",
)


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
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"navd.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"navd.commands.{name}":
                continue  # command not built yet
            raise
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
