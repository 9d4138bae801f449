"""Shared infrastructure of the studies: the study flags, and seeded Monte Carlo trials run
serially, on local processes, or on a Dask cluster (``redcal.estimation.parallel``, re-exported
here; the calibration's bootstrap uses the same runner).

    runner = Runner.from_args(args)                  # --workers, --scheduler, --quiet
    tasks = [dict(model="tetra2dof", seed=s) for s in trial_seeds(args.seed, args.trials)]
    results = runner.map(one_trial, tasks, desc="trials")

``one_trial`` must be a module-level function (it is pickled by reference) and must build
what it needs from its task's plain arguments: a model by its spec through
``redcal.estimation.models.load_model`` (cached per process), never a compiled model passed in, as
the compiled sympy lambdas do not pickle. Each trial draws its noise from its own seed, so
results do not depend on the number of workers or on the order in which they finish.

Local workers are started with ``spawn`` (fresh interpreters: no inherited threads or GTSAM
state), so a script that calls ``Runner.map`` with several workers needs the usual
``if __name__ == "__main__":`` guard around its entry point.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from redcal.estimation.parallel import (  # noqa: F401 (the studies' runner lives in the library)
    Runner,
    TrialError,
    _call,
    _warm,
    default_workers,
    trial_seeds,
)


def study_parser(prog: str, description: str, trials: int | None = None) -> argparse.ArgumentParser:
    """An argument parser with the flags every study shares.

    --out DIR, --seed N, --workers N, --scheduler ADDRESS, --quiet, and --trials N when the
    study runs Monte Carlo trials (``trials`` is then its default).
    """
    ap = argparse.ArgumentParser(
        prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", type=Path, default=None, help="folder for the report and the summary")
    ap.add_argument(
        "--seed", type=int, default=0, help="study seed (every trial's seed derives from it)"
    )
    ap.add_argument(
        "--workers",
        type=int,
        default=None,
        help="local worker processes (default: one per core; 1 runs serially)",
    )
    ap.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="run the trials on this dask.distributed scheduler (needs redcal[dask])",
    )
    ap.add_argument("--quiet", action="store_true", help="no progress bar and no printed summary")
    if trials is not None:
        ap.add_argument("--trials", type=int, default=trials, help="Monte Carlo trials")
    return ap
