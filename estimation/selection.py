"""Model selection: which free-parameter set do the data support?

Cross-validation (``cross_validate``): the poses are split into k folds (seeded, by pose);
each fold is predicted from a calibration on the others (sensor readings from the actuator
readings, ``redcal.estimation.validate.predict``), and the RMSE of all these out-of-sample
predictions is the cross-validated RMSE (Hastie, Tibshirani & Friedman, *The Elements of
Statistical Learning*, 2nd ed., 2009, sec. 7.10).

Information criteria (``information_criteria``), for the Gaussian likelihood with known
reading noise: -2 log L(g) = chi2(g) + c, where c = K n_q log(2 pi) + K log det Sigma_as is
the same for every candidate and is dropped. With k free geometry parameters and K poses,

    AIC = chi2 + 2 k               (Akaike 1974, IEEE Trans. Autom. Control 19, 716)
    BIC = chi2 + k ln K            (Schwarz 1978, Ann. Statist. 6, 461)

The pose unknowns are eliminated in every candidate alike (K times the same number of
nuisance parameters), so their penalty is common and cancels in every comparison. BIC's
sample size is the number of poses: the poses are the independent units, and the Fisher
information grows in proportion to them (Kass & Raftery 1995, JASA 90, 773, sec. 4.1).

The rule (``Comparison.choice``): among the identifiable candidates, the one with the
smallest BIC. BIC is consistent (it finds the true set as K grows), while AIC prefers the
set that predicts best and may keep spurious parameters; the cross-validated RMSE and AIC
are reported beside it, and their disagreement with BIC is stated. Differences of BIC
above 10 are "very strong" evidence (Kass & Raftery 1995, sec. 3.2); below 2 the data do
not tell the candidates apart, and the smaller set is then named as sufficient.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.errors import CalibrationError, InputError
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.pointerror import point_figures, point_lines
from redcal.estimation.problem import BUILD_KEYWORDS, Problem
from redcal.estimation.redundancy import redundancy
from redcal.estimation.results import CalibrationResult
from redcal.estimation.validate import predict

STRONG = 10.0  # BIC difference of very strong evidence (Kass & Raftery 1995)
INDISTINCT = 2.0  # below this BIC difference the data do not tell two sets apart


# cross-validation ----------------------------------------------------------------------
def folds(n_poses: int, k: int, seed: int = 0) -> np.ndarray:
    """Fold index (0 .. k-1) of each pose: a seeded random permutation dealt round-robin,
    so fold sizes differ by at most one."""
    if k < 2:
        raise InputError(f"cross-validation needs at least 2 folds, got {k}")
    if k > n_poses:
        raise InputError(f"{k} folds for {n_poses} poses: at most one fold per pose")
    order = np.random.default_rng(seed).permutation(n_poses)
    out = np.empty(n_poses, int)
    out[order] = np.arange(n_poses) % k
    return out


@dataclass
class CrossValidation:
    """Out-of-sample sensor prediction errors of k-fold cross-validation."""

    model: Mechanism
    k: int
    seed: int
    fold: np.ndarray  # (K,) fold of each pose
    errors: np.ndarray  # (K, n_s) measured minus predicted, from the other folds' fit
    pose_ids: np.ndarray

    @property
    def rmse(self) -> float:
        return float(np.sqrt(np.mean(self.errors**2)))

    def fold_rmse(self) -> np.ndarray:
        return np.array([np.sqrt(np.mean(self.errors[self.fold == f] ** 2)) for f in range(self.k)])

    def axis_rmse(self) -> np.ndarray:
        return np.sqrt(np.mean(self.errors**2, axis=0))

    @property
    def points(self) -> dict[str, dict[str, float]]:
        """Per tracked point, the RMSE and max of the out-of-sample error norm."""
        return point_figures(self.model, self.errors)

    def summary(self) -> str:
        unit = self.model.length_unit
        per = ", ".join(
            f"{n} {v:.4e}" for n, v in zip(self.model.sensor_names, self.axis_rmse(), strict=True)
        )
        return "\n".join(
            [
                f"cross-validated RMSE ({self.k} folds by pose, seed {self.seed}): "
                f"{self.rmse:.4e} {unit} (per sensor: {per})"
            ]
            + point_lines(self.model, self.errors, "cross-validated")
        )

    def to_dict(self) -> dict:
        return dict(
            folds=self.k,
            seed=self.seed,
            rmse=self.rmse,
            points=self.points,
            fold_rmse=self.fold_rmse().tolist(),
            per_axis={
                n: float(v) for n, v in zip(self.model.sensor_names, self.axis_rmse(), strict=True)
            },
            fold=self.fold.tolist(),
            pose=[str(i) for i in self.pose_ids],
        )


def cross_validate(
    calibrator: Calibrator,
    q: np.ndarray,
    k: int = 5,
    seed: int = 0,
    pose_ids: Sequence | None = None,
) -> CrossValidation:
    """k-fold cross-validated sensor predictions of ``calibrator``'s configuration on
    readings q (K, n_q). A fold whose training poses do not identify the free parameters,
    or whose poses cannot be predicted, raises CalibrationError naming the fold."""
    model = calibrator.model
    q = np.asarray(q, float)
    ids = np.asarray([str(i) for i in range(len(q))] if pose_ids is None else pose_ids, str)
    fold = folds(len(q), k, seed)
    errors = np.full((len(q), model.n_s), np.nan)
    for f in range(k):
        test = fold == f
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = calibrator.fit(q[~test], ids[~test])
        except CalibrationError as exc:
            raise CalibrationError(f"cross-validation fold {f + 1} of {k}: {exc}") from None
        pr = predict(model, q[test, : model.n_a], res.g, jacobians=False)
        if not pr.converged.all():
            bad = ids[test][~pr.converged]
            raise CalibrationError(
                f"cross-validation fold {f + 1} of {k}: the kinematics do not converge at "
                f"poses {', '.join(bad[:20])} with that fold's geometry"
            )
        errors[test] = q[test, model.n_a :] - pr.s
    return CrossValidation(model, k, seed, fold, errors, ids)


# candidate parameter sets -----------------------------------------------------------
def named_sets(model: Mechanism) -> dict[str, tuple[str, ...]]:
    """The sets a candidate may name: ``default`` (the model's default free set), ``all``
    (every parameter, extras included) and the model's own ``parameter_sets``."""
    out = {"default": model.default_names, "all": model.parameter_names}
    out.update({k: tuple(v) for k, v in (model.parameter_sets or {}).items()})
    return out


def parse_set(
    model: Mechanism, text: str, known: Mapping[str, Sequence[str]] | None = None
) -> tuple[str, list[str]]:
    """A candidate from ``"NAME: TERM ..."``. A term is a set name (``default``, ``all``,
    one of the model's parameter_sets or of the ``known`` candidates defined before, which
    adds its parameters), a parameter name or ``+name`` (adds it) or ``-name`` (removes a
    parameter, or a whole set). Without ``NAME:`` the text itself names the candidate.
    Unknown names raise InputError."""
    label, sep, body = text.partition(":")
    if not sep:
        label, body = text.strip(), text
    label = label.strip()
    terms = body.split()
    if not label or not terms:
        raise InputError(f"parameter set {text!r}: expected 'NAME: TERM ...'")
    sets = {**named_sets(model), **(known or {})}
    chosen: list[str] = []
    for term in terms:
        sign, name = (term[0], term[1:]) if term[0] in "+-" else ("+", term)
        if name in sets:
            names = list(sets[name])
        elif name in model.parameter_names:
            names = [name]
        else:
            raise InputError(
                f"parameter set {label!r}: unknown parameter or set '{name}' for model "
                f"{model.name}; sets: {', '.join(sets)}; parameters: "
                f"{', '.join(model.parameter_names)}"
            )
        if sign == "+":
            chosen += [n for n in names if n not in chosen]
        else:
            chosen = [n for n in chosen if n not in names]
    if not chosen:
        raise InputError(f"parameter set {label!r} leaves no free parameter")
    return label, chosen


def candidate_sets(
    model: Mechanism, specs: Sequence[str], fix: Sequence[str] = ()
) -> dict[str, list[str]]:
    """Candidates from set names and ``"NAME: TERM ..."`` specs (``parse_set``), in order;
    ``fix`` removes parameters from every candidate. Duplicate names raise InputError."""
    out: dict[str, list[str]] = {}
    for spec in specs:
        label, names = parse_set(model, spec, out)
        if label in out:
            raise InputError(f"parameter set {label!r} is given twice")
        names = [n for n in names if n not in set(fix)]
        if not names:
            raise InputError(f"parameter set {label!r} leaves no free parameter after fix=")
        out[label] = names
    if not out:
        raise InputError("no candidate parameter sets given")
    return out


# information criteria and comparison -------------------------------------------------
def information_criteria(chi2: float, k: int, n_poses: int) -> tuple[float, float]:
    """(AIC, BIC) of a Gaussian fit with known noise: chi2 + 2k and chi2 + k ln K (module
    docstring)."""
    return float(chi2 + 2 * k), float(chi2 + k * np.log(n_poses))


@dataclass
class Candidate:
    """One candidate's fit and statistics; ``status`` is ``ok``, ``rank deficient`` or
    ``failed`` (``message`` says why)."""

    name: str
    free: list[str]
    status: str
    rank: int
    condition: float | None
    message: str = ""
    result: CalibrationResult | None = None
    cv: CrossValidation | None = None
    n_poses: int = 0
    null_combinations: list[str] = field(default_factory=list)

    @property
    def k(self) -> int:
        return len(self.free)

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def criteria(self) -> tuple[float, float] | None:
        if self.result is None:
            return None
        return information_criteria(self.result.chi2, self.k, self.n_poses)

    def row(self) -> dict:
        r = self.result
        aic, bic = self.criteria or (np.nan, np.nan)
        return dict(
            candidate=self.name,
            k=self.k,
            status=self.status,
            rank=self.rank,
            condition=np.nan if self.condition is None else self.condition,
            chi2=np.nan if r is None else r.chi2,
            dof=np.nan if r is None else r.dof,
            chi2_per_dof=np.nan if r is None or r.dof <= 0 else r.chi2 / r.dof,
            pvalue=np.nan if r is None else r.pvalue,
            aic=aic,
            bic=bic,
            cv_rmse=np.nan if self.cv is None else self.cv.rmse,
        )


@dataclass
class Comparison:
    """Candidates side by side, and the set the data support (module docstring)."""

    model: Mechanism
    candidates: list[Candidate]
    cv_folds: int | None
    cv_seed: int
    noise: dict | None = None  # the noise estimate all candidates were compared at

    def table(self) -> pd.DataFrame:
        frame = pd.DataFrame([c.row() for c in self.candidates])
        ok = frame["status"] == "ok"
        for col in ("aic", "bic"):
            frame[f"d_{col}"] = np.where(ok, frame[col] - frame.loc[ok, col].min(), np.nan)
        return frame

    def _best(self, column: str) -> Candidate | None:
        t = self.table()
        t = t[(t["status"] == "ok") & np.isfinite(t[column])]
        if t.empty:
            return None
        # ties (within 1e-9 relative) go to the smaller set, then to the order given
        best = t[column].min()
        near = t[t[column] <= best + 1e-9 * max(abs(best), 1.0)].sort_values("k", kind="stable")
        return self.candidates[int(near.index[0])]

    @property
    def choice(self) -> Candidate | None:
        """The identifiable candidate of smallest BIC; among those within INDISTINCT of it,
        the smallest set."""
        best = self._best("bic")
        if best is None:
            return None
        t = self.table()
        near = t[(t["status"] == "ok") & (t["d_bic"] <= INDISTINCT)].sort_values("k", kind="stable")
        return self.candidates[int(near.index[0])]

    def verdict(self) -> str:
        choice = self.choice
        if choice is None:
            return "No candidate could be fitted: " + "; ".join(
                f"{c.name}: {c.status}" for c in self.candidates
            )
        t = self.table().set_index("candidate")
        others = t[(t["status"] == "ok") & (t.index != choice.name)]
        lines = [f"The data support '{choice.name}' ({choice.k} parameters): smallest BIC"]
        if len(others):
            gap = others["bic"].min() - t.loc[choice.name, "bic"]
            runner = others["bic"].idxmin()
            if gap < 0:
                lines[0] = (
                    f"The data support '{choice.name}' ({choice.k} parameters): '{runner}' has "
                    f"a BIC only {-gap:.2f} smaller (< {INDISTINCT:g}, not distinguishable), "
                    "so the smaller set suffices"
                )
            else:
                strength = (
                    "very strong evidence"
                    if gap > STRONG
                    else "positive evidence"
                    if gap > INDISTINCT
                    else "not distinguishable"
                )
                lines[0] += f", {gap:.2f} below '{runner}' ({strength})"
        lines[0] += "."
        for label, col in (("AIC", "aic"), ("cross-validated RMSE", "cv_rmse")):
            best = self._best(col)
            if best is not None and best.name != choice.name:
                lines.append(f"  {label} prefers '{best.name}'.")
            elif best is not None:
                lines.append(f"  {label} agrees.")
        if choice.result is not None and choice.result.pvalue < 0.01:
            lines.append(
                f"  but its chi2/dof is {choice.result.chi2 / choice.result.dof:.3f} "
                f"(p = {choice.result.pvalue:.2g}): no candidate explains the data to the noise "
                "level (wrong noise, outliers, or a missing parameter)"
            )
        for c in self.candidates:
            if not c.ok:
                lines.append(f"  '{c.name}': {c.status}: {c.message}")
        return "\n".join(lines)

    def summary(self) -> str:
        head = f"model selection for {self.model.name}: {len(self.candidates)} candidate sets"
        lines = [head, "=" * len(head)]
        lines.append(
            f"{'candidate':<22} {'k':>3} {'rank':>4} {'cond':>9} {'chi2':>11} {'dof':>5} "
            f"{'AIC':>11} {'BIC':>11} {'dBIC':>9} {'cv rmse':>11}"
        )
        for _, r in self.table().iterrows():

            def f(v, spec):
                width = int(re.match(r"\d+", spec).group())
                return format(v, spec) if np.isfinite(v) else f"{'-':>{width}}"

            lines.append(
                f"{r['candidate'][:22]:<22} {r['k']:>3} {r['rank']:>4} {f(r['condition'], '9.3g')} "
                f"{f(r['chi2'], '11.2f')} {f(r['dof'], '5.0f')} {f(r['aic'], '11.2f')} "
                f"{f(r['bic'], '11.2f')} {f(r['d_bic'], '9.2f')} {f(r['cv_rmse'], '11.4e')}"
                + ("" if r["status"] == "ok" else f"  ({r['status']})")
            )
        cv = (
            f"{self.cv_folds}-fold cross-validation by pose, seed {self.cv_seed}"
            if self.cv_folds
            else "no cross-validation"
        )
        for c in self.candidates:
            e = None if c.result is None else c.result.training_errors
            if e is not None:
                lines += point_lines(self.model, e, f"{c.name[:22]:<22} training")
            if c.cv is not None:
                lines += point_lines(self.model, c.cv.errors, f"{c.name[:22]:<22} cv")
        lines.append(
            f"AIC = chi2 + 2k, BIC = chi2 + k ln K (K poses); rank and cond: of the "
            f"identification matrix at the start geometry (tolerance units); {cv}"
        )
        if self.noise is not None:
            groups = self.noise.get("groups", {})
            lines.append(
                f"compared at the noise estimated with '{self.noise['candidate']}': "
                + ", ".join(f"{g} sigma {d['sigma']:.4g}" for g, d in groups.items())
            )
        lines.append(self.verdict())
        return "\n".join(lines)

    def to_dict(self) -> dict:
        t = self.table()
        rows = []
        for c, (_, r) in zip(self.candidates, t.iterrows(), strict=True):
            d = {
                k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                for k, v in r.items()
            }
            d.update(free=c.free, message=c.message, null_combinations=c.null_combinations)
            if c.result is not None:
                d["estimate"] = dict(zip(c.result.names, c.result.params.tolist(), strict=True))
                d["std"] = dict(zip(c.result.names, c.result.bse.tolist(), strict=True))
                d["training"] = c.result.training()
            if c.cv is not None:
                d["cv"] = c.cv.to_dict()
            rows.append(d)
        choice = self.choice
        return dict(
            model=self.model.name,
            unit=self.model.length_unit,
            criteria=dict(
                aic="chi2 + 2 k",
                bic="chi2 + k ln K (K poses)",
                rule=f"smallest BIC; within {INDISTINCT:g} of it the smallest set",
            ),
            cv_folds=self.cv_folds,
            cv_seed=self.cv_seed,
            candidates=rows,
            choice=None if choice is None else choice.name,
            verdict=self.verdict(),
            noise=self.noise,
        )


REGISTRATION = "registration only"  # the row of a model's registration set (validate's baseline)


def with_registration(
    model: Mechanism, candidates: Mapping[str, Sequence[str]], fix: Sequence[str] = ()
) -> dict[str, tuple[str, ...]]:
    """The candidates with, first, the row "registration only" for a model that declares a
    ``registration`` parameter set (its estimated base or measurement frame and tool, the rest
    nominal: the uncalibrated machine once registered, validate's baseline), less the
    parameters ``fix`` (held in every candidate). Unchanged when the model has no such set,
    or a candidate already is it."""
    out = {k: tuple(v) for k, v in candidates.items()}
    reg = tuple(n for n in (model.parameter_sets or {}).get("registration", ()) if n not in fix)
    if not reg or any(set(v) == set(reg) for v in out.values()) or REGISTRATION in out:
        return out
    return {REGISTRATION: reg, **out}


def compare(
    problem: Problem | Mechanism,
    q: np.ndarray,
    candidates: Mapping[str, Sequence[str]],
    cv: int | None = 5,
    seed: int = 0,
    pose_ids: Sequence | None = None,
    estimate_noise: bool = False,
    registration: bool = True,
    **options,
) -> Comparison:
    """Fit every candidate free set to readings q (K, n_q) as ``problem.with_free(set)``
    (noise, form, start geometry; no prior) with the Calibrator solver settings ``options``
    (e.g. a robust loss) and compare them (module docstring). ``problem`` may be a model
    with ``Problem.build``'s keywords among ``options`` (not ``free``/``fix``/``extra``/
    ``prior``). Candidates the poses cannot identify are reported as rank deficient (with
    their null combinations), not fitted. ``registration``: for a model with a registration
    set, the row "registration only" comes first (``with_registration``: the whole set; pass
    ``registration=False`` and candidates from ``with_registration(model, sets, fix)`` to hold
    some of it), a candidate like the others (its chi-square, criteria, cross-validation and
    point errors beside theirs).

    ``estimate_noise``: the reading noise is first estimated (variance components) with the
    largest identifiable candidate, and every candidate is then compared at that noise: the
    convention of Mallows' C_p, whose sigma comes from the largest model, which is unbiased
    when that model contains the true one (Mallows 1973, Technometrics 15, 661)."""
    for key in ("free", "fix", "extra", "prior", "estimate_noise"):
        if key in options:
            raise InputError(f"compare sets {key!r} itself; do not pass it")
    first = list(next(iter(candidates.values())))
    if isinstance(problem, Problem):
        problem = problem.with_free(first)
    else:
        kw = {k: options.pop(k) for k in BUILD_KEYWORDS if k in options}
        problem = Problem.build(problem, free=first, **kw)
    if problem.prior is not None:
        raise InputError("compare fits without a prior (its criteria count the poses only)")
    model = problem.model
    if registration:
        candidates = with_registration(model, candidates)
    q = np.asarray(q, float)
    red = redundancy(model, q, problem.geometry, problem.Sigma_as, problem.form)
    H = red.H[red.converged]
    idents = {name: problem.with_free(list(free)).analyse(H) for name, free in candidates.items()}
    noise = None
    if estimate_noise:
        full = [n for n, i in idents.items() if i.full_rank]
        if full:
            widest = max(full, key=lambda n: len(candidates[n]))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = Calibrator(
                    problem.with_free(list(candidates[widest])), estimate_noise=True, **options
                ).fit(q, pose_ids)
            problem = problem.replace(Sigma_as=res.Sigma_as)
            noise = dict(candidate=widest, **res.noise.to_dict())
    out = []
    for name, free in candidates.items():
        free = list(free)
        ident = idents[name]
        cond = ident.condition_number
        base = dict(
            name=name,
            free=free,
            rank=ident.rank,
            condition=cond if np.isfinite(cond) else None,
            n_poses=int(red.converged.sum()),
        )
        if not ident.full_rank:
            out.append(
                Candidate(
                    status="rank deficient",
                    message=f"rank {ident.rank} of {len(free)}; not identifiable: "
                    + "; ".join(ident.null_combinations()),
                    null_combinations=ident.null_combinations(),
                    **base,
                )
            )
            continue
        cal = Calibrator(problem.with_free(free), **options)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = cal.fit(q, pose_ids)
            cvr = None if not cv else cross_validate(cal, q, cv, seed, pose_ids)
        except CalibrationError as exc:
            out.append(Candidate(status="failed", message=str(exc), **base))
            continue
        base["n_poses"] = len(res.residuals)
        out.append(Candidate(status="ok", result=res, cv=cvr, **base))
    return Comparison(model, out, cv, seed, noise)
