"""Speed benchmark of identifiability and pose design on tetra2dof (l_post fixed).

    python -m redcal.studies.bench_design [--repeats 5] [--candidates 10000] [--poses 10000]
                                   [--n 25] [--out DIR]

Targets (issue 4): greedy D-optimal selection of 25 poses from 10,000 candidates in <= 2 s;
identifiability of 10,000 poses in <= 1 s, H evaluation included. Timed, each as the median
of ``--repeats`` runs in one process after one warm-up run (which compiles the model):

- ``greedy_selection``: redcal.estimation.design.greedy on precomputed candidates;
- ``candidates_and_greedy``: candidate_set (kinematics, singularity check, H of every
  candidate) plus the greedy selection;
- ``identifiability``: redcal.estimation.identifiability.practical on the poses: kinematics and
  noise-free readings, H by the forward-inverse composition, stacking, SVD and analysis;
- ``multiplicative`` and ``exchange`` on the same candidates, for reference (no target).
"""

from __future__ import annotations

import os

# single-threaded BLAS unless the caller says otherwise: on a shared machine OpenBLAS threads
# oversubscribe the cores (measured 3x slower on a loaded 2-core machine); set before numpy
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from redcal.estimation import design as D  # noqa: E402
from redcal.estimation import records  # noqa: E402
from redcal.estimation.identifiability import practical  # noqa: E402
from redcal.estimation.mechanisms import get  # noqa: E402
from redcal.estimation.simulate import random_settings  # noqa: E402

TARGETS = dict(greedy_selection=2.0, candidates_and_greedy=2.0, identifiability=1.0)


def timed(fn, repeats: int) -> dict:
    fn()  # warm-up: compilation and caches
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return dict(
        median_s=float(np.median(t)),
        min_s=float(np.min(t)),
        max_s=float(np.max(t)),
        repeats=repeats,
    )


def run(
    repeats: int = 5, n_candidates: int = 10_000, n_poses: int = 10_000, n: int = 25, seed: int = 0
):
    model = get("tetra2dof")
    names = [p for p in model.default_names if p != "l_post"]
    q_c = random_settings(model, n_candidates, seed)
    q_p = random_settings(model, n_poses, seed + 1)
    cands = D.candidate_set(model, q_c, names)
    crit = D.Criterion("D")
    out = dict(
        greedy_selection=timed(lambda: D.greedy(cands, n, crit), repeats),
        candidates_and_greedy=timed(
            lambda: D.greedy(D.candidate_set(model, q_c, names), n, crit), repeats
        ),
        identifiability=timed(lambda: practical(model, q_p, names=names), repeats),
        multiplicative=timed(lambda: D.multiplicative(cands, n), max(1, repeats // 2)),
        exchange=timed(lambda: D.exchange(cands, n, crit, restarts=0), max(1, repeats // 2)),
    )
    for k, target in TARGETS.items():
        out[k]["target_s"] = target
        out[k]["meets_target"] = out[k]["median_s"] <= target
    return dict(
        model=model.name,
        parameters=names,
        candidates=n_candidates,
        poses=n_poses,
        n=n,
        usable_candidates=len(cands),
        machine=dict(
            platform=platform.platform(), python=platform.python_version(), cpus=os.cpu_count()
        ),
        timings=out,
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m redcal.studies.bench_design",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--candidates", type=int, default=10_000)
    ap.add_argument("--poses", type=int, default=10_000)
    ap.add_argument("--n", type=int, default=25)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, help="folder for bench_design.json")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.candidates < args.n or args.poses < 1:
        ap.error("--repeats and --poses must be positive, --candidates at least --n")
    res = run(args.repeats, args.candidates, args.poses, args.n, args.seed)
    for k, t in res["timings"].items():
        target = (
            f"  (target {t['target_s']:g} s: {'met' if t['meets_target'] else 'MISSED'})"
            if "target_s" in t
            else ""
        )
        print(
            f"{k:<22} median {t['median_s']:.3f} s  [{t['min_s']:.3f}, {t['max_s']:.3f}] over "
            f"{t['repeats']} runs{target}"
        )
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        records.write(args.out / "bench_design.json", "summary", res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
