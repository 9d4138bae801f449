"""Cost versus the number of poses K: the redundancy matrix, batch calibration, online updates
and the full joint problem, on tetra2dof (l_post fixed, the spec's noise, random reachable
settings).

    python -m redcal.studies.scaling [--out DIR] [--quick] [--quiet] [--seed N] [--repeats R]
                                     [--hexapod] [--only ROWS]

``--hexapod`` adds the built-in hexapod (random workspace poses, gauge fixed): Delta_q + H
cold and warm, and batch calibration, at K = 1,000 and 10,000, and ``batch_block`` at 10,000
(``run_hexapod``). ``--only`` runs some rows, e.g. ``--only H:10000,H_warm:10000,one,
batch:100000,hexapod.batch:10000 --hexapod``.

Every row that evaluates poses (H, H_warm, one, batch, urdf_*) runs on both kernels, the
repeats interleaved: the row's time is the compiled kernel's, beside it numpy's and the
same-run ratio (a batch row also each kernel's iterations, how far the two estimates are
apart, in std, and from one more fit its kernel passes and their time against the rest,
``fit_passes``). The compiled kernel shares a call's poses among REDCAL_THREADS threads (by
default the CPUs the process may use, as the header says; REDCAL_THREADS=1 times one core),
numpy runs on one.

Measured, as wall-clock medians of up to R repeats in one process (fewer when a case's repeats
pass a time budget), after a warm-up that compiles the model:

- ``H``: Delta_q and H of all poses at the nominal geometry from the default start (the
  first-order prediction from the nominal pose: a cold start 0.3 mm of geometry away from
  the readings, the slowest case), us/pose;
- ``H_warm``: the same at the true geometry, warm-started from an evaluation at a geometry
  1e-4 mm away (what every iteration of a calibration does), us/pose;
- ``one``: Delta_q and H of one pose per call at the true geometry from the default start
  (the online linearisation of a new pose), over ``one`` poses in turn, us per call;
- ``batch``: Calibrator(fix=["l_post"]).fit from nominal (the default layout: one
  HessianFactor of all poses per linearisation, redcal's LM loop), seconds;
- ``batch_block``: the same fit on GTSAM block factors (the layout before), timed alternately
  with the default one in the same run: ``hessian_s`` its median there, ``speedup`` the
  same-run ratio block / hessian, ``vs_batch_std`` the two estimates' largest difference in
  std, ``linearise_block_us`` / ``linearise_hessian_us`` what an iteration costs besides
  evaluating the poses (cost, linearisation, elimination at a cached evaluation), us/pose;
- ``joint_gtsam`` / ``joint_scipy``: the full joint problem (redcal.estimation.checks.joint),
  seconds, and the largest difference of its estimate from the batch estimate, in predicted std;
- ``online``: one single-pose OnlineCalibrator.update after K poses streamed one at a time,
  ms (median and p90 over the updates, the kernels alternated in blocks of ONLINE_BLOCK
  updates: both side by side with their ratio; the occasional re-linearisation of the
  summary is in the mean), with the state written at the command line's default rate
  (``online_nockpt``: without), and the parts of an update timed alone (linearisation of
  the pose, dense solve, iSAM2 update, covariance, one state write);
- ``online_drift``: the same with drift (DRIFT_STD mm a segment of DRIFT_SEGMENT poses, no
  state written, DRIFT_UPDATES updates timed), K poses first: every update goes through
  iSAM2 and reads every segment (``segments``: their number at the first and the last timed
  update);
- ``stream``: K lines end to end through ``redcal online - --jsonl --state``, poses/s.

The URDF case (``bench_urdf``): the Panda of example-robot-data (``pip install -e '.[test]'``;
skipped without it), base_link to panda_hand_tcp, level ``full`` with the base and one tool
point (58 parameters), a point measured: ``urdf_build`` (URDF read and model built, with its
first evaluation: what a process pays once), ``urdf_H`` / ``urdf_H_warm`` as above at the
scenario's true geometry, and ``urdf_batch``, Calibrator.fit from the registration start with
the parameters that identify names as dependent fixed.

BLAS runs single-threaded (OPENBLAS_NUM_THREADS=1 etc., set before numpy loads when this
module is the entry point): on the shared 2-core machine multi-threaded BLAS made vector
norms 100x slower under load (measured: the scipy joint solver at K = 1,000 took 17 s with
threaded BLAS, 3 s without). Writes scaling.json, scaling.csv and scaling.png to --out and
prints a table.
"""

from __future__ import annotations

import os

BLAS_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
if __name__ == "__main__":  # before numpy loads; imported, the caller's setting stands
    for _var in BLAS_VARS:
        os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import gtsam  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from redcal.estimation import factors, kernel, records  # noqa: E402
from redcal.estimation.calibrate import Calibrator, G  # noqa: E402
from redcal.estimation.checks.joint import solve_joint_gtsam, solve_joint_scipy  # noqa: E402
from redcal.estimation.io import write_table  # noqa: E402
from redcal.estimation.mechanisms import get  # noqa: E402
from redcal.estimation.redundancy import redundancy  # noqa: E402
from redcal.estimation.simulate import random_settings, simulate  # noqa: E402
from redcal.estimation.transforms import reading_covariance  # noqa: E402

