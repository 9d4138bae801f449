"""Seeded independent trials mapped serially, over local processes, or over a Dask cluster,
with a progress bar on a terminal: the studies' Monte Carlo and the calibration's parametric
bootstrap share it.

    runner = Runner(workers=2)
    tasks = [dict(model="tetra2dof", seed=s) for s in trial_seeds(seed, trials)]
    results = runner.map(one_trial, tasks, desc="trials")

``one_trial`` must be a module-level function (it is pickled by reference) and must build
what it needs from its task's plain arguments: a model by name or spec through
``redcal.estimation.models.load_model`` (cached per process), never a compiled model passed
in, as the compiled sympy lambdas do not pickle. Each trial draws its noise from its own
seed, so results do not depend on the number of workers, on the scheduler, or on the order
in which trials finish.

Local workers are started with ``spawn`` (fresh interpreters: no inherited threads or GTSAM
state), so a script that calls ``Runner.map`` with several workers needs the usual
``if __name__ == "__main__":`` guard around its entry point.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any

import numpy as np
from redcal.estimation.errors import InputError, TrialError


def trial_seeds(seed: int, n: int) -> list[int]:
    """n independent seeds derived from one study seed (numpy SeedSequence spawning)."""
    if n < 0:
        raise InputError(f"number of trials must not be negative, got {n}")
    children = np.random.SeedSequence(seed).spawn(n)
    return [int(c.generate_state(1)[0]) for c in children]


def _warm(models: Sequence[str]) -> None:
    """Worker initializer: build and compile the named models once per process. The workers
    share the CPUs already: each runs the kernel on one thread unless REDCAL_THREADS says."""
    import os

    from redcal.estimation.models import load_model

    os.environ.setdefault("REDCAL_THREADS", "1")

    for name in models:
        load_model(name).compiled  # noqa: B018 (compiles the model's Jacobians)


def _call(fn: Callable, task: Any, index: int) -> Any:
    try:
        return fn(task)
    except Exception as exc:
        raise TrialError(f"trial {index} ({task!r}) failed: {type(exc).__name__}: {exc}") from exc


def default_workers() -> int:
    return max(1, os.cpu_count() or 1)


@dataclass
class Runner:
    """Where and how the trials of a study run.

    workers: local processes (1 runs serially in this process; None: one per core).
    scheduler: a ``dask.distributed`` scheduler address; when given, trials run there.
    quiet: no progress bar (there is none either when stderr is not a terminal).
    warm: models each local worker compiles before its first trial.
    """

    workers: int | None = None
    scheduler: str | None = None
    quiet: bool = False
    warm: Sequence[str] = ()

    @classmethod
    def from_args(cls, args, warm: Sequence[str] = ()) -> Runner:
        """From parsed --workers, --scheduler and --quiet flags."""
        return cls(workers=args.workers, scheduler=args.scheduler, quiet=args.quiet, warm=warm)

    def _bar(self, total: int, desc: str):
        from tqdm import tqdm

        return tqdm(
            total=total,
            desc=desc,
            file=sys.stderr,
            leave=False,
            disable=self.quiet or not sys.stderr.isatty(),
        )

    def map(self, fn: Callable[[Any], Any], tasks: Sequence[Any], desc: str = "trials") -> list:
        """fn(task) for every task, results in task order."""
        tasks = list(tasks)
        if self.workers is not None and self.workers < 1:
            raise InputError(f"workers must be at least 1, got {self.workers}")
        if not tasks:
            return []
        if self.scheduler is not None:
            return self._dask(fn, tasks, desc)
        workers = min(default_workers() if self.workers is None else self.workers, len(tasks))
        if workers == 1:
            return self._serial(fn, tasks, desc)
        return self._processes(fn, tasks, desc, workers)

    def _serial(self, fn, tasks, desc) -> list:
        out = []
        with self._bar(len(tasks), desc) as bar:
            for i, task in enumerate(tasks):
                out.append(_call(fn, task, i))
                bar.update()
        return out

    def _processes(self, fn, tasks, desc, workers) -> list:
        out: list = [None] * len(tasks)
        # spawn: fresh interpreters, no inherited threads or GTSAM state; each worker
        # rebuilds its models by name
        ctx = multiprocessing.get_context("spawn")
        with (
            ProcessPoolExecutor(
                workers, mp_context=ctx, initializer=_warm, initargs=(tuple(self.warm),)
            ) as pool,
            self._bar(len(tasks), desc) as bar,
        ):
            futures = {pool.submit(_call, fn, task, i): i for i, task in enumerate(tasks)}
            try:
                for fut in as_completed(futures):
                    out[futures[fut]] = fut.result()
                    bar.update()
            except BaseException:
                for f in futures:
                    f.cancel()
                raise
        return out

    def _dask(self, fn, tasks, desc) -> list:
        try:
            from distributed import Client
            from distributed import as_completed as dask_completed
        except ImportError:
            raise InputError(
                "scheduler= needs dask.distributed, an optional extra: pip install 'redcal[dask]'"
            ) from None
        out: list = [None] * len(tasks)
        with (
            Client(self.scheduler, set_as_default=False) as client,
            self._bar(len(tasks), desc) as bar,
        ):
            futures = client.map(_call, [fn] * len(tasks), tasks, range(len(tasks)), pure=False)
            index = {f.key: i for i, f in enumerate(futures)}
            for fut in dask_completed(futures, loop=client.loop):
                out[index[fut.key]] = fut.result()
                bar.update()
        return out
