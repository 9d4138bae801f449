"""The calibration problem: what is estimated, from where, under which noise, form and prior.

One frozen value that every estimator and analysis takes (Calibrator, OnlineCalibrator,
design, uncertainty, selection, the Monte Carlo), validated once:

    problem = Problem.build(model, fix=["l_post"], sigma_a=5e-5, sigma_s=2e-5)
    Calibrator(problem).fit(q)

The estimation problem is that of eq. 17-19: the free part of g, the readings' covariance
Sigma_as (M_as = Sigma_as^-1), the forward-transform form (with its constraint weights M_c)
and an optional Gaussian prior on g. Solver settings (optimizer, robust loss, factors) are
not part of it: they are the Calibrator's.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from redcal.estimation import FORMS
from redcal.estimation.errors import InputError, RankDeficientError, fix_hint
from redcal.estimation.identifiability import Identifiability, analyse, prior_covers
from redcal.estimation.linalg import whitener
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.transforms import reading_covariance

MAX_WEIGHT = 1e12  # a pose weight scales its inverse covariance: 1e12 is 1e-6 of the std


def weight_ok(w: np.ndarray) -> np.ndarray:
    """Per pose: is the weight usable, finite, positive and at most MAX_WEIGHT (larger ones
    overflow the information matrix: 1e308 gave every std nan)."""
    w = np.asarray(w, float)
    with np.errstate(invalid="ignore"):
        return np.isfinite(w) & (w > 0) & (w <= MAX_WEIGHT)


def pose_weights(weights: np.ndarray | None, K: int) -> np.ndarray | None:
    """Known per-pose weights (pose k's reading covariance Sigma_as / w_k), checked: K of
    them, each as ``weight_ok`` says; None stays None (all 1). ValueError otherwise."""
    if weights is None:
        return None
    w = np.asarray(weights, float).reshape(-1)
    if w.shape != (K,):
        raise InputError(f"{len(w)} pose weights for {K} poses")
    bad = np.flatnonzero(~weight_ok(w))
    if len(bad):
        raise InputError(
            f"pose weights must be positive finite numbers of at most {MAX_WEIGHT:g}: pose "
            f"{bad[0]} has {w[bad[0]]:g}"
        )
    return w


@dataclass
class Prior:
    """Gaussian prior on some parameters: names, mean and covariance (parameter units)."""

    names: Sequence[str]
    mean: np.ndarray
    cov: np.ndarray
    label: str = "user"

    @classmethod
    def tolerances(cls, model: Mechanism, names: Sequence[str] | None = None) -> Prior:
        """Independent priors N(nominal, tolerance^2) from the mechanism's tolerances."""
        idx = model.index(model.parameter_names if names is None else list(names))
        return cls(
            [model.parameter_names[i] for i in idx],
            model.nominal[idx],
            np.diag(model.tolerances[idx] ** 2),
            "tolerances",
        )

    def to_dict(self) -> dict:
        return dict(
            names=list(self.names),
            mean=np.asarray(self.mean, float).tolist(),
            cov=np.asarray(self.cov, float).tolist(),
            label=self.label,
        )

    @classmethod
    def from_dict(cls, data: dict) -> Prior:
        return cls(
            list(data["names"]),
            np.asarray(data["mean"], float),
            np.asarray(data["cov"], float),
            data.get("label", "user"),
        )


BUILD_KEYWORDS = (
    "fix",
    "extra",
    "free",
    "sigma_a",
    "sigma_s",
    "Sigma_as",
    "form",
    "prior",
    "M_c",
    "g0",
)  # the keyword form of a problem (Problem.build), next to an estimator's own settings


@dataclass(frozen=True, eq=False)
class Problem:
    """A calibration problem of ``model`` (build it with ``Problem.build``).

    ``names``: the free parameters (their indices in ``model.parameters``: ``free``);
    ``auto``: at each fit, also fix those of them that the fit's poses cannot identify
    (``fix="auto"``; what was fixed is on the result); ``g0``: the start geometry, which
    holds the fixed parameters (None: the model's data-driven start, else nominal);
    ``Sigma_as``: the reading covariance (n_q, n_q); ``form``: ``ml`` or ``paper``; ``M_c``:
    the constraint weights of the paper form; ``prior``: a Prior or None.
    """

    model: Mechanism
    names: tuple[str, ...]
    Sigma_as: np.ndarray
    form: str = "ml"
    prior: Prior | None = None
    g0: np.ndarray | None = None
    M_c: np.ndarray | None = None
    auto: bool = False

    def __post_init__(self):
        m = self.model
        if self.form not in FORMS:
            raise InputError(f"unknown form {self.form!r}; choose one of {', '.join(FORMS)}")
        names = tuple(self.names)
        m.index(list(names))  # unknown names raise here, by name
        if not names:
            raise InputError("no free parameters left to calibrate")
        if len(set(names)) < len(names):
            raise InputError(f"free parameters named twice: {', '.join(names)}")
        object.__setattr__(self, "names", names)
        S = np.asarray(self.Sigma_as, float)
        whitener(S, "Sigma_as")  # singular or ill-formed: clear error now
        if S.shape != (m.n_q, m.n_q):
            raise InputError(f"Sigma_as must be {m.n_q} x {m.n_q}, got {S.shape}")
        object.__setattr__(self, "Sigma_as", S)
        if self.g0 is not None:
            g0 = np.asarray(self.g0, float)
            if g0.shape != (len(m.parameters),) or not np.all(np.isfinite(g0)):
                raise InputError(
                    f"g0 must be {len(m.parameters)} finite numbers, got shape {g0.shape}"
                )
            object.__setattr__(self, "g0", g0)
        if self.M_c is not None:
            object.__setattr__(self, "M_c", np.asarray(self.M_c, float))
        if self.prior is not None:
            p = self.prior
            m.index(list(p.names))
            n = len(p.names)
            if np.shape(p.mean) != (n,) or np.shape(p.cov) != (n, n):
                raise InputError(
                    f"prior of the wrong size: {n} names, mean of shape {np.shape(p.mean)}, "
                    f"covariance of shape {np.shape(p.cov)}"
                )
        self.prior_parts()  # a prior covariance that is not positive definite: now

    # construction ---------------------------------------------------------------------
    @classmethod
    def build(
        cls,
        model: Mechanism,
        fix: Sequence[str] | str = (),
        extra: Sequence[str] = (),
        free: Sequence[str] | None = None,
        sigma_a: float = 5e-5,
        sigma_s: float = 2e-5,
        Sigma_as: np.ndarray | None = None,
        form: str = "ml",
        prior: str | Prior | None = None,
        M_c: np.ndarray | None = None,
        g0: np.ndarray | None = None,
    ) -> Problem:
        """The problem from the keyword form users write: ``fix`` (names held at ``g0``;
        ``"auto"`` alone or among them: see ``auto``), ``extra`` (optional parameters to
        estimate too), or ``free`` (the free names explicitly, overriding both); noise
        ``sigma_a``/``sigma_s`` (mm, or rad for revolute joints) or a full ``Sigma_as``;
        ``prior``: None, ``"tolerances"`` or a Prior."""
        fix = [fix] if isinstance(fix, str) else list(fix)
        auto = "auto" in fix
        fix = [n for n in fix if n != "auto"]
        model.index(fix + list(extra))  # unknown names raise here, by name
        if free is None:
            free = [n for n in model.default_names if n not in set(fix)] + [
                n for n in extra if n not in model.default_names
            ]
        if isinstance(prior, str):
            if prior != "tolerances":
                raise InputError(f"unknown prior {prior!r}; use 'tolerances' or a Prior")
            prior = Prior.tolerances(model)
        return cls(
            model=model,
            names=tuple(free),
            Sigma_as=reading_covariance(model, sigma_a, sigma_s) if Sigma_as is None else Sigma_as,
            form=form,
            prior=prior,
            g0=g0,
            M_c=M_c,
            auto=auto,
        )

    @classmethod
    def of(cls, problem: Problem | Mechanism, owner: str, **keywords) -> Problem:
        """``problem`` itself, or the problem ``build`` makes of a model and ``keywords``
        (the keyword form of an estimator ``owner``: given a Problem, none is taken)."""
        if not isinstance(problem, Problem):
            return cls.build(problem, **keywords)
        if keywords:
            raise TypeError(
                f"{owner}(problem, ...) takes its own settings only, not "
                f"{', '.join(keywords)} (those are the Problem's)"
            )
        return problem

    def replace(self, **changes) -> Problem:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def with_free(self, names: Sequence[str]) -> Problem:
        """The same problem with the free parameters ``names`` (no automatic fixing)."""
        return self.replace(names=tuple(names), auto=False)

    # derived --------------------------------------------------------------------------
    @property
    def free(self) -> np.ndarray:
        """Indices of the free parameters in ``model.parameters``."""
        return self.model.index(list(self.names))

    @property
    def geometry(self) -> np.ndarray:
        """The geometry without data: ``g0`` when given, else nominal."""
        return (self.model.nominal if self.g0 is None else self.g0).copy()

    def start_geometry(self, q: np.ndarray) -> np.ndarray:
        """The geometry a fit starts from (and holds the fixed parameters at): ``g0`` when
        given, else the model's data-driven start (``Mechanism.start``, e.g. a URDF robot's
        base frame by rigid registration of the readings), else the nominal geometry."""
        if self.g0 is not None or self.model.start is None:
            return self.geometry
        return np.asarray(self.model.start(np.asarray(q, float)), float)

    def prior_parts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(positions in the free vector, mean, covariance) of the prior on the free
        parameters, or None."""
        if self.prior is None:
            return None
        names = list(self.prior.names)
        keep = [i for i, n in enumerate(names) if n in self.names]
        if not keep:
            return None
        pos = [self.names.index(names[i]) for i in keep]
        mean = np.asarray(self.prior.mean, float)[keep]
        cov = np.asarray(self.prior.cov, float)[np.ix_(keep, keep)]
        whitener(cov, "prior covariance")
        return np.array(pos), mean, cov

    def prior_information(self) -> np.ndarray | None:
        """The prior's information on the free parameters (n, n, parameter units), or None."""
        parts = self.prior_parts()
        if parts is None:
            return None
        pos, _, cov = parts
        n = len(self.names)
        info = np.zeros((n, n))
        info[np.ix_(pos, pos)] = np.linalg.inv(cov)
        return info

    def analyse(self, H: np.ndarray, g: np.ndarray | None = None) -> Identifiability:
        """Identifiability of the free parameters from redundancy matrices H (K, n_q, n_g)."""
        return analyse(
            self.model, H, self.Sigma_as, list(self.names), g=self.geometry if g is None else g
        )

    def dependent(self, H: np.ndarray, g: np.ndarray | None = None) -> list[str]:
        """The free parameters that ``fix="auto"`` fixes at these poses: fixing them leaves a
        full-rank problem (identifiability's pivoted ``dependent``)."""
        return self.analyse(H, g).dependent

    def check_identifiable(self, H: np.ndarray, g: np.ndarray | None = None) -> None:
        """Raise RankDeficientError (with ``dependent``) naming the combinations that the
        poses' H (K, n_q, n_g) do not identify, unless the prior covers them."""
        ident = self.analyse(H, g)
        if ident.full_rank:
            return
        if prior_covers(ident.null_space, self.prior_information()):
            return
        combos = "; ".join(ident.null_statements())
        dep = list(ident.dependent)
        raise RankDeficientError(
            f"the free parameters are not identifiable from these {H.shape[0]} poses: "
            f"rank {ident.rank} of {len(self.names)}; {combos}. "
            f'Fix {" and ".join(dep)} ({fix_hint(dep)}, or fix="auto") or give a prior '
            '(prior="tolerances").',
            dependent=dep,
        )

    # JSON -----------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """The problem as JSON (the model by name only: it is stored beside it)."""
        return dict(
            free=list(self.names),
            auto=self.auto,
            Sigma_as=self.Sigma_as.tolist(),
            form=self.form,
            M_c=None if self.M_c is None else self.M_c.tolist(),
            g0=None if self.g0 is None else self.g0.tolist(),
            prior=None if self.prior is None else self.prior.to_dict(),
        )

    @classmethod
    def from_dict(cls, model: Mechanism, data: dict) -> Problem:
        prior, M_c, g0 = data.get("prior"), data.get("M_c"), data.get("g0")
        return cls(
            model=model,
            names=tuple(data["free"]),
            Sigma_as=np.asarray(data["Sigma_as"], float),
            form=data.get("form", "ml"),
            prior=None if prior is None else Prior.from_dict(prior),
            g0=None if g0 is None else np.asarray(g0, float),
            M_c=None if M_c is None else np.asarray(M_c, float),
            auto=bool(data.get("auto", False)),
        )


__all__ = ["Prior", "Problem"]