MODEL = "tetra2dof"
FIX = ["l_post"]
SIZES = {
    "full": dict(
        H=[100, 1_000, 10_000, 100_000],
        H_warm=[100, 1_000, 10_000, 100_000],
        one=[200],
        batch=[100, 300, 1_000, 2_000, 10_000, 100_000],
        batch_block=[10_000, 100_000],
        online=[100, 1_000, 10_000, 100_000],
        online_nockpt=[100, 1_000, 10_000, 100_000],
        online_drift=[600, 2_400, 10_000],
        stream=[10_000],
        joint_gtsam=[100, 300, 1_000, 2_000],
        joint_scipy=[100, 300, 1_000, 2_000],
        urdf_H=[1_000, 10_000],
        urdf_batch=[1_000, 10_000],
    ),
    "quick": dict(
        H=[100, 1_000, 10_000],
        H_warm=[100, 1_000, 10_000],
        one=[200],
        batch=[100, 1_000, 10_000],
        batch_block=[10_000],
        online=[100, 1_000, 10_000],
        online_nockpt=[100, 1_000, 10_000],
        online_drift=[600],
        stream=[2_000],
        joint_gtsam=[100, 1_000],
        joint_scipy=[100, 1_000],
        urdf_H=[1_000, 10_000],
        urdf_batch=[1_000, 10_000],
    ),
}
URDF_ROBOT = ("panda_description/urdf/panda.urdf", "panda_link0", "panda_hand_tcp")
BUDGET = 15.0  # seconds of repeats per case before the median is taken
ONLINE_UPDATES = 2000  # single-pose updates timed after the first K: > 1 s, so the default
# checkpoint policy (at most every ~1 s) writes the state during them
DRIFT_STD, DRIFT_SEGMENT, DRIFT_UPDATES = 2e-3, 100, 200  # online_drift: K / 100 segments
ONLINE_BLOCK = 50  # updates in a row on one kernel: a numpy update's millisecond of other
# code between two compiled ones evicts their code and data from the caches (measured: 0.12
# ms a compiled update when the kernels alternated pose by pose, 0.10 in a stream of its own)


def _time(fn: Callable[[], object], repeats: int, budget: float = BUDGET):
    """Median and minimum wall time of up to ``repeats`` calls (stops early past budget),
    with the last call's return value."""
    times, out = [], None
    while len(times) < repeats and (not times or sum(times) < budget):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times)), float(min(times)), len(times), out


class Data:
    """Readings of K random reachable settings at the true geometry with the spec's noise;
    the first K of a larger draw are the readings of K poses."""

    def __init__(self, K: int, seed: int):
        self.model = get(MODEL)
        sc = self.model.scenario
        self.Sigma = reading_covariance(self.model, sc["sigma_a"], sc["sigma_s"])
        q_a = random_settings(self.model, K, seed=seed)
        self.q = simulate(self.model, q_a, self.model.true_geometry(), self.Sigma, seed=seed + 1)
        self.free = [n for n in self.model.default_names if n not in FIX]
        self.idx = self.model.index(self.free)


def _kernels(model) -> tuple[str, ...]:
    """The kernels a Delta_q + H row is timed on: numpy, and compiled where it can be had."""
    return ("numpy", "compiled") if kernel.use_compiled(model, "auto") else ("numpy",)


def _both(fn: Callable[[str], object], model, K: int, repeats: int, calls: int = 1) -> dict:
    """fn(kernel) timed on each kernel of ``_kernels``, the repeats interleaved so that both
    see the same load: the row is the compiled kernel's (numpy's where it cannot be had), with
    both kernels' medians and their ratio. The results must agree (same convergence).
    ``calls``: how many calls of K poses one fn(kernel) makes (us/pose is per call)."""
    return _both_outputs(fn, model, K, repeats, calls)[0]


def _both_outputs(
    fn: Callable[[str], object], model, K: int, repeats: int, calls: int = 1
) -> tuple[dict, dict]:
    """``_both``'s row and the last output of each kernel."""
    kernels = _kernels(model)
    times: dict[str, list[float]] = {k: [] for k in kernels}
    outs = {k: fn(k) for k in kernels}  # once untimed: the compiled model blocks
    while len(times[kernels[0]]) < repeats and sum(map(sum, times.values())) < BUDGET:
        for k in kernels:
            t = time.perf_counter()
            outs[k] = fn(k)
            times[k].append((time.perf_counter() - t) / calls)
    assert all(np.all(o.converged) for o in outs.values())
    med = {k: float(np.median(v)) for k, v in times.items()}
    main = kernels[-1]
    row = dict(
        median_s=med[main],
        min_s=float(min(times[main])),
        repeats=len(times[main]),
        us_per_pose=1e6 * med[main] / K,
        kernel=main,
        numpy_us_per_pose=1e6 * med["numpy"] / K,
    )
    if main == "compiled":
        row["compiled_us_per_pose"] = 1e6 * med["compiled"] / K
        row["kernel_speedup"] = med["numpy"] / med["compiled"]
    return row, outs


def bench_H(data: Data, K: int, repeats: int) -> dict:
    m, q = data.model, data.q[:K]
    return _both(lambda k: redundancy(m, q, m.nominal, data.Sigma, kernel=k), m, K, repeats)


def bench_H_warm(data: Data, K: int, repeats: int) -> dict:
    m, q, g = data.model, data.q[:K], data.model.true_geometry()
    prev = {k: redundancy(m, q, g + 1e-4, data.Sigma, kernel=k) for k in _kernels(m)}
    return _both(lambda k: redundancy(m, q, g, data.Sigma, warm=prev[k], kernel=k), m, K, repeats)


def bench_one(data: Data, calls: int, repeats: int) -> dict:
    """Delta_q + H of one pose per call (the online linearisation of a new pose), at the true
    geometry from the default start, ``calls`` poses one after the other: us per call."""
    m, g = data.model, data.model.true_geometry()
    q = [data.q[i : i + 1] for i in range(calls)]

    def one(k: str):
        for qi in q:
            red = redundancy(m, qi, g, data.Sigma, kernel=k)
        return red

    return _both(one, m, 1, repeats, calls)


