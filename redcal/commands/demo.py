"""redcal demo: the paper's 25-pose experiment on tetra2dof, simulated and calibrated."""

from __future__ import annotations

import time

from redcal.commands.common import add_outputs, command, emit_json, guard_outputs


def register(sub) -> None:
    p = command(
        sub,
        "demo",
        "simulate the paper's 25-pose experiment on tetra2dof, check which "
        "parameters are identifiable, calibrate the rest and print the verdict",
        "redcal demo",
    )
    p.add_argument(
        "--seed", type=int, default=None, help="noise seed (default: the shipped dataset's)"
    )
    add_outputs(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from redcal.studies.paper import run_experiment, text

    guard_outputs(args, [], [args.json], [args.report])
    t0 = time.perf_counter()
    exp = run_experiment(args.seed)
    print(text(exp))
    print(
        f"\n(model compilation, simulation, identifiability and calibration: "
        f"{time.perf_counter() - t0:.1f} s)"
    )
    result = dict(exp.result.to_dict(), verdict=exp.verdict(), claim_holds=exp.claim_holds)
    emit_json(result, args.json, "result")
    if args.report is not None:
        from redcal.reports.html import write_report

        ident = dict(exp.nominal.to_dict(), model=exp.result.model.name)
        print(f"wrote {write_report(args.report, result=result, identify=ident)}")
    return 0
