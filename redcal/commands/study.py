"""redcal study: run one of the studies (the experiments under studies/), each also runnable
as ``python -m redcal.studies.NAME``."""

from __future__ import annotations

import argparse
from importlib import import_module

from redcal.commands.common import command

STUDIES = {
    "paper": "the paper's 25-pose experiment, with its report",
    "consistency": "Monte Carlo consistency of both forward-transform forms versus noise level",
    "families": "Monte Carlo NEES of each mechanism family's built-in over its default workspace",
    "identifiability": "identifiability of parameter and sensor sets",
    "design": "optimised versus grid versus random pose sets at equal N",
    "online": "a stream of poses with and without thermal drift",
    "scaling": "cost versus K of H evaluation, batch, online and the full joint problem",
    "realdata": "a simulated campaign: unknown noise, outliers, model selection, held-out check",
    "uncertainty": "hexapod at 1 um: NEES of the linear and the bootstrap covariance",
    "startup": "whole commands timed in fresh interpreters, first and second run",
}


def register(sub) -> None:
    listing = "\n".join(f"  {name:<16} {what}" for name, what in STUDIES.items())
    p = command(
        sub,
        "study",
        "run a study; the flags after NAME go to the study (redcal study NAME --help lists them)",
        "redcal study consistency --trials 200 --workers 2 --out consistency/"
        f"\n\nstudies:\n{listing}",
    )
    p.add_argument("name", choices=list(STUDIES), metavar="NAME", help=", ".join(STUDIES))
    p.add_argument("args", nargs=argparse.REMAINDER, help="the study's own flags")
    p.set_defaults(run=run)


def run(args) -> int:
    from redcal.estimation.io import InputError

    module = f"redcal.studies.{args.name}"
    try:
        study = import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name != module:
            raise
        raise InputError(
            f"study '{args.name}' is not available in this installation (no module {module})"
        ) from None
    if not hasattr(study, "main"):
        raise InputError(f"study '{args.name}' ({module}) has no main(argv)")
    try:
        return int(study.main(list(args.args)) or 0)
    except SystemExit as exc:  # argparse inside the study: --help (0) or bad flags (2)
        return exc.code if isinstance(exc.code, int) else 2