def fit_passes(model, q: np.ndarray, kernel_name: str, **options) -> dict:
    """One more fit of readings q, its kernel passes counted and timed (``redundancy`` as
    the evaluator calls it, wrapped for this fit only; not one of the timed repeats):
    ``passes``, ``kernel_s`` and ``other_s`` (the fit's time besides them: rank check,
    normal equations, GTSAM's linear steps, the result)."""
    spent: list[float] = []

    def timed(*args, **kwargs):
        t = time.perf_counter()
        out = evaluate(*args, **kwargs)
        spent.append(time.perf_counter() - t)
        return out

    evaluate, factors.redundancy = factors.redundancy, timed
    try:
        t = time.perf_counter()
        Calibrator(model, kernel=kernel_name, **options).fit(q)
        total = time.perf_counter() - t
    finally:
        factors.redundancy = evaluate
    return dict(passes=len(spent), kernel_s=sum(spent), other_s=total - sum(spent))


def time_fit(model, q: np.ndarray, repeats: int, **options) -> tuple[dict, object]:
    """A batch calibration of readings q (``Calibrator(model, **options)``) timed on both
    kernels (``_both``): the row every batch case reports, with each kernel's iterations and
    the two estimates' largest difference in std; and the result."""

    def fit(k: str):
        return Calibrator(model, kernel=k, **options).fit(q)

    row, outs = _both_outputs(fit, model, len(q), repeats)
    res = outs[row["kernel"]]
    row.update(
        iterations=int(res.iterations),
        numpy_iterations=int(outs["numpy"].iterations),
        converged=bool(res.converged),
        n_free=len(res.free),
        numpy_s=1e-6 * row["numpy_us_per_pose"] * len(q),
    )
    row.update(fit_passes(model, q, row["kernel"], **options))
    ref = outs["numpy"]
    row["kernels_std"] = float(np.abs((res.g - ref.g)[res.free] / ref.bse.to_numpy()).max())
    return row, res


def bench_batch(data: Data, K: int, repeats: int, cache: dict) -> dict:
    row, cache[K] = time_fit(data.model, data.q[:K], repeats, fix=FIX, Sigma_as=data.Sigma)
    return row


def time_linearisation(cal: Calibrator, q: np.ndarray, repeats: int) -> dict:
    """What one LM iteration costs besides evaluating the poses: the cost, linearisation and
    elimination of every pose at a cached evaluation (the start), block factors and the
    hessian layout alternately, us/pose."""
    g0 = cal.problem.start_geometry(q)
    ev = factors.PoseEvaluator(cal.model, q, cal.Sigma_as, cal.free, g0)
    x, rows = g0[cal.free], np.arange(len(q))
    ev(x)
    values = gtsam.Values()
    values.insert(G, x)
    graphs = {}
    for layout in ("block", "hessian"):
        cal.factors = layout
        graphs[layout] = cal._graph(cal.problem, ev, rows, None, None)
    block, batch = graphs["block"], graphs["hessian"]
    steps = dict(
        block=lambda: (block.error(values), block.linearize(values).eliminateMultifrontal()),
        hessian=lambda: (batch.error(x), batch.linearize(x).eliminateMultifrontal()),
    )
    times: dict[str, list[float]] = dict(block=[], hessian=[])
    for _ in range(repeats):
        for layout, step in steps.items():
            t = time.perf_counter()
            step()
            times[layout].append(time.perf_counter() - t)
    return {f"linearise_{k}_us": 1e6 * float(np.median(v)) / len(q) for k, v in times.items()}


def bench_layouts(model, fix, Sigma: np.ndarray, q: np.ndarray, repeats: int) -> dict:
    """The block-factor fit (GTSAM's optimiser) and the default hessian fit of the same
    readings, alternating so that both see the same load: the block row with the hessian
    median and their same-run ratio, and the part of an iteration besides the evaluation of
    the poses (``time_linearisation``)."""
    times: dict[str, list[float]] = dict(block=[], hessian=[])
    fits = {}
    for _ in range(repeats):
        for layout in ("block", "hessian"):
            cal = Calibrator(model, fix=fix, Sigma_as=Sigma, factors=layout)
            t = time.perf_counter()
            fits[layout] = cal.fit(q)
            times[layout].append(time.perf_counter() - t)
    block, hessian = fits["block"], fits["hessian"]
    med = {k: float(np.median(v)) for k, v in times.items()}
    return dict(
        median_s=med["block"],
        min_s=float(min(times["block"])),
        repeats=repeats,
        iterations=int(block.iterations),
        converged=bool(block.converged),
        n_free=len(block.free),
        us_per_pose=1e6 * med["block"] / len(q),
        hessian_s=med["hessian"],
        hessian_iterations=int(hessian.iterations),
        speedup=med["block"] / med["hessian"],
        vs_batch_std=float(
            np.abs((block.g - hessian.g)[block.free] / hessian.bse.to_numpy()).max()
        ),
        **time_linearisation(Calibrator(model, fix=fix, Sigma_as=Sigma), q, max(repeats, 5)),
    )


def bench_joint(data: Data, K: int, repeats: int, solver, batch: dict) -> dict:
    q = data.q[:K]
    med, best, n, res = _time(lambda: solver(data.model, q, data.Sigma, data.free), repeats)
    row = dict(
        median_s=med,
        min_s=best,
        repeats=n,
        iterations=res.iterations,
        outer=res.outer,
        converged=res.converged,
        violation=res.violation,
        us_per_pose=1e6 * med / K,
    )
    if K in batch:
        ref = batch[K]
        row["vs_batch_std"] = float(np.abs((res.g - ref.g)[data.idx] / ref.bse.to_numpy()).max())
        row["vs_batch_rel"] = float(np.abs(res.g - ref.g).max() / np.abs(ref.g).max())
    return row


