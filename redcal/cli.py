"""The ``redcal`` command line: a thin layer over the estimation library.

Exit status: 0 ok, 1 failed calibration (``CalibrationError``), 2 bad input (``InputError``,
or a file that cannot be read or written; no traceback, the message names the file, row and
column or the parameter), 3 a bug in redcal (any other exception; its traceback follows).
Library messages spell options in Python (``fix=["l_post"]``); they are shown here as flags.
"""

from __future__ import annotations

import argparse
import re
import sys
import traceback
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


# the library's Python spellings of options: name=["a", "b"], name="value", name=True, name=
_SPELLING = re.compile(r'\b([a-z][a-z_]*)=(\[[^\]]*\]|"[^"]*"|True\b|(?![\w\[("]))')


def _flags(message: str, flags: frozenset[str], dependent: tuple[str, ...] = ()) -> str:
    """``message`` with the library's Python spellings of the command's options as flags:
    ``fix=["a", "b"]`` -> ``--fix a --fix b``, ``prior="tolerances"`` -> ``--prior
    tolerances``, ``replicate=True`` -> ``--replicate``, ``grid=`` -> ``--grid``."""
    from redcal.estimation.errors import fix_hint

    if dependent and "--fix" in flags:
        message = message.replace(fix_hint(dependent), " ".join(f"--fix {n}" for n in dependent))

    def flag(m: re.Match) -> str:
        name, value = m.group(1), m.group(2)
        option = "--" + name.replace("_", "-")
        if option not in flags:
            return m.group(0)
        if value.startswith("["):  # ["a", "b"] or ['a', 'b']: the quoted names
            return " ".join(f"{option} {n}" for n in re.findall(r"[\"']([^\"']*)[\"']", value))
        if value.startswith('"'):
            return f"{option} {value[1:-1]}"
        return option

    return _SPELLING.sub(flag, message)


def _options(parser: argparse.ArgumentParser, command: str) -> frozenset[str]:
    """The option strings of ``command``'s sub-parser."""
    for action in parser._subparsers._group_actions:
        if isinstance(action, argparse._SubParsersAction):
            return frozenset(action.choices[command]._option_string_actions)
    return frozenset()


def main(argv: list[str] | None = None) -> int:
    from redcal.estimation.errors import CalibrationError, InputError

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_usage(sys.stderr)
        print("redcal: error: give a command (redcal --help lists them)", file=sys.stderr)
        return 2
    flags = _options(parser, args.command)

    def warning(message, category, filename, lineno, file=None, line=None):
        print(f"redcal: warning: {_flags(str(message), flags)}", file=sys.stderr)

    warnings.showwarning = warning
    name = f"redcal {args.command}"
    try:
        return int(args.run(args) or 0)
    except CalibrationError as exc:
        msg = _flags(str(exc), flags, getattr(exc, "dependent", ()))
        print(f"{name}: calibration failed: {msg}", file=sys.stderr)
        return 1
    except (InputError, OSError) as exc:  # an unreadable or unwritable file is bad input too
        msg = _flags(str(exc), flags, getattr(exc, "dependent", ()))
        print(f"{name}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        print(
            f"{name}: error: this is a bug in redcal: {type(exc).__name__}: {exc} (please "
            "report it with the traceback below)",
            file=sys.stderr,
        )
        traceback.print_exc(file=sys.stderr)
        return 3


if __name__ == "__main__":
    raise SystemExit(main())
