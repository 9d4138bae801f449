"""Flags and helpers shared by the commands, so that every command spells them alike."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from redcal.estimation.mechanism import Mechanism
    from redcal.estimation.problem import Problem

BUILTIN = (
    "tetra2dof",
    "planar2r",
    "hexapod",
    "tripod",
    "fivebar",
    "delta",
    "ur5dh",
)  # listed in --help; redcal.estimation.mechanisms.BUILTIN is the registry


def _input_error(message: str) -> Exception:
    from redcal.estimation.io import InputError

    return InputError(message)


class Formatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the example's line breaks; shows a flag's default when it has a real one."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or action.default in (None, [], False, argparse.SUPPRESS):
            return text
        return text + " (default: %(default)s)"


def command(sub, name: str, help: str, example: str) -> argparse.ArgumentParser:
    """A sub-command whose --help ends with an example."""
    return sub.add_parser(
        name,
        help=help.replace("%", "%%"),  # argparse %-formats a sub-command's help
        description=help,
        epilog=f"example:\n  {example}",
        formatter_class=Formatter,
    )


def add_model(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model",
        default="tetra2dof",
        metavar="MODEL",
        help=f"mechanism: a built-in name ({', '.join(BUILTIN)}), a Python file defining "
        "build() (mech.py), package.module:function, an installed plugin's name, or a model "
        "file (model.toml)",
    )


def add_model_of_record(p: argparse.ArgumentParser) -> None:
    """--model for commands that re-open the model a file records: needed (and checked
    against the recorded spec and hash) only when that model is Python code, which a data file
    never runs by itself."""
    p.add_argument(
        "--model",
        default=None,
        metavar="MODEL",
        help="the model the input file records, when it is a Python file or module:function "
        "(a file never runs code by itself); built-ins, model files and plugins are re-opened "
        "from the file",
    )


def model_arg(args) -> Mechanism | None:
    """The model the user named with --model (None when not given)."""
    if getattr(args, "model", None) is None:
        return None
    from redcal.estimation.models import load_model

    return load_model(args.model)


def add_noise(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--sigma-a",
        type=float,
        default=None,
        help="actuator reading std [mm or rad] (default: the model's reference scenario)",
    )
    p.add_argument(
        "--sigma-s",
        type=float,
        default=None,
        help="sensor reading std [mm] (default: the model's reference scenario)",
    )


def add_parameters(p: argparse.ArgumentParser, prior: bool = True) -> None:
    p.add_argument(
        "--fix",
        nargs="+",
        action="extend",
        default=[],
        metavar="NAME",
        help="parameters held at their nominal (or --geometry) values; 'auto' (calibrate) "
        "also fixes those the poses cannot identify (identify's dependent parameters)",
    )
    p.add_argument(
        "--extra-params",
        nargs="+",
        action="extend",
        default=[],
        metavar="NAME",
        help="optional parameters to estimate too (e.g. off_sx off_sy off_sz)",
    )
    p.add_argument(
        "--geometry", type=Path, help="geometry file (JSON) to start from / hold fixed values"
    )
    if prior:
        p.add_argument(
            "--prior", help="'tolerances' or a prior file (JSON: names, mean, covariance)"
        )


def add_measurements(p: argparse.ArgumentParser, what: str, optional: bool = False) -> None:
    """The inputs of a calibration: a measurement file (``optional``: it may be left out),
    the model, the form, the parameter flags and the noise flags (calibrate and online)."""
    from redcal.estimation import FORMS

    p.add_argument(
        "file",
        type=Path,
        nargs="?" if optional else None,
        help=f"measurement file (.csv or .parquet){what}",
    )
    add_model(p)
    p.add_argument("--form", choices=FORMS, default="ml", help="forward-transform form")
    add_parameters(p)
    add_noise(p)


def add_outputs(p: argparse.ArgumentParser, report: bool = True) -> None:
    p.add_argument("--json", type=Path, metavar="OUT.json", help="write the result as JSON")
    if report:
        p.add_argument("--report", type=Path, metavar="DIR", help="write an HTML report to DIR")
    add_force(p)


def model_of(args) -> Mechanism:
    """The model that ``--model`` names (``redcal.estimation.models.load_model``)."""
    from redcal.estimation.models import load_model

    return load_model(args.model)


def sigmas(args, model: Mechanism) -> tuple[float, float]:
    sc = model.scenario or {}
    out = []
    for flag, key in (("sigma_a", "sigma_a"), ("sigma_s", "sigma_s")):
        v = getattr(args, flag)
        v = sc.get(key) if v is None else v
        if v is None:
            raise _input_error(f"--{flag.replace('_', '-')} is required for model {model.name}")
        if not v > 0 or v == float("inf"):
            raise _input_error(f"--{flag.replace('_', '-')} must be a positive number, got {v:g}")
        out.append(float(v))
    return out[0], out[1]


def check_names(model: Mechanism, names, flag: str) -> None:
    unknown = [n for n in names if n not in model.parameter_names]
    if unknown:
        raise _input_error(
            f"{flag}: unknown parameter(s) {', '.join(unknown)} for model {model.name}; "
            f"known: {', '.join(model.parameter_names)}"
        )


def add_force(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--force",
        action="store_true",
        help="overwrite existing output files and write into non-empty report folders "
        "(inputs are never overwritten)",
    )


def guard_outputs(args, inputs, files=(), folders=()) -> None:
    """Check the outputs before any work: an output that is one of the inputs is refused
    always; an existing output file, or a non-empty output folder, unless ``--force``. A
    folder that holds an input is refused too (its tables could land on the input)."""
    force = bool(getattr(args, "force", False))
    ins = {Path(p).resolve() for p in inputs if p is not None}
    for o in files:
        if o is None:
            continue
        o = Path(o)
        if o.resolve() in ins:
            raise _input_error(f"{o}: refusing to overwrite an input file; choose another path")
        if o.is_dir():
            raise _input_error(f"{o}: is a folder; give a file name")
        if o.exists() and not force:
            raise _input_error(f"{o}: exists; refusing to overwrite it (--force to replace it)")
    for d in folders:
        if d is None:
            continue
        d = Path(d)
        if d.exists() and not d.is_dir():
            raise _input_error(f"{d}: exists and is not a folder")
        inside = [i for i in ins if d.resolve() in i.parents]
        if inside:
            raise _input_error(
                f"{d}: holds the input {inside[0]}; write the report to another folder"
            )
        if d.is_dir() and any(d.iterdir()) and not force:
            raise _input_error(
                f"{d}: folder is not empty; refusing to write into it (--force to do so)"
            )
    outs = [Path(o).resolve() for o in (*files, *folders) if o is not None]
    if len(set(outs)) < len(outs):
        raise _input_error("two outputs are the same path; give each its own")


def emit_json(data: dict, path: Path | None, kind: str) -> None:
    """Write ``data`` as a record of ``kind`` (``estimation.records``) to ``path``, if given."""
    from redcal.estimation import records

    if path is not None:
        records.write(path, kind, data)
        print(f"wrote {path}", file=sys.stderr)


def add_ignore_columns(p) -> None:
    p.add_argument(
        "--ignore-columns",
        nargs="+",
        default=(),
        metavar="NAME",
        help="columns of the measurement file to drop unread where present (e.g. other "
        "markers, bookkeeping); any other column the model does not name is refused",
    )


def load_readings(
    path: Path, model: Mechanism, length_unit: str | None = None, ignore: Sequence[str] = ()
):
    """Measurements of ``model`` from ``path`` (lengths in ``length_unit``, default the
    model's; the columns ``ignore`` dropped), with actuator readings checked reachable."""
    from redcal.estimation.io import read_measurements

    return read_measurements(path, model, length_unit, reachable=True, ignore=ignore)


def problem_from_args(args, model: Mechanism) -> Problem:
    """The calibration problem the shared flags describe (free names, noise, form, prior,
    geometry): one Problem that every command passes on."""
    from redcal.estimation.io import read_geometry, read_prior
    from redcal.estimation.problem import Prior, Problem

    if "auto" in args.fix and not (args.command == "calibrate" and args.method == "batch"):
        raise _input_error(
            "--fix auto: only batch calibration (redcal calibrate) fixes parameters "
            "automatically; run redcal identify to see which, and name them"
        )
    check_names(model, [n for n in args.fix if n != "auto"], "--fix")
    check_names(model, args.extra_params, "--extra-params")
    sigma_a, sigma_s = sigmas(args, model)
    g0 = None if args.geometry is None else read_geometry(args.geometry, model)
    prior = None
    if getattr(args, "prior", None):
        if args.prior == "tolerances":
            prior = "tolerances"
        else:
            names, mean, cov = read_prior(Path(args.prior), model)
            prior = Prior(list(names), mean, cov, label=str(args.prior))
    return Problem.build(
        model,
        fix=args.fix,
        extra=args.extra_params,
        sigma_a=sigma_a,
        sigma_s=sigma_s,
        form=getattr(args, "form", None) or "ml",
        prior=prior,
        g0=g0,
    )


def provenance(args, model: Mechanism, data_path: Path | None) -> dict:
    import datetime

    from redcal import __version__
    from redcal.estimation.io import file_hash

    options = {
        k: (str(v) if isinstance(v, Path) else v)
        for k, v in vars(args).items()
        if k not in ("run", "command")
    }
    return dict(
        redcal_version=__version__,
        command=args.command,
        mechanism=model.name,
        model_spec=model.spec,
        model_hash=model.fingerprint,
        data_file=None if data_path is None else str(data_path),
        data_hash=None if data_path is None else file_hash(data_path),
        options=options,
        timestamp=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    )


def emit_result(args, model: Mechanism, result, extra: dict | None = None) -> dict:
    """A calibration result with its provenance (and ``extra`` keys, e.g. ``cv``): to --json
    and --report when asked."""
    data = dict(result.to_dict(), **(extra or {}), provenance=provenance(args, model, args.file))
    emit_json(data, args.json, "result")
    if args.report is not None:
        from redcal.reports.html import write_report

        print(f"wrote {write_report(args.report, result=data)}", file=sys.stderr)
    return data