def bench_online(data: Data, K: int, checkpoint: bool = True, drift: bool = False) -> dict | None:
    """Single-pose updates after K poses streamed one at a time (untimed, compiled kernel where it
    can be had), then ONLINE_UPDATES more, timed, alternating the kernels of ``_kernels`` every
    ONLINE_BLOCK poses (REDCAL_KERNEL; one calibrator: both kernels give the same state, and see
    the same load and about the same K). Each update is timed with the estimate and its std it
    returns; with ``checkpoint``, the state is written as ``redcal online --state`` does by
    default on a fast stream (Checkpoints: at most every ~1 s and at most 1/20 of the time), and
    that write is part of the update's time. The row is the compiled kernel's (numpy's where it
    cannot be had): median, p90, mean, max, with both kernels' medians and p90 and the ratio
    (``*_us_per_pose``: us per one-pose update). Also the parts of an update, timed on their
    own: the pose's linearisation as the update calls the kernel (forward transform, Delta_q, H
    and its normal equations; ``linearise_numpy``: ``redundancy`` on the numpy kernel), the
    dense solve of the estimate and its covariance that an update without drift makes
    (``dense``), one iSAM2 update (a summary swap plus the estimate read: what a re-
    linearisation, or an update with drift, costs), iSAM2's marginal covariance, and one state
    write. ``drift``: the ``online_drift`` row (DRIFT_*; no dense solve among the parts)."""
    import tempfile

    try:
        from redcal.estimation.online import OnlineCalibrator
        from redcal.estimation.stream import Checkpoints
    except ImportError:
        return None
    kernels = _kernels(data.model)
    before_env = os.environ.get("REDCAL_KERNEL")
    segments = dict(drift=DRIFT_STD, segment_poses=DRIFT_SEGMENT) if drift else {}
    updates = DRIFT_UPDATES if drift else ONLINE_UPDATES
    oc = OnlineCalibrator(data.model, fix=FIX, Sigma_as=data.Sigma, **segments)
    try:
        os.environ["REDCAL_KERNEL"] = kernels[-1]
        t0 = time.perf_counter()
        for i in range(K):
            oc.update(data.q[i])
        stream_s = time.perf_counter() - t0
        before = oc.relinearizations
        policy = Checkpoints()
        times: dict[str, list[float]] = {k: [] for k in kernels}
        with tempfile.TemporaryDirectory() as tmp:
            state = Path(tmp) / "state.npz"
            writes = 0
            first = len(oc.segments)
            for i in range(updates):
                k = kernels[(i // ONLINE_BLOCK) % len(kernels)]
                os.environ["REDCAL_KERNEL"] = k
                t = time.perf_counter()
                oc.update(data.q[K + i])
                policy.pending += 1
                if checkpoint and policy.due(idle=False):
                    policy.write(oc, state)
                    writes += 1
                times[k].append(time.perf_counter() - t)
            save_s = []
            for _ in range(3):
                t = time.perf_counter()
                oc.save(state)
                save_s.append(time.perf_counter() - t)
    finally:
        if before_env is None:
            os.environ.pop("REDCAL_KERNEL", None)
        else:
            os.environ["REDCAL_KERNEL"] = before_env
    med = {k: float(np.median(v)) for k, v in times.items()}
    p90 = {k: float(np.percentile(v, 90)) for k, v in times.items()}
    main = kernels[-1]
    main_t = np.array(times[main])
    seg = oc.segments[-1]
    x = oc.estimate
    one = data.q[K : K + 50]
    x_free = oc.estimate_free
    numpy = lambda i: redundancy(data.model, one[i : i + 1], x, data.Sigma, kernel="numpy")  # noqa: E731
    parts = dict(  # linearise: as the update calls the kernel (its normal equations)
        linearise=(lambda i: oc._gram(one[i : i + 1], x_free)) if oc._compiled() else numpy,
        linearise_numpy=numpy,
        isam2=lambda i: oc._swap(seg),
        covariance=lambda i: oc.covariance(),  # iSAM2's marginal: right after a swap
    )
    if not drift:
        parts["dense"] = lambda i: oc._dense()  # last: it leaves the dense covariance in place
    breakdown = {}
    for name, fn in parts.items():
        ts = []
        for i in range(50):
            t = time.perf_counter()
            fn(i)
            ts.append(time.perf_counter() - t)
        breakdown[f"{name}_ms"] = 1e3 * float(np.median(ts))
    row = dict(
        median_s=med[main],
        min_s=float(main_t.min()),
        mean_s=float(main_t.mean()),
        max_s=float(main_t.max()),
        repeats=len(main_t),
        ms_per_update=1e3 * med[main],
        p90_ms=1e3 * p90[main],
        kernel=main,
        numpy_us_per_pose=1e6 * med["numpy"],
        numpy_p90_us=1e6 * p90["numpy"],
        streamed_us_per_pose=1e6 * stream_s / K,
        relinearizations=int(oc.relinearizations - before),
        checkpoint=checkpoint,
        checkpoints=writes,
        save_ms=1e3 * float(np.median(save_s)),
        segments=f"{first}-{len(oc.segments)}",
        **breakdown,
    )
    if main == "compiled":
        row["compiled_us_per_pose"] = 1e6 * med["compiled"]
        row["compiled_p90_us"] = 1e6 * p90["compiled"]
        row["kernel_speedup"] = med["numpy"] / med["compiled"]
    return row


def bench_stream(data: Data, K: int) -> dict:
    """End to end through ``redcal online - --jsonl --state``: K CSV lines on a pipe, as
    fast as the command takes them. Poses/s over the whole run (start-up, model compile and
    the final re-linearisation included) and over the stream itself (first to last update)."""
    import json
    import subprocess
    import sys
    import tempfile

    from redcal.estimation.io import measurement_frame

    text = measurement_frame(data.model, data.q[:K], [f"p{i}" for i in range(K)]).to_csv(
        index=False, float_format="%.17g"
    )
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        r = subprocess.run(
            [sys.executable, "-m", "redcal.cli", "online", "-", "--fix", *FIX, "--jsonl"]
            + ["--state", str(Path(tmp) / "s.npz")],
            input=text.encode(),
            capture_output=True,
            timeout=3600,
        )
        wall = time.perf_counter() - t
    if r.returncode != 0:
        raise RuntimeError(r.stderr.decode())
    recs = [json.loads(x) for x in r.stdout.decode().splitlines()]
    import datetime

    when = [datetime.datetime.fromisoformat(x["time"]).timestamp() for x in recs]
    span = when[-1] - when[0]
    streamed = recs[-1]["n"] - recs[0]["n"]
    return dict(
        median_s=wall,
        min_s=wall,
        repeats=1,
        poses_per_s=K / wall,
        stream_poses_per_s=streamed / span if span > 0 else None,
        updates=len(recs),
        us_per_pose=1e6 * wall / K,
    )


def bench_urdf(sizes: dict, seed: int, repeats: int) -> list[dict]:
    """The URDF case (module docstring): rows of method urdf_build, urdf_H, urdf_H_warm and
    urdf_batch; none when example-robot-data is not installed."""
    import importlib.metadata

    from redcal.estimation.identifiability import practical
    from redcal.estimation.urdf import build_chain, read_chain

    try:
        files = importlib.metadata.files("example-robot-data") or []
    except importlib.metadata.PackageNotFoundError:
        return []
    path = next((Path(f.locate()) for f in files if str(f).endswith(URDF_ROBOT[0])), None)
    if path is None:
        return []
    K_max = max([*sizes.get("urdf_H", []), *sizes.get("urdf_batch", []), 100])
    t0 = time.perf_counter()
    model = build_chain(
        read_chain(path, *URDF_ROBOT[1:]),
        level="full",
        base=True,
        tool=np.array([[0.0, 0.0, 0.05]]),
        urdf=path,
        base_link=URDF_ROBOT[1],
        tip_link=URDF_ROBOT[2],
    )
    S = reading_covariance(model, 1e-4, 1e-4)
    g = model.true_geometry()
    q = simulate(model, random_settings(model, K_max, seed), g, S, seed=seed + 1)
    redundancy(model, q[:10], g, S)  # the first evaluation
    rows = [dict(method="urdf_build", K=0, median_s=time.perf_counter() - t0, repeats=1)]
    dependent = practical(model, q[:200, : model.n_a], model.nominal, S).dependent
    for K in sizes.get("urdf_H", []):
        row = _both(lambda k, K=K: redundancy(model, q[:K], g, S, kernel=k), model, K, repeats)
        rows.append(dict(method="urdf_H", K=K, **row))
        prev = {k: redundancy(model, q[:K], g + 1e-6, S, kernel=k) for k in _kernels(model)}
        row = _both(
            lambda k, K=K, prev=prev: redundancy(model, q[:K], g, S, warm=prev[k], kernel=k),
            model,
            K,
            repeats,
        )
        rows.append(dict(method="urdf_H_warm", K=K, **row))
    for K in sizes.get("urdf_batch", []):
        row = time_fit(model, q[:K], repeats, fix=dependent, Sigma_as=S)[0]
        rows.append(dict(method="urdf_batch", K=K, **row))
    for r in rows:
        if r["K"] and "us_per_pose" not in r:
            r["us_per_pose"] = 1e6 * r["median_s"] / r["K"]
    return rows


def run(mode: str = "full", seed: int = 0, repeats: int = 3, log=print, sizes=None) -> dict:
    """Every measurement of ``sizes`` (default: those of ``mode``, "full" or "quick")."""
    sizes = SIZES[mode] if sizes is None else sizes
    K_max = max([50, *(max(v) for v in sizes.values() if v)]) + ONLINE_UPDATES
    t0 = time.perf_counter()
    data = Data(K_max, seed)
    Calibrator(data.model, fix=FIX, Sigma_as=data.Sigma).fit(data.q[:50])  # warm-up, compile
    solve_joint_gtsam(data.model, data.q[:25], data.Sigma, data.free)
    log(
        f"data: {K_max} poses of {MODEL} simulated and the model compiled "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    rows: list[dict] = []
    batch: dict = {}

    def add(method: str, K: int, row: dict | None) -> None:
        if row is None:
            return
        rows.append(dict(method=method, K=K, **row))
        extra = f", {row['vs_batch_std']:.1e} std from batch" if "vs_batch_std" in row else ""
        log(f"  {method:<12} K={K:>7}: {row['median_s']:.4g} s ({row['repeats']} runs){extra}")

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # convergence warnings would repeat per run
        for K in sizes.get("H", []):
            add("H", K, bench_H(data, K, repeats))
        for K in sizes.get("H_warm", []):
            add("H_warm", K, bench_H_warm(data, K, repeats))
        for calls in sizes.get("one", []):
            add("one", 1, bench_one(data, calls, repeats))
        for K in sizes.get("batch", []):
            add("batch", K, bench_batch(data, K, repeats, batch))
        for K in sizes.get("batch_block", []):
            reps = repeats if K < 100_000 else min(repeats, 2)
            add("batch_block", K, bench_layouts(data.model, FIX, data.Sigma, data.q[:K], reps))
        for K in sizes.get("joint_gtsam", []):
            add("joint_gtsam", K, bench_joint(data, K, repeats, solve_joint_gtsam, batch))
        for K in sizes.get("joint_scipy", []):
            add("joint_scipy", K, bench_joint(data, K, repeats, solve_joint_scipy, batch))
        for K in sizes.get("online", []):
            add("online", K, bench_online(data, K))
        for K in sizes.get("online_nockpt", []):
            add("online_nockpt", K, bench_online(data, K, checkpoint=False))
        for K in sizes.get("online_drift", []):
            add("online_drift", K, bench_online(data, K, checkpoint=False, drift=True))
        for K in sizes.get("stream", []):
            add("stream", K, bench_stream(data, K))
        if sizes.get("urdf_H") or sizes.get("urdf_batch"):
            for row in bench_urdf(sizes, seed, repeats):
                row = dict(row)
                add(row.pop("method"), row.pop("K"), row)
    return dict(
        model=MODEL,
        fixed=FIX,
        mode=mode,
        seed=seed,
        repeats=repeats,
        environment=dict(
            python=platform.python_version(),
            numpy=np.__version__,
            cpus=os.cpu_count(),
            load_average=list(os.getloadavg()),
            blas_threads={v: os.environ.get(v) for v in BLAS_VARS},
            kernel_threads=kernel.threads(10**9),  # the compiled kernel's for a large call
        ),
        total_s=time.perf_counter() - t0,
        rows=rows,
        headline=headline(rows),
    )


# the hexapod (issue 8: Delta_q + H at most 40 us/pose, a batch of 1e4 poses at most 3 s)
HEXAPOD_SIZES = dict(
    H=[1_000, 10_000],
    H_warm=[1_000, 10_000],
    one=[200],
    batch=[1_000, 10_000],
    batch_block=[10_000],
)


class HexapodData(Data):
    """Readings of the built-in hexapod at K random workspace poses (closed-form legs at the
    true geometry), the reference scenario's noise, the platform-frame gauge fixed by its
    minimal set (redcal.estimation.hexapod.GAUGE_FIX)."""

    def __init__(self, K: int, seed: int):
        from redcal.estimation.hexapod import GAUGE_FIX, workspace_settings

        self.model = get("hexapod")
        sc, g = self.model.scenario, self.model.true_geometry()
        self.Sigma = reading_covariance(self.model, sc["sigma_a"], sc["sigma_s"])
        self.q = simulate(
            self.model, workspace_settings(self.model, K, seed, g), g, self.Sigma, seed=seed + 1
        )
        self.fix = list(GAUGE_FIX)
        self.free = [n for n in self.model.default_names if n not in self.fix]
        self.idx = self.model.index(self.free)


def run_hexapod(seed: int = 0, repeats: int = 3, log=print, sizes=None) -> dict:
    """The hexapod case: Delta_q + H (cold from home at the nominal geometry, and warm) and
    batch calibration (GTSAM, gauge fixed) at the sizes of ``HEXAPOD_SIZES``."""
    sizes = HEXAPOD_SIZES if sizes is None else sizes
    t0 = time.perf_counter()
    data = HexapodData(max([200, *(max(v) for v in sizes.values() if v)]), seed)
    Calibrator(data.model, fix=data.fix, Sigma_as=data.Sigma).fit(data.q[:100])  # compile
    log(f"hexapod: data simulated and the model compiled in {time.perf_counter() - t0:.1f} s")
    rows: list[dict] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for method, bench in (("H", bench_H), ("H_warm", bench_H_warm)):
            for K in sizes.get(method, []):
                rows.append(dict(method=method, K=K, **bench(data, K, repeats)))
        for calls in sizes.get("one", []):
            rows.append(dict(method="one", K=1, **bench_one(data, calls, repeats)))
        for K in sizes.get("batch", []):
            row = time_fit(data.model, data.q[:K], repeats, fix=data.fix, Sigma_as=data.Sigma)[0]
            rows.append(dict(method="batch", K=K, **row))
        for K in sizes.get("batch_block", []):
            row = bench_layouts(data.model, data.fix, data.Sigma, data.q[:K], repeats)
            rows.append(dict(method="batch_block", K=K, **row))
    for r in rows:
        extra = f", {_layout_note(r)}" if "speedup" in r else ""
        log(
            f"  hexapod {r['method']:<11} K={r['K']:>6}: {r['median_s']:.4g} s, "
            f"{r['us_per_pose']:.1f} us/pose ({r['repeats']} runs){extra}"
        )
    return dict(
        model="hexapod",
        fixed=data.fix,
        seed=seed,
        total_s=time.perf_counter() - t0,
        load_average=list(os.getloadavg()),
        rows=rows,
        headline=dict(
            H_us_per_pose_K10000=_value(rows, "H", 10_000, "us_per_pose"),
            H_warm_us_per_pose_K10000=_value(rows, "H_warm", 10_000, "us_per_pose"),
            one_us=_value(rows, "one", 1, "us_per_pose"),
            one_numpy_us=_value(rows, "one", 1, "numpy_us_per_pose"),
            batch_s_K10000=_value(rows, "batch", 10_000),
            batch_numpy_s_K10000=_value(rows, "batch", 10_000, "numpy_s"),
            batch_block_s_K10000=_value(rows, "batch_block", 10_000),
            batch_block_speedup_K10000=_value(rows, "batch_block", 10_000, "speedup"),
        ),
    )


def _kernel_note(r) -> str:
    """Both kernels of a row side by side: us/pose, or seconds and iterations of a fit."""
    if pd.notna(r.get("numpy_s", np.nan)):
        return (
            f"compiled {r['median_s']:.4g} | numpy {r['numpy_s']:.4g} s = "
            f"{r['kernel_speedup']:.1f}x, iterations {int(r['iterations'])} | "
            f"{int(r['numpy_iterations'])}, {r['kernels_std']:.1e} std apart; "
            f"{int(r['passes'])} kernel passes {r['kernel_s']:.3g} s, the rest "
            f"{r['other_s']:.3g} s"
        )
    return (
        f"compiled {r['compiled_us_per_pose']:.3g} | numpy "
        f"{r['numpy_us_per_pose']:.3g} us/pose = {r['kernel_speedup']:.1f}x"
    )


def _layout_note(r: dict) -> str:
    return (
        f"hessian {r['hessian_s']:.4g} s in the same run ({r['speedup']:.2f}x), "
        f"iterations {int(r['iterations'])} / {int(r['hessian_iterations'])}; besides the "
        f"evaluation {r['linearise_block_us']:.2g} / {r['linearise_hessian_us']:.2g} us/pose"
    )


def _value(rows: list[dict], method: str, K: int, key: str = "median_s"):
    for r in rows:
        if r["method"] == method and r["K"] == K:
            return r.get(key)
    return None


def headline(rows: list[dict]) -> dict:
    """The figures the issue asks for (None where not measured)."""
    out = {
        f"{name}_us_per_pose_K{K}": _value(rows, name, K, "us_per_pose")
        for name in ("H", "H_warm")
        for K in (1_000, 10_000, 100_000)
    }
    out.update({f"batch_s_K{K}": _value(rows, "batch", K) for K in (1_000, 10_000, 100_000)})
    out.update(
        {f"batch_numpy_s_K{K}": _value(rows, "batch", K, "numpy_s") for K in (10_000, 100_000)}
    )
    out["one_us"] = _value(rows, "one", 1, "us_per_pose")
    out["one_numpy_us"] = _value(rows, "one", 1, "numpy_us_per_pose")
    for K in (10_000, 100_000):
        out[f"batch_block_s_K{K}"] = _value(rows, "batch_block", K)
        out[f"batch_block_hessian_s_K{K}"] = _value(rows, "batch_block", K, "hessian_s")
        out[f"batch_block_speedup_K{K}"] = _value(rows, "batch_block", K, "speedup")
    b = _value(rows, "batch", 1_000)
    for method in ("joint_gtsam", "joint_scipy"):
        j = _value(rows, method, 1_000)
        out[f"{method}_s_K1000"] = j
        out[f"{method}_over_batch_K1000"] = None if (j is None or not b) else j / b
        out[f"{method}_vs_batch_std_K1000"] = _value(rows, method, 1_000, "vs_batch_std")
    out["urdf_build_s"] = _value(rows, "urdf_build", 0)
    for K in (1_000, 10_000):
        out[f"urdf_H_us_per_pose_K{K}"] = _value(rows, "urdf_H", K, "us_per_pose")
        out[f"urdf_H_warm_us_per_pose_K{K}"] = _value(rows, "urdf_H_warm", K, "us_per_pose")
        out[f"urdf_batch_s_K{K}"] = _value(rows, "urdf_batch", K)
    for K in (100, 1_000, 10_000, 100_000):
        out[f"online_ms_K{K}"] = _value(rows, "online", K, "ms_per_update")
        out[f"online_nockpt_ms_K{K}"] = _value(rows, "online_nockpt", K, "ms_per_update")
        out[f"online_linearise_ms_K{K}"] = _value(rows, "online", K, "linearise_ms")
        out[f"online_isam2_ms_K{K}"] = _value(rows, "online", K, "isam2_ms")
    for K in (600, 2_400, 10_000):
        out[f"online_drift_ms_K{K}"] = _value(rows, "online_drift", K, "ms_per_update")
    for K in (2_000, 10_000):
        out[f"stream_poses_per_s_K{K}"] = _value(rows, "stream", K, "poses_per_s")
    return out


def table(summary: dict) -> str:
    frame = pd.DataFrame(summary["rows"])
    lines = [
        f"scaling of {summary['model']} (l_post fixed), medians; total {summary['total_s']:.0f} s; "
        f"compiled kernel on {summary.get('environment', {}).get('kernel_threads', 1)} thread(s) "
        "(REDCAL_THREADS), numpy on one",
        f"{'method':<12} {'K':>7} {'time [s]':>10} {'us/pose':>9} {'runs':>4}  notes",
    ]
    for _, r in frame.iterrows():
        notes = []
        if r["method"] in ("online", "online_nockpt", "online_drift"):
            notes.append(
                f"{r['ms_per_update']:.2f} ms/update, mean {1e3 * r['mean_s']:.2f}, "
                + (f"segments {r['segments']}, " if r["method"] == "online_drift" else "")
                + f"{int(r['relinearizations'])} relinearisations, {int(r['checkpoints'])} "
                f"checkpoints ({r['save_ms']:.1f} ms each); parts: linearise "
                f"{r['linearise_ms']:.3f} (numpy {r['linearise_numpy_ms']:.3f}), "
                f"iSAM2 {r['isam2_ms']:.2f}, "
                f"covariance {r['covariance_ms']:.2f} ms"
            )
        if r["method"] == "stream":
            notes.append(
                f"redcal online -: {r['poses_per_s']:.0f} poses/s overall, "
                f"{r['stream_poses_per_s']:.0f} while streaming, {int(r['updates'])} updates"
            )
        if pd.notna(r.get("kernel_speedup", np.nan)):
            notes.append(_kernel_note(r))
        if pd.notna(r.get("speedup")):
            notes.append(_layout_note(r))
        if "vs_batch_std" in r and pd.notna(r.get("vs_batch_std")):
            notes.append(f"{r['vs_batch_std']:.1e} std from batch")
        if "violation" in r and pd.notna(r.get("violation")):
            notes.append(f"|f_c| {r['violation']:.1e}")
        per_pose = f"{r['us_per_pose']:>9.3g}" if pd.notna(r.get("us_per_pose")) else f"{'-':>9}"
        lines.append(
            f"{r['method']:<12} {int(r['K']):>7} {r['median_s']:>10.4g} "
            f"{per_pose} {int(r['repeats']):>4}  {'; '.join(notes)}"
        )
    for r in summary.get("hexapod", {}).get("rows", []):
        notes = f"  {_kernel_note(r)}" if pd.notna(r.get("kernel_speedup", np.nan)) else ""
        note = f"  {_layout_note(r)}" if "speedup" in r else ""
        lines.append(
            f"{'hexapod ' + r['method']:<12} {int(r['K']):>7} {r['median_s']:>10.4g} "
            f"{r['us_per_pose']:>9.3g} {int(r['repeats']):>4}{notes}{note}"
        )
    h = summary["headline"]
    ratio = h.get("joint_scipy_over_batch_K1000")
    if ratio is not None:
        lines.append(
            f"K = 1,000: scipy joint / batch = {ratio:.1f}x, "
            f"GTSAM joint / batch = {h['joint_gtsam_over_batch_K1000']:.1f}x"
        )
    return "\n".join(lines)


def plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frame = pd.DataFrame(summary["rows"])
    if frame.empty:  # --only ran hexapod rows alone
        frame = pd.DataFrame(columns=["method", "K", "median_s"])
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    labels = dict(
        H="Delta_q + H (cold, nominal)",
        H_warm="Delta_q + H (warm)",
        batch="batch calibration",
        batch_block="batch calibration, GTSAM block factors",
        joint_gtsam="joint (GTSAM)",
        joint_scipy="joint (scipy)",
        urdf_H="URDF Panda full: Delta_q + H",
        urdf_batch="URDF Panda full: batch",
    )
    for method, label in labels.items():
        f = frame[frame.method == method]
        if len(f):
            ax1.loglog(f.K, f.median_s, "o-", label=label)
    ax1.set_xlabel("poses K")
    ax1.set_ylabel("wall time [s]")
    ax1.set_title(f"{summary['model']}: cost versus K")
    ax1.grid(True, which="both", alpha=0.3)
    if ax1.get_legend_handles_labels()[0]:  # --only may have run none of these rows
        ax1.legend()
    f = frame[frame.method == "online"]
    if len(f):
        ax2.semilogx(f.K, 1e3 * f.median_s, "o-", label="median (with checkpoints)")
        ax2.semilogx(f.K, 1e3 * f.mean_s, "s--", label="mean (re-linearisations, checkpoints)")
        ax2.semilogx(f.K, f.linearise_ms, "^:", label="of which: linearising the pose")
        ax2.semilogx(f.K, f.isam2_ms, "v:", label="of which: iSAM2 update")
        ax2.set_ylim(bottom=0)
        ax2.legend()
    ax2.set_xlabel("poses already in the estimate K")
    ax2.set_ylabel("one single-pose update [ms]")
    ax2.set_title("online calibration (iSAM2)")
    ax2.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(summary: dict, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    records.write(out / "scaling.json", "summary", summary)
    write_table(pd.DataFrame(summary["rows"]), out / "scaling.csv")
    plot(summary, out / "scaling.png")


def selected(sizes: dict, only: list[str] | None, case: str = "") -> dict:
    """The rows of ``sizes`` that ``--only`` names (all without it): ``METHOD`` (every K of
    the mode) or ``METHOD:K``, prefixed ``hexapod.`` for the hexapod case. ValueError names
    an unknown method."""
    if only is None:
        return sizes
    out: dict[str, list[int]] = {}
    for item in only:
        name, _, K = item.partition(":")
        where, _, method = name.rpartition(".")
        if where != case:
            continue
        if method not in sizes:
            raise ValueError(f"--only {item}: no {method!r} rows; choose among {', '.join(sizes)}")
        out.setdefault(method, []).extend(sizes[method] if not K else [int(float(K))])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m redcal.studies.scaling",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--out", type=Path, default=None, help="folder for scaling.json/.csv/.png")
    ap.add_argument("--quick", action="store_true", help="smaller K (up to 10,000; about a minute)")
    ap.add_argument("--quiet", action="store_true", help="print nothing")
    ap.add_argument("--seed", type=int, default=0, help="seed of the settings and the noise")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per case (median)")
    ap.add_argument(
        "--hexapod", action="store_true", help="also the hexapod case (Delta_q + H, batch)"
    )
    ap.add_argument(
        "--only",
        type=lambda v: v.split(","),
        default=None,
        metavar="ROWS",
        help="only these rows, comma-separated METHOD or METHOD:K (hexapod.METHOD[:K] for "
        "the hexapod), e.g. H_warm:10000,one,batch:100000,hexapod.batch:10000",
    )
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be at least 1")
    mode = "quick" if args.quick else "full"
    try:
        sizes = selected(SIZES[mode], args.only)
        hexapod_sizes = selected(HEXAPOD_SIZES, args.only, "hexapod")
    except ValueError as exc:
        ap.error(str(exc))
    log = (lambda *a, **k: None) if args.quiet else print
    summary = run(mode, args.seed, args.repeats, log, sizes)
    if args.hexapod:
        summary["hexapod"] = run_hexapod(args.seed, args.repeats, log, hexapod_sizes)
    log(table(summary))
    if args.out is not None:
        write_outputs(summary, args.out)
        log(f"wrote {args.out / 'scaling.json'}, scaling.csv, scaling.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
