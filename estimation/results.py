"""The calibration result object, in the manner of statsmodels' results.

Derived quantities (std, correlation, intervals) are computed from the stored
information matrix when asked, never stored twice.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.noise import NoiseEstimate
from scipy import stats


@dataclass
class CalibrationResult:
    """Estimate of g, its marginal covariance, and the fit's statistics.

    ``g`` is the full parameter vector (fixed parameters at their given values);
    ``free`` indexes the estimated ones; ``information`` is the Fisher information of the
    free parameters (sum_k H_k^T M_as H_k, prior included), whose inverse is the marginal
    covariance. ``residuals`` are the whitened per-pose discrepancies W Delta_q_k.
    """

    model: Mechanism
    g: np.ndarray
    free: np.ndarray
    information: np.ndarray
    residuals: np.ndarray  # (K, n_q), whitened
    dof: int
    iterations: int
    converged: bool
    form: str
    method: str = "batch"
    weights: np.ndarray | None = None  # robust per-pose weights (1 = full weight)
    excluded: list[str] = field(default_factory=list)  # poses left out, by id
    pose_ids: np.ndarray | None = None
    prior: str | None = None
    prior_chi2: float = 0.0
    options: dict = field(default_factory=dict)
    history: list[dict] | None = None  # online: estimate and std after each update
    q: np.ndarray | None = None  # (K, n_q) readings of the poses used (for reports)
    noise: NoiseEstimate | None = None  # variance components (estimate_noise)
    pose_weights: np.ndarray | None = None  # known per-pose weights (covariance Sigma_as / w)
    uncertainty: dict | None = None  # bootstrap / profile intervals (redcal.estimation.uncertainty)

    # statsmodels-like accessors --------------------------------------------------
    @property
    def names(self) -> list[str]:
        return [self.model.parameter_names[i] for i in self.free]

    @property
    def params(self) -> pd.Series:
        return pd.Series(self.g[self.free], index=self.names, name="estimate")

    def cov_params(self) -> pd.DataFrame:
        return pd.DataFrame(np.linalg.inv(self.information), index=self.names, columns=self.names)

    @property
    def covariance(self) -> np.ndarray:
        return np.linalg.inv(self.information)

    @property
    def bse(self) -> pd.Series:
        return pd.Series(np.sqrt(np.diag(self.covariance)), index=self.names, name="std")

    std = bse

    def correlation(self) -> pd.DataFrame:
        C = self.covariance
        d = np.sqrt(np.diag(C))
        return pd.DataFrame(C / np.outer(d, d), index=self.names, columns=self.names)

    def conf_int(self, alpha: float = 0.05) -> pd.DataFrame:
        z = stats.norm.ppf(1 - alpha / 2)
        est, s = self.params.to_numpy(), self.bse.to_numpy()
        return pd.DataFrame({"lower": est - z * s, "upper": est + z * s}, index=self.names)

    @property
    def chi2(self) -> float:
        """Sum of squared whitened residuals (robust weights applied), eq. 17, plus the
        prior's (and drift links') terms, whose rows ``dof`` counts too."""
        w = np.ones(len(self.residuals)) if self.weights is None else self.weights
        return float(np.sum(w[:, None] * self.residuals**2)) + self.prior_chi2

    @property
    def pvalue(self) -> float:
        return float(stats.chi2.sf(self.chi2, self.dof)) if self.dof > 0 else float("nan")

    @property
    def pose_chi2(self) -> np.ndarray:
        return np.sum(self.residuals**2, axis=1)

    @property
    def downweighted(self) -> dict[str, float]:
        """Poses a robust loss gave less than half weight: id -> weight."""
        if self.weights is None:
            return {}
        ids = self.pose_ids if self.pose_ids is not None else np.arange(len(self.weights))
        return {str(ids[i]): float(self.weights[i]) for i in np.flatnonzero(self.weights < 0.5)}

    # presentation ----------------------------------------------------------------
    def table(self, truth: np.ndarray | None = None) -> pd.DataFrame:
        m = self.model
        rows = []
        cov = self.covariance
        pos = {j: k for k, j in enumerate(self.free)}
        ci = self.conf_int()
        for i, par in enumerate(m.parameters):
            if par.extra and i not in pos:
                continue
            free = i in pos
            row = {
                "parameter": par.name,
                "unit": par.unit,
                "nominal": par.nominal,
                "estimate": self.g[i],
                "std": np.sqrt(cov[pos[i], pos[i]]) if free else 0.0,
                "ci_lower": ci["lower"][par.name] if free else np.nan,
                "ci_upper": ci["upper"][par.name] if free else np.nan,
                "free": free,
            }
            if truth is not None:
                row["true"] = truth[i]
                row["error"] = self.g[i] - truth[i]
            rows.append(row)
        return pd.DataFrame(rows)

    def summary(self, truth: np.ndarray | None = None) -> str:
        t = self.table(truth)
        head = (
            f"redcal calibration of {self.model.name}  ({self.method}, form {self.form}"
            + (f", prior {self.prior}" if self.prior else "")
            + (f", robust {self.options.get('robust')}" if self.options.get("robust") else "")
            + ")"
        )
        lines = [head, "=" * len(head)]
        cols = "parameter      unit   nominal        "
        cols += (
            "true           estimate       error [unit]   std [unit]  err/std"
            if truth is not None
            else "estimate       std [unit]   95% CI"
        )
        lines.append(cols)
        for _, r in t.iterrows():
            fixed = "" if r["free"] else "  (fixed)"
            if truth is not None:
                ratio = r["error"] / r["std"] if r["free"] and r["std"] > 0 else float("nan")
                lines.append(
                    f"{r['parameter']:<14} {r['unit']:<5} {r['nominal']:>10.4f}  "
                    f"{r['true']:>13.7f}  "
                    f"{r['estimate']:>13.7f}  {r['error']:>+12.3e}  {r['std']:>10.3e}  "
                    + (f"{ratio:>+6.2f}" if np.isfinite(ratio) else "      ")
                    + fixed
                )
            else:
                ci = f"[{r['ci_lower']:.7f}, {r['ci_upper']:.7f}]" if r["free"] else ""
                lines.append(
                    f"{r['parameter']:<14} {r['unit']:<5} {r['nominal']:>10.4f}  "
                    f"{r['estimate']:>13.7f}  {r['std']:>10.3e}   {ci}{fixed}"
                )
        K = len(self.residuals)
        lines.append(
            f"poses {K}, chi2 {self.chi2:.2f} on {self.dof} dof (p = {self.pvalue:.3f}), "
            f"iterations {self.iterations}, converged {self.converged}"
        )
        if self.excluded:
            lines.append(
                f"excluded poses (transforms did not converge): {', '.join(self.excluded)}"
            )
        if self.weights is not None:
            down = self.downweighted
            lines.append(
                f"down-weighted poses ({len(down)}): "
                + (", ".join(f"{i} (w {w:.2f})" for i, w in down.items()) if down else "none")
            )
        if self.noise is not None:
            lines += self.noise.summary_lines()
        return "\n".join(lines)

    @classmethod
    def from_dict(
        cls, data: dict, source: str = "result", model: Mechanism | None = None
    ) -> CalibrationResult:
        """A result back from its JSON form (``to_dict``, e.g. ``calibrate --json``), with the
        model it came from re-opened from its recorded spec and checked against its hash
        (``redcal.estimation.models.model_of_record``; a model that is Python code only when
        given here as ``model``)."""
        from redcal.estimation.models import model_of_record

        model = model_of_record(data, source, model)
        by_name = {p["name"]: p for p in data["parameters"]}
        g = np.array(
            [
                by_name[n]["estimate"] if n in by_name else v
                for n, v in zip(model.parameter_names, model.nominal, strict=True)
            ]
        )
        free = model.index(data["free"])
        res = data.get("residuals") or {}
        readings = data.get("readings")
        weights = res.get("weights")
        return cls(
            model=model,
            g=g,
            free=free,
            information=np.linalg.inv(np.asarray(data["covariance"], float)),
            residuals=np.asarray(res.get("whitened", np.zeros((0, model.n_q))), float),
            dof=int(data["dof"]),
            iterations=int(data["iterations"]),
            converged=bool(data["converged"]),
            form=data["form"],
            method=data.get("method", "batch"),
            weights=None if weights is None else np.asarray(weights, float),
            excluded=list(data.get("excluded", [])),
            pose_ids=np.asarray(res.get("pose", []), str) if res.get("pose") else None,
            prior=data.get("prior"),
            prior_chi2=float(data.get("prior_chi2", 0.0)),
            options=data.get("options") or {},
            history=data.get("history"),
            q=None if readings is None else np.asarray(readings["values"], float),
            noise=None if data.get("noise") is None else NoiseEstimate.from_dict(data["noise"]),
            pose_weights=None
            if res.get("pose_weights") is None
            else np.asarray(res["pose_weights"], float),
            uncertainty=data.get("uncertainty"),
        )

    def to_dict(self) -> dict:
        cov = self.covariance
        std = np.sqrt(np.diag(cov))
        pos = {j: k for k, j in enumerate(self.free)}
        params = []
        for i, par in enumerate(self.model.parameters):
            free = i in pos
            params.append(
                dict(
                    name=par.name,
                    unit=par.unit,
                    nominal=par.nominal,
                    estimate=float(self.g[i]),
                    std=float(std[pos[i]]) if free else 0.0,
                    free=free,
                )
            )
        ids = self.pose_ids if self.pose_ids is not None else np.arange(len(self.residuals))
        return dict(
            model=self.model.name,
            provenance=dict(model_spec=self.model.spec, model_hash=self.model.fingerprint),
            form=self.form,
            method=self.method,
            parameters=params,
            free=self.names,
            covariance=cov.tolist(),
            correlation=self.correlation().to_numpy().tolist(),
            chi2=self.chi2,
            dof=self.dof,
            pvalue=self.pvalue if np.isfinite(self.pvalue) else None,
            iterations=int(self.iterations),
            converged=bool(self.converged),
            prior=self.prior,
            prior_chi2=self.prior_chi2,
            n_poses=len(self.residuals),
            excluded=self.excluded,
            residuals=dict(
                pose=[str(i) for i in ids],
                whitened=self.residuals.tolist(),
                chi2=self.pose_chi2.tolist(),
                weights=None if self.weights is None else self.weights.tolist(),
                pose_weights=None if self.pose_weights is None else self.pose_weights.tolist(),
            ),
            downweighted=self.downweighted,
            noise=None if self.noise is None else self.noise.to_dict(),
            uncertainty=self.uncertainty,
            readings=None
            if self.q is None
            else dict(columns=list(self.model.reading_names), values=self.q.tolist()),
            options=self.options,
            history=self.history,
        )
