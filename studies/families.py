"""Monte Carlo consistency of each mechanism family's built-in at its reference noise over its
default workspace: does the linear covariance (sum H^T M_as H)^-1 (eq. 19) describe the
spread of the estimates?

    python -m redcal.studies.families [--model all|tripod|delta|fivebar|hexapod|ur5dh|tetra2dof]
                                      [--trials 40] [--poses K] [--prior] [--params]
                                      [--out DIR] [--seed 0] [--workers N] [--quiet]

Per family: the settings are K random states of its default workspace (the family's own
sampler; tetra2dof's reference grid), the readings are simulated at the true geometry
(``scenario``) with the reference sigmas, and every trial fits its noisy copy by Gauss-Newton
(eq. 19) from the nominal geometry, the gauge-fixing parameters held at the truth (the
``gauge fixed`` set; the UR5's dependent parameters of identify; tetra2dof's default set less
l_post). Over the N trials that converged:

- NEES e^T P^-1 e of the n free parameters (e: estimate - truth, P: the linear covariance at
  the truth), consistent when its mean lies in the 95% band of chi-square(N n) / N;
- the fit's chi-square (eq. 17) against its K r - n degrees of freedom, band chi-square(N dof) / N
  (not reported with ``--prior``, whose fits also carry the prior's term);
- per parameter: empirical / predicted std (sampling spread about 1 / sqrt(2 (N - 1))) and the
  bias in predicted-std units (spread about 1 / sqrt(N)).

``--prior``: every trial also carries the tolerance prior, its mean drawn about the truth, and P
is (J^T J + P_tol^-1)^-1 (the small workspaces' remedy, see the README's family sections).
The trials run in chunks of ``CHUNK`` on the study runner, each chunk from its own seed, so the
figures do not depend on --workers. Writes summary.json and parameters.csv to --out.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd
from redcal.estimation import records
from redcal.estimation.errors import CalibrationError, InputError
from redcal.estimation.identifiability import practical
from redcal.estimation.linalg import left, whitener
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.models import load_model
from redcal.estimation.montecarlo import datasets, monte_carlo
from redcal.estimation.redundancy import redundancy
from redcal.estimation.simulate import grid, true_readings
from redcal.estimation.transforms import reading_covariance
from redcal.studies.consistency import band
from redcal.studies.runner import Runner, study_parser, trial_seeds

TRIALS = 40
CHUNK = 50  # trials per runner task (one batched Gauss-Newton over all of them)
# built-in -> poses of its default workspace (the family tests' figures)
POSES = {"tripod": 60, "delta": 60, "fivebar": 40, "hexapod": 60, "ur5dh": 60, "tetra2dof": 25}
# the parameter set each built-in estimates (ur5dh: its default set less identify's dependent)
FREE = {"tetra2dof": "base"} | {m: "gauge fixed" for m in ("tripod", "delta", "fivebar", "hexapod")}


def scenario_Sigma(model: Mechanism) -> np.ndarray:
    """Sigma_as of the model's reference noise (scenario sigma_a, sigma_s)."""
    return reading_covariance(model, model.scenario["sigma_a"], model.scenario["sigma_s"])


def settings(model: Mechanism, K: int, seed: int) -> np.ndarray:
    """K actuator settings of the model's default workspace at its true geometry: the family's
    sampler (tripod, delta, five-bar, hexapod, DH), or the reference grid (tetra2dof)."""
    from redcal.estimation import delta, dh, fivebar, hexapod, tripod

    samplers = {
        "tripod": tripod.workspace_settings,
        "delta": delta.workspace_settings,
        "fivebar": fivebar.workspace_settings,
        "hexapod": hexapod.workspace_settings,
    }
    if model.name in samplers:
        return samplers[model.name](model, K, seed, model.true_geometry())
    if model.name == "ur5dh":
        return dh.workspace_settings(model, K, seed)
    n = round(K ** (1 / model.n_a))
    return grid(model, n)


def free_names(model: Mechanism, q_a: np.ndarray) -> list[str]:
    """The parameters the study estimates: the built-in's set ``FREE`` (the families' ``gauge
    fixed``, tetra2dof's default less l_post), else the default set less identify's dependent
    parameters at the truth."""
    if model.name in FREE:
        return list(model.parameter_sets[FREE[model.name]])
    g = model.true_geometry()
    dependent = set(practical(model, q_a, g, scenario_Sigma(model)).dependent)
    return [n for n in model.default_names if n not in dependent]


