"""redcal validate: predict the sensor readings of held-out poses with a calibrated geometry
and compare them with what was measured (and with the nominal geometry's predictions)."""

from __future__ import annotations

import sys
from pathlib import Path

from redcal.commands.common import (
    add_ignore_columns,
    add_model_of_record,
    add_outputs,
    command,
    emit_json,
    guard_outputs,
    model_arg,
    provenance,
)


def register(sub) -> None:
    p = command(
        sub,
        "validate",
        "held-out validation of a calibration: RMSE, max and per-sensor errors, per tracked "
        "point the RMSE and max of its error norm (calibrated, and nominal or, with an "
        "estimated base frame, registration only), each pose's predicted error covariance, "
        "coverage of the predicted 95% regions and the chi-square of the held-out errors",
        "redcal validate result.json heldout.csv --json validation.json --report validation/",
    )
    p.add_argument("result", type=Path, help="calibration result (calibrate --json)")
    p.add_argument(
        "file", type=Path, help="held-out measurement file of the same model (.csv or .parquet)"
    )
    add_model_of_record(p)
    add_ignore_columns(p)
    add_outputs(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from redcal.estimation import records
    from redcal.estimation.io import InputError, read_measurements, read_result
    from redcal.estimation.validate import validate

    guard_outputs(args, [args.result, args.file], [args.json], [args.report])
    result = read_result(args.result, model_arg(args))
    model = result.model
    meas = read_measurements(args.file, model, ignore=args.ignore_columns)
    try:
        val = validate(result, meas.q, meas.pose, weights=getattr(meas, "w", None))
    except InputError as exc:
        raise InputError(f"{args.file}: {exc}") from None
    print(val.summary())
    data = dict(val.to_dict(), provenance=provenance(args, model, args.file))
    data["provenance"]["result_file"] = str(args.result)
    emit_json(data, args.json, "validation")
    if args.report is not None:
        from redcal.reports.html import write_report

        html = write_report(
            args.report,
            result=records.read(args.result, "result"),
            validation=data,
            model=result.model,
        )
        print(f"wrote {html}", file=sys.stderr)
    return 0
