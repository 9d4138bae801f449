"""redcal report: the HTML report (figures embedded, plus PNG and CSV) of a calibration
result, an identifiability analysis and/or a pose design."""

from __future__ import annotations

import sys
from pathlib import Path

from redcal.commands.common import add_force, add_model_of_record, command, guard_outputs, model_arg


def register(sub) -> None:
    p = command(
        sub,
        "report",
        "write an HTML report of a calibration result (and, optionally, an "
        "identifiability analysis and a pose design)",
        "redcal calibrate data/tetra2dof_demo.csv --fix l_post --json result.json\n"
        "  redcal report result.json --identify identify.json --out report/",
    )
    p.add_argument(
        "result",
        type=Path,
        nargs="?",
        metavar="RESULT.json",
        help="calibration result (calibrate --json); optional if --identify or --design is given",
    )
    p.add_argument(
        "--identify",
        type=Path,
        metavar="IDENT.json",
        help="identifiability analysis (identify --json)",
    )
    p.add_argument("--design", type=Path, metavar="DESIGN.json", help="pose design (design --json)")
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="DIR",
        help="folder for report.html, the figures (PNG) and the tables (CSV)",
    )
    add_model_of_record(p)
    add_force(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from redcal.estimation import records
    from redcal.estimation.errors import InputError
    from redcal.estimation.models import model_of_record
    from redcal.reports.html import (
        check_design,
        check_identify,
        check_result,
        check_same_model,
        write_report,
    )

    inputs = [args.result, args.identify, args.design]
    if all(i is None for i in inputs):
        raise InputError("give a RESULT.json, --identify IDENT.json or --design DESIGN.json")
    guard_outputs(args, inputs, folders=[args.out])
    docs, paths, given = {}, {}, model_arg(args)
    for key, path, check in (
        ("result", args.result, check_result),
        ("identify", args.identify, check_identify),
        ("design", args.design, check_design),
    ):
        if path is not None:
            docs[key], paths[key] = records.read(path, key), str(path)
            check(docs[key], str(path))
            if "model_spec" in (docs[key].get("provenance") or {}):
                model_of_record(docs[key], path, given)  # refused here, naming the file
    check_same_model({paths[key]: doc for key, doc in docs.items()})
    html = write_report(args.out, **docs, model=given)
    print(f"wrote {html}", file=sys.stderr)
    return 0