def information(model: Mechanism, q_a: np.ndarray, names: Sequence[str], prior: bool) -> np.ndarray:
    """The linear information J^T J of the parameters ``names`` at the truth (eq. 19, the
    whitened H of the noise-free readings), plus the tolerance prior's when ``prior``."""
    S = scenario_Sigma(model)
    g = model.true_geometry()
    idx = model.index(list(names))
    red = redundancy(model, true_readings(model, q_a, g), g, S)
    J = left(whitener(S, "Sigma"), red.H[:, :, idx]).reshape(-1, len(idx))
    return J.T @ J + (np.diag(model.tolerances[idx] ** -2.0) if prior else 0.0)


def chunk(model: Mechanism, names, q_a, trials: int, seed: int, prior: bool) -> dict:
    """One chunk of trials: the estimation errors (trials, n), the converged mask and, without
    the prior, each fit's chi-square (eq. 17) at its estimate."""
    S = scenario_Sigma(model)
    g = model.true_geometry()
    idx = model.index(list(names))
    est, ok = monte_carlo(
        model, q_a, g, S, names, trials, seed, prior="tolerances" if prior else None
    )
    out = dict(errors=(est - g[idx]).tolist(), ok=ok.tolist(), chi2=None)
    if not prior:
        data = datasets(model, q_a, g, S, trials, seed)
        X = np.repeat(g[None], trials, axis=0)
        X[:, idx] = est
        K, n_q = data.shape[1:]
        red = redundancy(model, data.reshape(-1, n_q), np.repeat(X, K, axis=0), S, jacobians=False)
        e = (red.delta_q @ whitener(S, "Sigma").T).reshape(trials, -1)
        out["chi2"] = np.einsum("ti,ti->t", e, e).tolist()
    return out


def trial(task: dict) -> dict:
    """A runner task: one chunk of the built-in ``task["model"]`` (built by name in the worker)."""
    model = load_model(task["model"])
    q_a = np.asarray(task["q_a"], float)
    return chunk(model, task["names"], q_a, task["trials"], task["seed"], task["prior"])


def summarise(
    model: Mechanism, names: Sequence[str], q_a: np.ndarray, chunks: Sequence[dict], prior: bool
) -> dict:
    """NEES, chi-square and per-parameter std ratios and biases over the chunks' trials."""
    E = np.concatenate([np.asarray(c["errors"], float).reshape(-1, len(names)) for c in chunks])
    ok = np.concatenate([np.asarray(c["ok"], bool) for c in chunks])
    info = information(model, q_a, names, prior)
    pred = np.sqrt(np.diag(np.linalg.inv(info)))
    E = E[ok]
    N, n = E.shape
    if N < 2:
        raise CalibrationError(
            f"{model.name}: {N} of {len(ok)} Monte Carlo fits converged; at least 2 are needed"
        )
    nees = np.einsum("ti,ij,tj->t", E, info, E)
    out = dict(
        model=model.name,
        poses=len(q_a),
        prior=prior,
        trials=int(len(ok)),
        failed=int((~ok).sum()),
        n=N,
        names=list(names),
        n_params=n,
        nees_mean=float(nees.mean()),
        nees_band=band(N, n),
        predicted_std=pred.tolist(),
        empirical_std=E.std(axis=0, ddof=1).tolist(),
        std_ratio=(E.std(axis=0, ddof=1) / pred).tolist(),
        std_ratio_spread=float(1 / np.sqrt(2 * (N - 1))),
        bias_std=(E.mean(axis=0) / pred).tolist(),
        bias_spread=float(1 / np.sqrt(N)),
        units=[model.parameters[i].unit for i in model.index(list(names))],
    )
    out["nees_ok"] = bool(out["nees_band"][0] <= out["nees_mean"] <= out["nees_band"][1])
    if not prior:
        chi2 = np.concatenate([np.asarray(c["chi2"], float) for c in chunks])[ok]
        dof = len(q_a) * model.redundancy - n
        out.update(chi2_mean=float(chi2.mean()), dof=int(dof), chi2_band=band(N, dof))
        out["chi2_ok"] = bool(out["chi2_band"][0] <= out["chi2_mean"] <= out["chi2_band"][1])
    return out


