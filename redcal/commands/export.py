"""redcal export: the calibrated URDF of a calibration result of a URDF model."""

from __future__ import annotations

import sys
from pathlib import Path

from redcal.commands.common import add_force, add_model_of_record, command, guard_outputs, model_arg


def register(sub) -> None:
    p = command(
        sub,
        "export",
        "write the calibrated robot description of a calibration result: the URDF of a "
        'kind = "urdf" model with its joint origins and zero offsets calibrated (a revolute '
        "offset becomes a rotation of the joint origin about the joint axis, a prismatic one "
        "a shift along it; everything else in the file untouched). An estimated base adds a "
        "link redcal_measurement (the measurement frame) on a fixed joint below base_link; "
        "each measured tool point adds a link redcal_tool (redcal_tool1, ...) on a fixed "
        "joint below tip_link",
        "redcal calibrate readings.csv --model robot.toml --fix auto --json result.json\n"
        "  redcal export result.json --urdf calibrated.urdf",
    )
    p.add_argument(
        "result", type=Path, metavar="RESULT.json", help="calibration result (calibrate --json)"
    )
    p.add_argument(
        "--urdf", type=Path, required=True, metavar="OUT.urdf", help="the calibrated URDF to write"
    )
    add_model_of_record(p)
    add_force(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from redcal.estimation import records
    from redcal.estimation.errors import InputError
    from redcal.estimation.models import model_of_record
    from redcal.estimation.urdf import SerialChain, export_urdf

    guard_outputs(args, [args.result], [args.urdf])
    data = records.read(args.result, "result")
    model = model_of_record(data, args.result, model_arg(args))
    if not isinstance(model, SerialChain):
        raise InputError(
            f"{args.result}: a result of model {model.spec or model.name}, not of a URDF "
            'model (kind = "urdf"): nothing to export as URDF'
        )
    guard_outputs(args, [args.result, model.urdf], [args.urdf])
    params = data.get("parameters")
    if not isinstance(params, list):
        raise InputError(f"{args.result}: has no parameters list")
    values = {}
    for row in params:
        if not isinstance(row, dict) or not isinstance(row.get("estimate"), int | float):
            raise InputError(f"{args.result}: parameters entry {row!r} has no numeric estimate")
        values[row.get("name")] = float(row["estimate"])
    missing = [n for n in model.parameter_names if n not in values]
    if missing:
        raise InputError(f"{args.result}: no estimate of {', '.join(missing[:5])}")
    out = export_urdf(
        model, model.geometry({n: values[n] for n in model.parameter_names}), args.urdf
    )
    print(f"wrote {out}", file=sys.stderr)
    return 0
