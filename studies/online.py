"""Online calibration of a stream of poses, with and without simulated thermal drift.

tetra2dof, l_post fixed, poses drawn at random over the workspace at the spec's noise.
Stream 1: constant geometry; the online (iSAM2) estimate after each pose, its std, its
error against the truth, and its final value against the batch estimate on all poses.
Stream 2: the pusher mounts and actuator zeros drift (a random walk, one step per segment);
the online calibrator with a drift model tracks them, one without cannot.
Stream 1 is run with its state written as ``redcal online --state`` does by default on a fast
stream (``Checkpoints``; the writes are in the update times), and once more stopped half-way,
saved, loaded into a new calibrator and continued: its final estimate and covariance against
the uninterrupted run's.

    python -m redcal.studies.online [--out DIR] [--seed N] [--poses N] [--segment N] [--quiet]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from redcal.estimation import records
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.mechanisms import get
from redcal.estimation.online import OnlineCalibrator
from redcal.estimation.simulate import random_settings, true_readings
from redcal.estimation.stream import Checkpoints
from redcal.estimation.transforms import reading_covariance
from redcal.studies.runner import study_parser

DRIFTING = ("z_push_x", "z_push_y", "off_qx", "off_qy")  # thermal expansion of the pushers


def _stream(
    oc: OnlineCalibrator, q: np.ndarray, quiet: bool, desc: str, state: Path | None = None
) -> np.ndarray:
    """Feed the poses one at a time (with ``state``: checkpointed at the default rate);
    returns the update times [s]."""
    from tqdm import tqdm

    policy = Checkpoints()
    times = np.empty(len(q))
    start = len(oc.q)
    for i in tqdm(range(len(q)), desc=desc, disable=quiet or not sys.stderr.isatty(), leave=False):
        t0 = time.perf_counter()
        oc.update(q[i], [str(start + i)])
        policy.pending += 1
        if state is not None and policy.due(idle=False):
            policy.write(oc, state)
        times[i] = time.perf_counter() - t0
    return times


def _z(history: list[dict], truth: np.ndarray, free: np.ndarray) -> np.ndarray:
    """(estimate - truth) / std after each update that has a std; truth per pose (K, n_g)."""
    rows = [(h["n"] - 1, h) for h in history if h["std"] is not None]
    return np.array(
        [(np.array(h["estimate"]) - truth[i][free]) / np.array(h["std"]) for i, h in rows]
    )


def run(
    seed: int = 0, poses: int = 600, segment: int = 50, step: float = 2e-3, quiet: bool = False
):
    m = get("tetra2dof")
    sc = m.scenario
    S = reading_covariance(m, sc["sigma_a"], sc["sigma_s"])
    L = np.linalg.cholesky(S)
    rng = np.random.default_rng(seed)
    g0 = m.true_geometry()
    opts = dict(fix=["l_post"], Sigma_as=S)

    # stream 1: constant geometry
    q0 = true_readings(m, random_settings(m, poses, seed), g0)
    q = q0 + rng.standard_normal(q0.shape) @ L.T
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        state = Path(tmp) / "state.npz"
        oc = OnlineCalibrator(m, **opts)
        times = _stream(oc, q, quiet, "stream without drift", state)
        online = oc.finalize()
        half = OnlineCalibrator(m, **opts)
        _stream(half, q[: poses // 2], True, "")
        half.save(state)
        resumed = OnlineCalibrator.load(state, m, expect=OnlineCalibrator(m, **opts))
        _stream(resumed, q[poses // 2 :], True, "")
        again = resumed.finalize()
    batch = Calibrator(m, **opts).fit(q)
    cov = online.cov_params().to_numpy()
    z1 = _z(oc.history, np.broadcast_to(g0, (poses, len(g0))), oc.free)
    constant = dict(
        poses=poses,
        update_ms_median=float(np.median(times) * 1e3),
        update_ms_mean=float(np.mean(times) * 1e3),
        relinearizations=oc.relinearizations,
        first_update_with_std=int(next(h["n"] for h in oc.history if h["std"] is not None)),
        final_vs_batch_max_rel=float(
            np.max(np.abs(online.g - batch.g) / np.maximum(np.abs(batch.g), 1))
        ),
        final_vs_batch_max_std=float(
            np.max(np.abs((online.g - batch.g)[batch.free]) / batch.bse.to_numpy())
        ),
        z_within_3=float(np.mean(np.abs(z1) < 3)),
        z_rms=float(np.sqrt(np.mean(z1**2))),
        resumed_vs_uninterrupted_rel=float(
            np.max(np.abs(again.g - online.g)) / np.abs(online.g).max()
        ),
        resumed_cov_vs_uninterrupted_rel=float(
            np.max(np.abs(again.cov_params().to_numpy() - cov)) / np.abs(cov).max()
        ),
    )

    # stream 2: drift, one random-walk step per segment
    idx = m.index(list(DRIFTING))
    truth = np.empty((poses, len(g0)))
    g = g0.copy()
    for j in range(0, poses, segment):
        if j:
            g = g.copy()
            g[idx] += step * rng.standard_normal(len(idx))
        truth[j : j + segment] = g
    settings = random_settings(m, poses, seed + 1)
    qd = np.vstack(
        [true_readings(m, settings[j : j + segment], truth[j]) for j in range(0, poses, segment)]
    )
    qd = qd + rng.standard_normal(qd.shape) @ L.T
    tracked = OnlineCalibrator(m, drift=step, segment_poses=segment, **opts)
    _stream(tracked, qd, quiet, "stream with drift")
    still = OnlineCalibrator(m, **opts)
    _stream(still, qd, quiet, "same stream, no drift model")
    z_tracked, z_still = (
        _z(tracked.history, truth, tracked.free),
        _z(still.history, truth, still.free),
    )
    drift = dict(
        step_std=step,
        segment=segment,
        drifting=list(DRIFTING),
        total_drift=dict(zip(DRIFTING, (truth[-1, idx] - g0[idx]).tolist(), strict=True)),
        with_drift_model=dict(
            z_within_3=float(np.mean(np.abs(z_tracked) < 3)),
            z_rms=float(np.sqrt(np.mean(z_tracked**2))),
        ),
        without_drift_model=dict(
            z_within_3=float(np.mean(np.abs(z_still) < 3)),
            z_rms=float(np.sqrt(np.mean(z_still**2))),
        ),
    )
    return dict(constant=constant, drift=drift), (oc, online, tracked, still, truth)


def plot(path: Path, tracked: OnlineCalibrator, still: OnlineCalibrator, truth: np.ndarray) -> None:
    from redcal.reports.figures import new_figure, png

    names = tracked.names
    fig = new_figure(10, 2.4 * len(DRIFTING))
    for a, name in enumerate(DRIFTING):
        ax = fig.add_subplot(len(DRIFTING), 1, a + 1)
        j = names.index(name)
        for oc, label, color in ((tracked, "with drift model", "C0"), (still, "without", "C3")):
            h = [x for x in oc.history if x["std"] is not None]
            n = np.array([x["n"] for x in h])
            e = np.array([x["estimate"][j] for x in h])
            s = np.array([x["std"][j] for x in h])
            ax.plot(n, e, color=color, lw=1, label=f"estimate, {label}")
            ax.fill_between(n, e - 2 * s, e + 2 * s, color=color, alpha=0.2, lw=0)
        ax.plot(
            np.arange(1, len(truth) + 1),
            truth[:, tracked.model.index([name])[0]],
            "k--",
            lw=1,
            label="truth",
        )
        ax.set_ylabel(f"{name} [mm]")
        if a == 0:
            ax.legend(fontsize=8, loc="best")
    ax.set_xlabel("poses")
    fig.suptitle("online estimate +- 2 std of the drifting parameters")
    path.write_bytes(png(fig))


def main(argv: list[str] | None = None) -> int:
    ap = study_parser("python -m redcal.studies.online", __doc__)
    ap.add_argument("--poses", type=int, default=600, help="poses per stream")
    ap.add_argument("--segment", type=int, default=50, help="poses per drift segment")
    args = ap.parse_args(argv)
    if args.poses < 30 or args.segment < 5:
        ap.error("--poses must be at least 30 and --segment at least 5")
    summary, (oc, online, tracked, still, truth) = run(
        args.seed, args.poses, args.segment, quiet=args.quiet
    )
    if not args.quiet:
        c, d = summary["constant"], summary["drift"]
        print(
            f"stream of {c['poses']} poses, constant geometry: update "
            f"{c['update_ms_median']:.2f} ms median with the state written "
            f"({c['update_ms_mean']:.2f} mean, {c['relinearizations']} re-linearisations); "
            f"final vs batch {c['final_vs_batch_max_std']:.1e} std; |z| < 3 in "
            f"{100 * c['z_within_3']:.1f}%; stopped, saved, loaded and continued: "
            f"{c['resumed_vs_uninterrupted_rel']:.1e} (estimate), "
            f"{c['resumed_cov_vs_uninterrupted_rel']:.1e} (covariance) from uninterrupted"
        )
        for key in ("with_drift_model", "without_drift_model"):
            r = d[key]
            print(
                f"drifting stream, {key.replace('_', ' ')}: "
                f"|z| < 3 in {100 * r['z_within_3']:.1f}% of updates, rms z {r['z_rms']:.2f}"
            )
    if args.out is not None:
        from redcal.reports.html import write_report

        args.out.mkdir(parents=True, exist_ok=True)
        records.write(args.out / "summary.json", "summary", summary)
        records.write(args.out / "result.json", "result", online.to_dict())
        plot(args.out / "drift_tracking.png", tracked, still, truth)
        write_report(args.out / "report", result=online.to_dict())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
