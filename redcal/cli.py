"""The ``redcal`` command line: a thin layer over the estimation library.

Exit status: 0 ok, 1 failed calibration, 2 bad input (no traceback, the message names the
file, row and column or the parameter).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from importlib import import_module

from redcal import __version__
from redcal.commands import NAMES


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="redcal",
        description="Geometry calibration of precision manipulators by the redundancy-matrix "
        "method (Meyer & van Eijk) on GTSAM factor graphs.",
        epilog="example:\n  redcal demo\n  redcal calibrate data/tetra2dof_demo.csv --fix l_post",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"redcal {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in NAMES:
        import_module(f"redcal.commands.{name}").register(sub)
    return parser


def _warning(message, category, filename, lineno, file=None, line=None):
    print(f"redcal: warning: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    from redcal.estimation.errors import CalibrationError, InputError

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_usage(sys.stderr)
        print("redcal: error: give a command (redcal --help lists them)", file=sys.stderr)
        return 2
    warnings.showwarning = _warning
    try:
        return int(args.run(args) or 0)
    except CalibrationError as exc:
        from redcal.commands.common import flag_hint

        print(f"redcal {args.command}: calibration failed: {exc}{flag_hint(exc)}", file=sys.stderr)
        return 1
    except (InputError, ValueError, KeyError, OSError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
        print(f"redcal {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