def run_family(
    name: str,
    trials: int = TRIALS,
    seed: int = 0,
    poses: int | None = None,
    prior: bool = False,
    runner: Runner | None = None,
) -> dict:
    """The Monte Carlo of one built-in family: settings of its default workspace (seed), the
    trials in chunks of CHUNK (each from its own seed), then ``summarise``."""
    model = load_model(name)
    q_a = settings(model, POSES[name] if poses is None else poses, seed)
    names = free_names(model, q_a)
    if len(q_a) * model.redundancy <= len(names):
        raise InputError(
            f"{name}: {len(q_a)} poses give {len(q_a) * model.redundancy} redundant readings for "
            f"{len(names)} parameters; use more --poses"
        )
    sizes = [min(CHUNK, trials - i) for i in range(0, trials, CHUNK)]
    tasks = [
        dict(model=name, names=names, q_a=q_a.tolist(), trials=t, seed=s, prior=prior)
        for t, s in zip(sizes, trial_seeds(seed, len(sizes)), strict=True)
    ]
    runner = runner or Runner(workers=1, quiet=True)
    return summarise(model, names, q_a, runner.map(trial, tasks, desc=f"{name} trials"), prior)


def verdict(s: dict) -> str:
    """One line per family: NEES and chi-square against their bands, the std ratios."""
    lo, hi = s["nees_band"]
    ratio = np.asarray(s["std_ratio"])
    line = (
        f"{s['model']:<9} {s['n_params']:>2} free, {s['poses']} poses, {s['n']} trials"
        + (f" ({s['failed']} failed)" if s["failed"] else "")
        + (", tolerance prior" if s["prior"] else "")
        + f": NEES {s['nees_mean']:.2f} (band {lo:.2f}-{hi:.2f}: "
        + ("ok" if s["nees_ok"] else "OUT")
        + ")"
    )
    if "chi2_mean" in s:
        clo, chi = s["chi2_band"]
        line += (
            f", chi2 {s['chi2_mean']:.1f} on {s['dof']} dof (band {clo:.1f}-{chi:.1f}: "
            + ("ok" if s["chi2_ok"] else "OUT")
            + ")"
        )
    return line + (
        f", std ratio {ratio.min():.2f}-{ratio.max():.2f} (median {np.median(ratio):.2f}, "
        f"spread {s['std_ratio_spread']:.2f}), max |bias| "
        f"{np.max(np.abs(s['bias_std'])):.2f} std"
    )


def parameters(s: dict) -> pd.DataFrame:
    """The per-parameter table of one family's summary."""
    return pd.DataFrame(
        dict(
            model=s["model"],
            parameter=s["names"],
            unit=s["units"],
            predicted_std=s["predicted_std"],
            empirical_std=s["empirical_std"],
            std_ratio=s["std_ratio"],
            bias_std=s["bias_std"],
        )
    )


def main(argv: list[str] | None = None) -> int:
    ap = study_parser("python -m redcal.studies.families", __doc__, trials=TRIALS)
    ap.add_argument(
        "--model",
        choices=["all", *POSES],
        default="all",
        help="the built-in family to run (default: all of them)",
    )
    ap.add_argument(
        "--poses", type=int, default=None, help="workspace poses (default: the family's, POSES)"
    )
    ap.add_argument("--prior", action="store_true", help="every fit with the tolerance prior")
    ap.add_argument(
        "--params", action="store_true", help="print the per-parameter std ratios and biases"
    )
    args = ap.parse_args(argv)
    if args.trials < 2:
        ap.error("--trials must be at least 2")
    if args.poses is not None and args.poses < 1:
        ap.error("--poses must be at least 1")
    names = list(POSES) if args.model == "all" else [args.model]
    runner = Runner.from_args(args, warm=tuple(names))
    out = [run_family(n, args.trials, args.seed, args.poses, args.prior, runner) for n in names]
    if not args.quiet:
        for s in out:
            print(verdict(s))
            if args.params:
                print(parameters(s).to_string(index=False, float_format="{:.3g}".format))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        records.write(
            args.out / "summary.json",
            "summary",
            dict(study="families", trials=args.trials, seed=args.seed, families=out),
        )
        pd.concat([parameters(s) for s in out]).to_csv(args.out / "parameters.csv", index=False)
        if not args.quiet:
            print(f"wrote {args.out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
