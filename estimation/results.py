"""The calibration result object, in the manner of statsmodels' results.

Derived quantities (std, correlation, intervals) are computed from the stored
information matrix when asked, never stored twice.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.noise import NoiseEstimate
from redcal.estimation.pointerror import point_figures, point_lines
from redcal.estimation.problem import Prior, Problem

if TYPE_CHECKING:  # pandas is imported only when a Series or DataFrame is asked for
    import pandas as pd


@dataclass
class CalibrationResult:
    """Estimate of g, its marginal covariance, and the fit's statistics.

    ``problem`` is the problem fitted (redcal.estimation.problem.Problem: after
    ``fix="auto"``, the free set it chose; ``auto_fixed`` names what it fixed); ``g`` is the
    full parameter vector (fixed parameters at their given values); ``free`` indexes the
    estimated ones (``names`` names them); ``information`` is the Fisher information of the
    free parameters (sum_k H_k^T M_as H_k, prior included), whose inverse is the marginal
    covariance. ``residuals`` are the whitened per-pose discrepancies W Delta_q_k.
    ``Sigma_as`` is the reading covariance of the fit (the estimated one after noise
    estimation, else the problem's); ``settings`` the estimator's (JSON: robust loss,
    optimizer, drift, ...).
    """

    problem: Problem
    g: np.ndarray
    information: np.ndarray
    residuals: np.ndarray  # (K, n_q), whitened
    dof: int
    iterations: int
    converged: bool
    method: str = "batch"
    weights: np.ndarray | None = None  # robust per-pose weights (1 = full weight)
    excluded: list[str] = field(default_factory=list)  # poses left out, by id
    pose_ids: np.ndarray | None = None
    prior_chi2: float = 0.0
    auto_fixed: list[str] = field(default_factory=list)  # what fix="auto" fixed
    Sigma_as: np.ndarray | None = None  # reading covariance of the fit (default the problem's)
    settings: dict = field(default_factory=dict)
    history: list[dict] | None = None  # online: estimate and std after each update
    q: np.ndarray | None = None  # (K, n_q) readings of the poses used (for reports)
    noise: NoiseEstimate | None = None  # variance components (estimate_noise)
    pose_weights: np.ndarray | None = None  # known per-pose weights (covariance Sigma_as / w)
    uncertainty: dict | None = None  # bootstrap / profile intervals (redcal.estimation.uncertainty)

    def __post_init__(self):
        self.Sigma_as = np.asarray(
            self.problem.Sigma_as if self.Sigma_as is None else self.Sigma_as, float
        )

    # the problem fitted ----------------------------------------------------------
    @property
    def model(self) -> Mechanism:
        return self.problem.model

    @property
    def free(self) -> np.ndarray:
        return self.problem.free

    @property
    def names(self) -> list[str]:
        return list(self.problem.names)

    @property
    def form(self) -> str:
        return self.problem.form

    @property
    def prior(self) -> str | None:
        """The prior's label (None without a prior)."""
        return None if self.problem.prior is None else self.problem.prior.label

    @property
    def options(self) -> dict:
        """The fit's settings, auto-fixed parameters and reading covariances as JSON (the
        ``options`` of the result files)."""
        return dict(
            auto_fixed=list(self.auto_fixed),
            **self.settings,
            Sigma_as=self.Sigma_as.tolist(),
            configured_Sigma_as=self.problem.Sigma_as.tolist(),
        )

    # statsmodels-like accessors --------------------------------------------------
    @property
    def params(self) -> pd.Series:
        import pandas as pd

        return pd.Series(self.g[self.free], index=self.names, name="estimate")

    def cov_params(self) -> pd.DataFrame:
        import pandas as pd

        return pd.DataFrame(np.linalg.inv(self.information), index=self.names, columns=self.names)

    @property
    def covariance(self) -> np.ndarray:
        return np.linalg.inv(self.information)

    @property
    def bse(self) -> pd.Series:
        import pandas as pd

        return pd.Series(np.sqrt(np.diag(self.covariance)), index=self.names, name="std")

    std = bse

    def correlation(self) -> pd.DataFrame:
        import pandas as pd

        return pd.DataFrame(self._correlation(), index=self.names, columns=self.names)

    def _correlation(self) -> np.ndarray:
        C = self.covariance
        d = np.sqrt(np.diag(C))
        return C / np.outer(d, d)

    def conf_int(self, alpha: float = 0.05) -> pd.DataFrame:
        import pandas as pd

        lower, upper = self._interval(alpha)
        return pd.DataFrame({"lower": lower, "upper": upper}, index=self.names)

    def _interval(self, alpha: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
        """The free parameters' normal (1 - alpha) intervals, estimate -+ z std (numpy)."""
        from redcal.estimation.distributions import norm_ppf

        z = norm_ppf(1 - alpha / 2)
        est, s = self.g[self.free], np.sqrt(np.diag(self.covariance))
        return est - z * s, est + z * s

    @property
    def chi2(self) -> float:
        """Sum of squared whitened residuals (robust weights applied), eq. 17, plus the
        prior's (and drift links') terms, whose rows ``dof`` counts too."""
        w = np.ones(len(self.residuals)) if self.weights is None else self.weights
        return float(np.sum(w[:, None] * self.residuals**2)) + self.prior_chi2

    def check_finite(self) -> CalibrationResult:
        """Raise CalibrationError unless the estimate, its std and the chi-square are finite
        numbers (a fit that overflowed is no result to print as one); returns itself."""
        from redcal.estimation.errors import CalibrationError

        with np.errstate(invalid="ignore", over="ignore"):
            values = {"estimate": self.g, "information": self.information, "chi-square": self.chi2}
            if np.all(np.isfinite(self.information)):
                try:
                    values["std"] = np.sqrt(np.abs(np.diag(self.covariance)))
                except np.linalg.LinAlgError:
                    values["std"] = np.nan
            bad = [what for what, v in values.items() if not np.all(np.isfinite(v))]
        if bad:
            raise CalibrationError(
                f"the fit ended with a {' and '.join(bad)} that is not finite (overflow: readings "
                "or weights too large for the model?); no result"
            )
        return self

    @property
    def pvalue(self) -> float:
        from redcal.estimation.distributions import chi2_sf

        return float(chi2_sf(self.chi2, self.dof)) if self.dof > 0 else float("nan")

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

    @property
    def training_errors(self) -> np.ndarray | None:
        """Measured minus predicted sensor readings (K, n_s) of the poses fitted, predicted
        from their measured actuators at g (``prediction.predict``), as FIGAROH and a
        metrologist count the training error; None without the readings, where the
        actuators do not fix the pose, or where a pose's kinematics do not converge."""
        if self.q is None or self.model.dof != self.model.n_a or len(self.q) == 0:
            return None
        from redcal.estimation.prediction import predict

        m = self.model
        pr = predict(m, self.q[:, : m.n_a], self.g, jacobians=False)
        return self.q[:, m.n_a :] - pr.s if pr.converged.all() else None

    def training(self) -> dict | None:
        """RMSE and max of the training errors over all readings, and per tracked point of
        the error norm (``pointerror``); None where ``training_errors`` is."""
        e = self.training_errors
        if e is None:
            return None
        return dict(
            rmse=float(np.sqrt(np.mean(e**2))),
            max=float(np.max(np.abs(e))),
            points=point_figures(self.model, e),
        )

    # presentation ----------------------------------------------------------------
    def table(self, truth: np.ndarray | None = None) -> pd.DataFrame:
        import pandas as pd

        return pd.DataFrame(self._rows(truth))

    def _rows(self, truth: np.ndarray | None = None) -> list[dict]:
        """The rows of ``table`` (the summary prints them without pandas): per parameter
        its estimate, std and 95% interval (``conf_int``)."""
        m = self.model
        rows = []
        std = np.sqrt(np.diag(self.covariance))
        lower, upper = self._interval()
        pos = {j: k for k, j in enumerate(self.free)}
        for i, par in enumerate(m.parameters):
            if par.extra and i not in pos:
                continue
            free = i in pos
            row = {
                "parameter": par.name,
                "unit": par.unit,
                "nominal": par.nominal,
                "estimate": self.g[i],
                "std": std[pos[i]] if free else 0.0,
                "ci_lower": lower[pos[i]] if free else np.nan,
                "ci_upper": upper[pos[i]] if free else np.nan,
                "free": free,
            }
            if truth is not None:
                row["true"] = truth[i]
                row["error"] = self.g[i] - truth[i]
            rows.append(row)
        return rows

    def summary(self, truth: np.ndarray | None = None) -> str:
        head = (
            f"redcal calibration of {self.model.name}  ({self.method}, form {self.form}"
            + (f", prior {self.prior}" if self.prior else "")
            + (f", robust {self.settings['robust']}" if self.settings.get("robust") else "")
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
        for r in self._rows(truth):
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
        train, e = self.training(), self.training_errors
        if train is not None:
            unit = self.model.length_unit
            lines.append(
                f"training RMSE {train['rmse']:.4e} {unit}, max {train['max']:.4e} {unit} "
                "(readings, predicted from the measured actuators)"
            )
            lines += point_lines(self.model, e, "training")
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
        given here as ``model``). Files without a ``problem`` (redcal before it had one) give
        the problem from their free set, form, reading covariance and prior label (a prior
        other than the tolerances by label only: on no parameter)."""
        from redcal.estimation.models import model_of_record

        model = model_of_record(data, source, model)
        by_name = {p["name"]: p for p in data["parameters"]}
        g = np.array(
            [
                by_name[n]["estimate"] if n in by_name else v
                for n, v in zip(model.parameter_names, model.nominal, strict=True)
            ]
        )
        options = dict(data.get("options") or {})
        problem = _recorded_problem(model, data, options, source)
        res = data.get("residuals") or {}
        readings = data.get("readings")
        weights = res.get("weights")
        Sigma_as = options.pop("Sigma_as", None)
        options.pop("configured_Sigma_as", None)
        auto_fixed = list(options.pop("auto_fixed", None) or [])
        return cls(
            problem=problem,
            g=g,
            information=np.linalg.inv(np.asarray(data["covariance"], float)),
            residuals=np.asarray(res.get("whitened", np.zeros((0, model.n_q))), float),
            dof=int(data["dof"]),
            iterations=int(data["iterations"]),
            converged=bool(data["converged"]),
            method=data.get("method", "batch"),
            weights=None if weights is None else np.asarray(weights, float),
            excluded=list(data.get("excluded", [])),
            pose_ids=np.asarray(res.get("pose", []), str) if res.get("pose") else None,
            prior_chi2=float(data.get("prior_chi2", 0.0)),
            auto_fixed=auto_fixed,
            Sigma_as=None if Sigma_as is None else np.asarray(Sigma_as, float),
            settings=options,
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
            correlation=self._correlation().tolist(),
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
            training=self.training(),
            noise=None if self.noise is None else self.noise.to_dict(),
            uncertainty=self.uncertainty,
            readings=None
            if self.q is None
            else dict(columns=list(self.model.reading_names), values=self.q.tolist()),
            options=self.options,
            problem=self.problem.to_dict(),
            history=self.history,
        )


def _recorded_problem(model: Mechanism, data: dict, options: dict, source: str) -> Problem:
    """The problem of a result file: its ``problem``, or for files written before results
    had one, the problem rebuilt from the free set, form, reading covariance and prior."""
    if data.get("problem") is not None:
        return Problem.from_dict(model, data["problem"])
    Sigma_as = options.get("configured_Sigma_as", options.get("Sigma_as"))
    if Sigma_as is None:
        raise ValueError(f"{source}: the result does not record its reading covariance")
    label = data.get("prior")
    prior = None
    if label == "tolerances":
        prior = Prior.tolerances(model, data["free"])
    elif label is not None:
        prior = Prior([], np.zeros(0), np.zeros((0, 0)), label)
    return Problem(
        model=model,
        names=tuple(data["free"]),
        Sigma_as=np.asarray(Sigma_as, float),
        form=data["form"],
        prior=prior,
    )
