"""Identifiability and observability of g from a pose set, on the redundancy matrices H_k.

The stacked identification matrix is J = [W H_k D]_k: rows whitened by W (W^T W = M_as =
Sigma_as^-1, eq. 17), columns scaled by D = diag(parameter scales). With tolerance scales,
a singular value sigma_i of J is the information along direction v_i in units of the
tolerances: 1/sigma_i is the predicted standard deviation of that combination, in
tolerances. Hence two thresholds, both in these noise- and tolerance-scaled units:

    not identifiable   sigma_i <= H_PRECISION * sigma_1  (numerically zero: H is exact to
                       about 3e-10 relative, measured against finite differences)
    weak               sigma_i < 1  (the data determine the combination less well than the
                       manufacturing tolerance does)

Every index except D-optimality depends on the column scaling, which is reported.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from estimation.mechanism import Mechanism
from estimation.transforms import left, whitener

H_PRECISION = 1e-8  # relative; H matches finite differences to ~3e-10 (tests)
WEAK = 1.0  # singular value in tolerance units below which a direction is weak
SCALINGS = ("tolerance", "unit")


def column_scale(model: Mechanism, idx: np.ndarray, scaling: str = "tolerance") -> np.ndarray:
    """Parameter scales: tolerances (1 sigma), or 1 per unit (mm, rad)."""
    if scaling == "tolerance":
        return model.tolerances[idx]
    if scaling == "unit":
        return np.ones(len(idx))
    raise ValueError(f"unknown scaling {scaling!r}; choose one of {', '.join(SCALINGS)}")


def stacked(H: np.ndarray, Sigma_as: np.ndarray, idx: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """J = [W H_k[:, idx] D]_k stacked over poses, shape (K n_q, len(idx))."""
    W = whitener(Sigma_as, "Sigma_as")
    return left(W, H[:, :, idx]).reshape(-1, len(idx)) * scale


def observability_indices(s: np.ndarray, m: int) -> dict[str, float]:
    """O1-O5 from the singular values s of J (not J^T J) and the number of poses m.

    O1 = (s_1 ... s_L)^(1/L) / sqrt(m), O2 = s_L / s_1, O3 = s_L, O4 = s_L^2 / s_1,
    O5 = 1 / sum_i (1 / s_i).
    """
    s = np.sort(np.asarray(s, float))[::-1]
    L = len(s)
    if L == 0 or s[-1] <= 0:
        return dict(O1=0.0, O2=0.0, O3=0.0, O4=0.0, O5=0.0)
    return dict(
        O1=float(np.exp(np.mean(np.log(s))) / np.sqrt(m)),
        O2=float(s[-1] / s[0]),
        O3=float(s[-1]),
        O4=float(s[-1] ** 2 / s[0]),
        O5=float(1.0 / np.sum(1.0 / s)),
    )


def combination(names: Sequence[str], v: np.ndarray, cutoff: float = 0.01) -> str:
    """A direction in parameter names, largest first: '0.62 l_post - 0.62 h_apex - 0.47 a_base'.

    The sign is fixed so that the leading term is positive; near-ties in size keep the
    declaration order, so the text is reproducible."""
    v = np.asarray(v, float)
    size = np.round(np.abs(v) / max(np.abs(v).max(), 1e-300), 6)
    order = [i for i in sorted(range(len(v)), key=lambda i: (-size[i], i)) if abs(v[i]) >= cutoff]
    if not order:
        return "0"
    v = v if v[order[0]] > 0 else -v
    text = f"{abs(v[order[0]]):.2f} {names[order[0]]}"
    for i in order[1:]:
        text += f" {'-' if v[i] < 0 else '+'} {abs(v[i]):.2f} {names[i]}"
    return text


def select_dependent(N: np.ndarray, tie: float = 1e-6) -> list[int]:
    """Columns of N^T (n, r null basis) to fix so that the null space vanishes.

    Greedy column pivoting on the null basis (QR with column pivoting of N^T): each step
    takes the parameter with the largest remaining share of the null space; near-ties go
    to the parameter declared first.
    """
    A = np.array(N, float).T.copy()  # (r, n)
    chosen: list[int] = []
    for _ in range(A.shape[0]):
        norms = np.linalg.norm(A, axis=0)
        norms[chosen] = -1.0
        best = np.flatnonzero(norms >= norms.max() * (1 - tie))[0]
        chosen.append(int(best))
        u = A[:, best] / np.linalg.norm(A[:, best])
        A -= np.outer(u, u @ A)
    return chosen


@dataclass
class Identifiability:
    """Singular values, rank, null space, base set, indices and verdicts of one design."""

    names: tuple[str, ...]
    scale: np.ndarray
    scaling: str
    singular_values: np.ndarray
    V: np.ndarray  # right singular vectors as columns (in scaled units)
    n_poses: int
    rank_threshold: float
    information: np.ndarray  # J^T J in scaled units (prior included)
    tolerance: np.ndarray  # tolerances of the parameters (for verdicts)
    prior_information: np.ndarray | None = None
    extras: dict = field(default_factory=dict)

    @property
    def rank(self) -> int:
        return int(np.sum(self.singular_values > self.rank_threshold))

    @property
    def full_rank(self) -> bool:
        return self.rank == len(self.names)

    def _directions(self, mask: np.ndarray) -> np.ndarray:
        # back to parameter units, normalised: a combination of the parameters themselves
        V = self.V[:, mask] * self.scale[:, None]
        return V / np.linalg.norm(V, axis=0, keepdims=True)

    @property
    def null_space(self) -> np.ndarray:
        """(n, n - rank) unidentifiable directions, in parameter units (normalised)."""
        return self._directions(self.singular_values <= self.rank_threshold)

    @property
    def weak_directions(self) -> np.ndarray:
        s = self.singular_values
        return self._directions((s > self.rank_threshold) & (s < WEAK))

    def null_combinations(self) -> list[str]:
        return [combination(self.names, v) for v in self.null_space.T]

    def null_dicts(self) -> list[dict[str, float]]:
        return [{n: float(c) for n, c in zip(self.names, v, strict=True)} for v in self.null_space.T]

    def weak_combinations(self) -> list[str]:
        return [combination(self.names, v) for v in self.weak_directions.T]

    @property
    def dependent(self) -> list[str]:
        """Parameters to fix (or cover by a prior) so that the rest is identifiable."""
        N = self.null_space
        return [self.names[i] for i in select_dependent(N)] if N.shape[1] else []

    @property
    def base_parameters(self) -> list[str]:
        dep = set(self.dependent)
        return [n for n in self.names if n not in dep]

    def regrouping(self) -> dict[str, dict[str, float]]:
        """What each base parameter identifies when the dependent ones are held fixed:
        base + sum_f G[base, f] (f - f_fixed), with G = -N_b N_f^-1 (only nonzero terms)."""
        dep = self.dependent
        if not dep:
            return {}
        N = self.null_space
        f = [self.names.index(n) for n in dep]
        b = [i for i in range(len(self.names)) if i not in f]
        G = -N[b] @ np.linalg.inv(N[f])
        out = {}
        for row, i in zip(G, b, strict=True):
            terms = {dep[j]: float(c) for j, c in enumerate(row) if abs(c) > 1e-6}
            if terms:
                out[self.names[i]] = terms
        return out

    @property
    def condition_number(self) -> float:
        s = self.singular_values
        return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")

    @property
    def indices(self) -> dict[str, float]:
        return observability_indices(self.singular_values, self.n_poses)

    def covariance(self) -> np.ndarray:
        """Predicted covariance in parameter units (pseudo-inverse where rank deficient)."""
        s, V = self.singular_values, self.V
        keep = s > self.rank_threshold
        if self.prior_information is not None:
            C = np.linalg.inv(self.information)
        else:
            C = (V[:, keep] / s[keep] ** 2) @ V[:, keep].T
        return C * np.outer(self.scale, self.scale)

    @property
    def std(self) -> np.ndarray:
        std = np.sqrt(np.diag(self.covariance()))
        if self.prior_information is None:
            touched = np.any(np.abs(self.null_space) > 1e-6, axis=1)
            std[touched] = np.inf
        return std

    def correlation(self) -> np.ndarray:
        C = self.covariance()
        d = np.sqrt(np.diag(C))
        d = np.where(d > 0, d, 1.0)
        return C / np.outer(d, d)

    @property
    def verdicts(self) -> dict[str, str]:
        std = self.std
        out = {}
        for name, s, t in zip(self.names, std, self.tolerance, strict=True):
            if not np.isfinite(s):
                out[name] = "not identifiable"
            elif s > t:
                out[name] = "weak"
            else:
                out[name] = "identifiable"
        return out

    def to_dict(self) -> dict:
        return dict(
            parameters=list(self.names),
            scaling=self.scaling,
            scale=self.scale.tolist(),
            singular_values=self.singular_values.tolist(),
            rank_threshold=self.rank_threshold,
            weak_threshold=WEAK,
            rank=self.rank,
            n_poses=self.n_poses,
            null_space=self.null_dicts(),
            null_combinations=self.null_combinations(),
            weak_combinations=self.weak_combinations(),
            base_parameters=self.base_parameters,
            dependent_parameters=self.dependent,
            regrouping=self.regrouping(),
            indices=self.indices,
            condition_number=self.condition_number,
            std=[float(s) if np.isfinite(s) else None for s in self.std],
            correlation=np.nan_to_num(self.correlation()).tolist(),
            verdicts=self.verdicts,
            **self.extras,
        )


def analyse(
    model: Mechanism,
    H: np.ndarray,
    Sigma_as: np.ndarray,
    names: Sequence[str] | None = None,
    scaling: str = "tolerance",
    prior_information: np.ndarray | None = None,
) -> Identifiability:
    """Identifiability of the parameters ``names`` from redundancy matrices H (K, n_q, n_g).

    ``prior_information`` (n, n, parameter units) is added to the information matrix (a
    prior covers null directions); the SVD is of the data alone, as the indices require.
    """
    idx = model.index(model.default_names if names is None else list(names))
    scale = column_scale(model, idx, scaling)
    J = stacked(H, Sigma_as, idx, scale)
    _, s, Vt = np.linalg.svd(J, full_matrices=False)
    info = J.T @ J
    if prior_information is not None:
        info = info + prior_information * np.outer(scale, scale)
    return Identifiability(
        names=tuple(model.parameter_names[i] for i in idx),
        scale=scale,
        scaling=scaling,
        singular_values=s,
        V=Vt.T,
        n_poses=H.shape[0],
        rank_threshold=H_PRECISION * (s[0] if len(s) else 0.0),
        information=info,
        tolerance=model.tolerances[idx],
        prior_information=prior_information,
    )
