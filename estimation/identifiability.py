"""Identifiability and observability of g from a pose set, on the redundancy matrices H_k.

The stacked identification matrix is J = [W H_k D]_k: rows whitened by W (W^T W = M_as =
Sigma_as^-1, eq. 17), columns scaled by D = diag(parameter scales). J^T J is the Fisher
information sum_k H_k^T M_as H_k of eq. 19 in scaled units. With tolerance scales, a
singular value sigma_i of J is the information along direction v_i in units of the
tolerances: 1/sigma_i is the predicted standard deviation of that combination, in
tolerances. Hence two thresholds:

    not identifiable   sigma_i <= H_PRECISION * sigma_1. Whether a direction carries any
                       information at all is a property of H alone; the whitening and the
                       scaling multiply every sigma_i alike (up to the conditioning of D),
                       so the test is relative to sigma_1 and set by how exactly H is
                       computed (about 3e-10 relative, measured against finite differences).
    weak               sigma_i < WEAK = 1: the data determine the combination less well
                       than the manufacturing tolerance does. This threshold is tied to the
                       noise (through W) and to the tolerances (through D).

Every index except D-optimality depends on the column scaling, which is reported.

Beyond one pose set (``analyse``): structural (generic) against practical identifiability
(``structural``, ``practical``, ``pose_set_losses``), the sensor-set study (``sensor_subset``,
``sensor_study``), and the Monte Carlo check of the linearised covariance
(``monte_carlo``, ``nonlinearity_check``). Arrays over poses have the pose axis first.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import numpy as np
from redcal.estimation.errors import InputError, UnknownNameError
from redcal.estimation.linalg import left, whitener
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.redundancy import redundancy
from redcal.estimation.simulate import check_reachable, random_settings
from redcal.estimation.transforms import Forward, kinematics, reading_covariance

H_PRECISION = 1e-8  # relative; H matches finite differences to ~3e-10 (tests)
WEAK = 1.0  # singular value in tolerance units below which a direction is weak
SCALINGS = ("tolerance", "unit")


def column_scale(model: Mechanism, idx: np.ndarray, scaling: str = "tolerance") -> np.ndarray:
    """Parameter scales: tolerances (1 sigma), or 1 per unit (mm, rad)."""
    if scaling == "tolerance":
        return model.tolerances[idx]
    if scaling == "unit":
        return np.ones(len(idx))
    raise InputError(f"unknown scaling {scaling!r}; choose one of {', '.join(SCALINGS)}")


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
    gauges: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (n, k), param units

    @property
    def rank(self) -> int:
        """Numerical rank: singular values above H_PRECISION * sigma_1."""
        return int(np.sum(self.singular_values > self.rank_threshold))

    @property
    def informative_rank(self) -> int:
        """Directions the data determine better than the tolerances (sigma_i >= WEAK);
        meaningful with tolerance scaling."""
        return int(np.sum(self.singular_values >= WEAK))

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
        return [
            {n: float(c) for n, c in zip(self.names, v, strict=True)} for v in self.null_space.T
        ]

    def weak_combinations(self) -> list[str]:
        return [combination(self.names, v) for v in self.weak_directions.T]

    def gauge_parts(self, tol: float = 1e-4) -> list[tuple[str, np.ndarray]]:
        """The declared gauges (``Mechanism.gauges``) found in the null space: each gauge's
        name and an orthonormal basis (tolerance-scaled units) of the null directions that
        lie in it, by principal angles (sin < ``tol``) between the two subspaces."""
        N = self.V[:, self.singular_values <= self.rank_threshold]
        out = []
        for name, G in self.gauges.items():
            Gs = np.asarray(G, float) / self.scale[:, None]
            if N.shape[1] == 0 or not np.any(Gs):
                continue
            U, sv, _ = np.linalg.svd(Gs, full_matrices=False)
            Q = U[:, sv > 1e-12 * sv.max()]
            u, cos, _ = np.linalg.svd(Q.T @ N, full_matrices=False)
            inside = np.sqrt(np.clip(1.0 - cos**2, 0.0, None)) < tol
            if inside.any():
                out.append((name, Q @ u[:, inside]))
        return out

    def reduced_null(self, cutoff: float = 0.01) -> list[dict]:
        """The null space in reduced form, for people: declared gauges first, by name; then,
        for the rest, each dependent parameter (chosen by pivoting) with the combination of
        the others that no reading can tell apart from it.

        With Z = N N_D^-1 (N a basis of the rest, D the dependent rows, so Z_D = I), moving
        dependent d by 1 and every other parameter o by Z_od changes no reading: a change of
        d looks exactly like the change -Z_od of the others. Terms are ordered and cut in
        scaled (tolerance) units, where the sizes compare across units: those below
        ``cutoff`` of d's own move are dropped and counted. Coefficients are printed in
        parameter units."""
        N = self.V[:, self.singular_values <= self.rank_threshold]  # scaled, orthonormal
        out: list[dict] = []
        for name, Q in self.gauge_parts():
            whole = Q.shape[1] == N.shape[1]  # the gauge is all of it: the same fix as dependent
            fix = (
                self.dependent
                if whole
                else [self.names[i] for i in select_dependent(Q * self.scale[:, None])]
            )
            out.append(dict(kind="gauge", name=name, directions=Q.shape[1], fix=fix))
            N = N - Q @ (Q.T @ N)
            U, sv, _ = np.linalg.svd(N, full_matrices=False)
            N = U[:, sv > 1e-6]
        if N.shape[1] == 0:
            return out
        Np = N * self.scale[:, None]  # parameter units
        dep = select_dependent(Np)
        Z = Np @ np.linalg.inv(Np[dep])
        Zs = Z * self.scale[dep][None, :] / self.scale[:, None]  # in tolerance (scale) units
        for j, d in enumerate(dep):
            order = [
                i
                for i in np.argsort(-np.abs(Zs[:, j]), kind="stable")
                if i not in dep and abs(Zs[i, j]) > H_PRECISION  # below: round-off of H
            ]
            terms = {self.names[i]: float(-Z[i, j]) for i in order}
            shown = [self.names[i] for i in order if abs(Zs[i, j]) >= cutoff] or [
                self.names[i] for i in order[:1]
            ]
            out.append(
                dict(
                    kind="dependent",
                    name=self.names[d],
                    equivalent=terms,
                    shown={n: terms[n] for n in shown},
                    smaller=len(terms) - len(shown),
                )
            )
        return out

    def null_statements(self, cutoff: float = 0.01) -> list[str]:
        """``reduced_null`` as sentences: 'platform frame (6 directions): ...', 'ax3 is not
        identifiable apart from -0.41 ay1 + 0.37 ax6 (+ 14 smaller terms)'."""
        lines = []
        for part in self.reduced_null(cutoff):
            if part["kind"] == "gauge":
                lines.append(
                    f"{part['name']} ({part['directions']} direction"
                    f"{'s' if part['directions'] > 1 else ''}): a choice of frame that no "
                    f"reading can see; fix e.g. {' '.join(part['fix'])} or give a prior"
                )
                continue
            shown = part["shown"]
            if not shown:
                lines.append(f"{part['name']} is not identifiable at all (no reading sees it)")
                continue
            text = ""
            for k, (name, c) in enumerate(shown.items()):
                sign = "-" if c < 0 else ("+" if k else "")
                text += f"{' ' if k else ''}{sign}{' ' if k else ''}{abs(c):.2f} {name}"
            more = f" (+ {part['smaller']} smaller terms)" if part["smaller"] else ""
            lines.append(f"{part['name']} is not identifiable apart from {text}{more}")
        return lines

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

    def qr_order(self) -> list[tuple[str, float]]:
        """Plain QR with column pivoting of J: parameters in pivot order with |R_ii|.

        Computed from S V^T, which has the same Gram matrix as J (J = U S V^T), hence the
        same pivots and R. The last pivots are the least identifiable parameters once the
        earlier ones are known; this ordering can differ from ``dependent``, which pivots
        on the null basis (and so names the parameter carrying most of the null space).
        """
        import scipy.linalg  # here, not at import: it costs a command ~0.2 s of start-up

        SV = self.singular_values[:, None] * self.V.T
        _, R, piv = scipy.linalg.qr(SV, mode="economic", pivoting=True)
        return [(self.names[j], float(abs(r))) for j, r in zip(piv, np.diag(R), strict=True)]

    @property
    def condition_number(self) -> float:
        s = self.singular_values
        return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")

    @property
    def indices(self) -> dict[str, float]:
        return observability_indices(self.singular_values, self.n_poses)

    @property
    def log_det(self) -> float:
        """log det of the information in scaled units (prior included): the D criterion."""
        sign, value = np.linalg.slogdet(self.information)
        return float(value) if sign > 0 else float("-inf")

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

    def summary(self) -> str:
        """A plain-text report: singular values, null space, base set, indices, verdicts."""
        kind = self.extras.get("kind", "pose set")
        head = (
            f"identifiability of {len(self.names)} parameters from {self.n_poses} poses "
            f"({kind}, {self.scaling} scaling)"
        )
        lines = [head, "=" * len(head)]
        s = self.singular_values
        lines.append(f"singular values: {' '.join(f'{v:.4g}' for v in s)}")
        lines.append(
            f"rank {self.rank} of {len(self.names)} (threshold {self.rank_threshold:.3g}); "
            f"{self.informative_rank} directions above the tolerances (sigma >= {WEAK:g}); "
            f"condition number {self.condition_number:.4g}"
        )
        if self.rank < len(self.names) <= 12 and not self.gauge_parts():
            for c in self.null_combinations():
                lines.append(f"  not identifiable: {c}")
        for c in self.null_statements():
            lines.append(f"  {c}")
        for c in self.weak_combinations():
            lines.append(f"  weak:             {c}")
        if self.dependent:
            lines.append(f"base parameters: {', '.join(self.base_parameters)}")
            lines.append(f"fix (or give a prior on): {', '.join(self.dependent)}")
            for b, terms in self.regrouping().items():
                t = " ".join(f"{'+' if c >= 0 else '-'} {abs(c):.4g} {f}" for f, c in terms.items())
                lines.append(f"  {b} identifies {b} {t}")
        lines.append("indices: " + ", ".join(f"{k} {v:.4g}" for k, v in self.indices.items()))
        lines.append(f"{'parameter':<14} {'tolerance':>10} {'std':>12}  verdict")
        std, verdicts = self.std, self.verdicts
        for n, t, sd in zip(self.names, self.tolerance, std, strict=True):
            sd_text = f"{sd:12.4e}" if np.isfinite(sd) else f"{'inf':>12}"
            lines.append(f"{n:<14} {t:10.4g} {sd_text}  {verdicts[n]}")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return dict(
            parameters=list(self.names),
            scaling=self.scaling,
            scale=self.scale.tolist(),
            singular_values=self.singular_values.tolist(),
            rank_threshold=self.rank_threshold,
            weak_threshold=WEAK,
            rank=self.rank,
            informative_rank=self.informative_rank,
            n_poses=self.n_poses,
            null_space=self.null_dicts(),
            null_combinations=self.null_combinations(),
            null_reduced=self.reduced_null(),
            null_statements=self.null_statements(),
            weak_combinations=self.weak_combinations(),
            base_parameters=self.base_parameters,
            dependent_parameters=self.dependent,
            regrouping=self.regrouping(),
            qr_order=[dict(name=n, r=r) for n, r in self.qr_order()],
            indices=self.indices,
            condition_number=_finite(self.condition_number),
            log_det=_finite(self.log_det),
            std=[float(s) if np.isfinite(s) else None for s in self.std],
            correlation=np.nan_to_num(self.correlation()).tolist(),
            verdicts=self.verdicts,
            **self.extras,
        )


def _finite(v: float) -> float | None:
    """JSON has no infinities: None stands for an infinite or undefined value."""
    return float(v) if np.isfinite(v) else None


def analyse_matrix(
    J: np.ndarray,
    names: Sequence[str],
    scale: np.ndarray,
    tolerance: np.ndarray,
    n_poses: int,
    scaling: str = "tolerance",
    prior_information: np.ndarray | None = None,
) -> Identifiability:
    """Identifiability from a stacked, whitened and column-scaled J (rows, n).

    ``prior_information`` (n, n) is in parameter units; it is added to J^T J (scaled) but
    not to the SVD, which is of the data alone, as the indices require.
    """
    J = np.asarray(J, float)
    scale = np.asarray(scale, float)
    if J.ndim != 2 or J.shape[1] != len(names) or len(scale) != len(names):
        raise InputError(f"J has shape {J.shape}, expected (rows, {len(names)})")
    n = len(names)
    _, s, Vt = np.linalg.svd(J, full_matrices=J.shape[0] < n)
    s = np.concatenate([s, np.zeros(n - len(s))])  # fewer rows than parameters: zeros
    info = J.T @ J
    if prior_information is not None:
        info = info + np.asarray(prior_information, float) * np.outer(scale, scale)
    return Identifiability(
        names=tuple(names),
        scale=scale,
        scaling=scaling,
        singular_values=s,
        V=Vt.T,
        n_poses=int(n_poses),
        rank_threshold=H_PRECISION * (s[0] if len(s) and s[0] > 0 else 1.0),
        information=info,
        tolerance=np.asarray(tolerance, float),
        prior_information=prior_information,
    )


CERTAIN = 1e2 * H_PRECISION  # sigma_n / sigma_1 above which full rank is certain from J^T J


def surely_full_rank(
    information: np.ndarray, scale: np.ndarray, rows: int, spread: float = 1.0
) -> bool:
    """Whether the rank test of ``analyse_matrix`` (every sigma_i of the stacked, whitened,
    column-scaled J above H_PRECISION sigma_1) certainly finds full rank, decided from the
    computed information J^T J of eq. 19 (n, n, unscaled; ``rows`` rows of J) without the
    SVD of J. False means "not certain": the caller then runs ``analyse``.

    The Gram matrix cannot resolve sigma_n / sigma_1 near H_PRECISION (its square, 1e-16,
    is at the rounding of J^T J), so this only certifies ratios 100 times above it, and
    only after subtracting a rigorous bound on the rounding: |fl(J^T J) - J^T J| <=
    gamma_rows |J|^T |J| componentwise, whose 2-norm is at most trace(J^T J); the column
    scaling and the symmetric eigensolver add O(n eps) of the trace. Certified, sigma_n /
    sigma_1 >= 1e-6 and the SVD, accurate to ~eps sigma_1, finds full rank as well.
    ``spread`` (>= 1): max / min of known per-pose weights in ``information`` (J's rows
    scaled by sqrt(w_k)), which move the singular value ratio by at most its square root."""
    info = np.asarray(information, float) * np.outer(scale, scale)
    if not np.all(np.isfinite(info)):
        return False
    if not len(info):
        return True  # no parameter: full rank, as the SVD's rank 0 of 0
    lam = np.linalg.eigvalsh(info)
    eps = np.finfo(float).eps
    bound = 1.01 * (rows + 10 * len(info) + 4) * eps * max(float(np.trace(info)), 0.0)
    low, high = lam[0] - bound, lam[-1] + bound
    return bool(high > 0.0 and low >= CERTAIN**2 * spread * high)


def prior_covers(null_space: np.ndarray, information: np.ndarray | None) -> bool:
    """Whether a prior's information (n, n) determines every direction of ``null_space``
    (n, k), both in parameter units: then the data's rank deficiency is no obstacle."""
    if information is None:
        return False
    N = null_space
    return bool(np.linalg.matrix_rank(N.T @ information @ N) == N.shape[1])


def analyse(
    model: Mechanism,
    H: np.ndarray,
    Sigma_as: np.ndarray,
    names: Sequence[str] | None = None,
    scaling: str = "tolerance",
    prior_information: np.ndarray | None = None,
    g: np.ndarray | None = None,
) -> Identifiability:
    """Identifiability of the parameters ``names`` from redundancy matrices H (K, n_q, n_g).

    ``prior_information`` (n, n, parameter units) is added to the information matrix (a
    prior covers null directions); the SVD is of the data alone, as the indices require.
    ``g``: the geometry H was computed at (default nominal), where the model's declared
    gauge directions are evaluated, so that null directions lying in one are named.
    """
    idx = model.index(model.default_names if names is None else list(names))
    scale = column_scale(model, idx, scaling)
    J = stacked(H, Sigma_as, idx, scale)
    out = analyse_matrix(
        J,
        [model.parameter_names[i] for i in idx],
        scale,
        model.tolerances[idx],
        H.shape[0],
        scaling,
        prior_information,
    )
    g = model.nominal if g is None else np.asarray(g, float)
    out.gauges = {name: np.asarray(f(g), float)[idx] for name, f in (model.gauges or {}).items()}
    return out


# pose sets: practical and structural identifiability ------------------------------------
def noise_covariance(model: Mechanism, Sigma_as: np.ndarray | None) -> np.ndarray:
    if Sigma_as is not None:
        return np.asarray(Sigma_as, float)
    sc = model.scenario or {}
    if "sigma_a" not in sc or "sigma_s" not in sc:
        raise InputError(f"model {model.name} has no reference noise; give Sigma_as")
    return reading_covariance(model, sc["sigma_a"], sc["sigma_s"])


def redundancy_at_settings(
    model: Mechanism,
    q_a: np.ndarray,
    g: np.ndarray,
    Sigma_as: np.ndarray,
    form: str = "ml",
    fk: Forward | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """H (K, n_q, n_g) at the noise-free readings of actuator settings q_a (K, n_a), and a
    mask of the poses whose kinematics and transforms converged. ``fk``: the forward
    kinematics at q_a when already computed."""
    q_a = np.asarray(q_a, float).reshape(-1, model.n_a)
    H = np.zeros((len(q_a), model.n_q, len(model.parameter_names)))
    if len(q_a) == 0:
        return H, np.zeros(0, bool)
    fk = kinematics(model, q_a, g) if fk is None else fk
    f_s = model.evaluate(fk.p, q_a, fk.q_c, g)["f_s"]
    q = np.hstack([q_a, f_s])
    ok = fk.converged & np.all(np.isfinite(q), axis=1)
    if ok.any():
        red = redundancy(model, q[ok], g, Sigma_as, form)
        H[ok] = red.H
        ok[np.flatnonzero(ok)[~red.converged]] = False
    return H, ok


def practical(
    model: Mechanism,
    q_a: np.ndarray,
    g: np.ndarray | None = None,
    Sigma_as: np.ndarray | None = None,
    names: Sequence[str] | None = None,
    scaling: str = "tolerance",
    prior_information: np.ndarray | None = None,
    form: str = "ml",
) -> Identifiability:
    """Practical identifiability: what the given pose set (actuator settings) achieves at
    geometry g (default nominal), from its noise-free readings."""
    g = model.nominal if g is None else np.asarray(g, float)
    Sigma_as = noise_covariance(model, Sigma_as)
    check_reachable(model, q_a)  # settings outside the travel: clear error naming the row
    H, ok = redundancy_at_settings(model, q_a, g, Sigma_as, form)
    if not ok.all():
        rows = ", ".join(str(r + 1) for r in np.flatnonzero(~ok)[:10])
        raise InputError(
            f"the transforms of model {model.name} do not converge at pose rows {rows}"
        )
    out = analyse(model, H, Sigma_as, names, scaling, prior_information, g)
    out.extras["kind"] = "practical"
    return out


def structural(
    model: Mechanism,
    names: Sequence[str] | None = None,
    K: int = 200,
    seed: int = 0,
    g: np.ndarray | None = None,
    Sigma_as: np.ndarray | None = None,
    scaling: str = "tolerance",
    form: str = "ml",
) -> Identifiability:
    """Structural (generic) identifiability: the rank from K random reachable poses drawn
    uniformly over the actuator ranges (redcal.estimation.simulate.random_settings). The rank of a
    generic pose set is the largest any pose set can reach; more poses add information,
    not rank."""
    g = model.nominal if g is None else np.asarray(g, float)
    Sigma_as = noise_covariance(model, Sigma_as)
    H, ok = redundancy_at_settings(model, random_settings(model, K, seed), g, Sigma_as, form)
    if not ok.any():
        raise InputError(f"no random pose of model {model.name} was reachable")
    out = analyse(model, H[ok], Sigma_as, names, scaling, g=g)
    out.extras.update(kind="structural", random_poses=int(ok.sum()), seed=seed)
    return out


def pose_set_losses(structural_: Identifiability, practical_: Identifiability) -> dict:
    """Structural against practical: what the pose set loses against a generic one.

    ``lost_parameters``: identifiable structurally, not by the pose set. ``lost_directions``:
    the pose set's null directions outside the structural null space, in names.
    """
    if structural_.names != practical_.names:
        raise InputError("pose_set_losses needs the same parameters in both analyses")
    Ns, Np = structural_.null_space, practical_.null_space
    Q = np.linalg.qr(Ns)[0]  # the null spaces are in parameter units, not orthonormal
    lost = Np - Q @ (Q.T @ Np) if Ns.shape[1] else Np
    lost_dirs = []
    if lost.shape[1]:
        U, s, _ = np.linalg.svd(lost, full_matrices=False)
        lost_dirs = [combination(practical_.names, u) for u in U[:, s > 1e-6].T]
    sv, pv = structural_.verdicts, practical_.verdicts
    return dict(
        structural_rank=structural_.rank,
        practical_rank=practical_.rank,
        n_parameters=len(structural_.names),
        structural_null=structural_.null_combinations(),
        practical_null=practical_.null_combinations(),
        lost_directions=lost_dirs,
        lost_parameters=[
            n
            for n in structural_.names
            if sv[n] != "not identifiable" and pv[n] == "not identifiable"
        ],
    )


# sensor sets ----------------------------------------------------------------------------
@dataclass
class SensorSubset(Mechanism):
    """A mechanism that reads only some of its parent's sensors (``rows`` of f_s).

    It shares the parent's compiled model and slices f_s, A_s and L_s to the kept rows, so
    it costs no recompilation; its readings are (q_a, kept sensors).
    """

    parent: Mechanism | None = None
    rows: tuple[int, ...] = ()

    def evaluate(self, p, q_a, q_c, g) -> dict[str, np.ndarray]:
        b = self.parent.evaluate(p, q_a, q_c, g)
        rows = list(self.rows)
        return dict(b, f_s=b["f_s"][:, rows], A_s=b["A_s"][:, rows])

    def evaluate_param(self, p, q_a, q_c, g) -> dict[str, np.ndarray]:
        b = self.parent.evaluate_param(p, q_a, q_c, g)
        return dict(b, L_s=b["L_s"][:, list(self.rows)])

    def evaluate_tool(self, p, g):
        return self.parent.evaluate_tool(p, g)


def sensor_subset(model: Mechanism, keep: Sequence[str]) -> SensorSubset:
    """The mechanism ``model`` with only the sensors ``keep`` (names, in any order).

    Why a sub-mechanism and not rows of H: H = A^- L^+ + L^- (eq. 20) depends on which
    sensors the forward transform (eq. 11-13) fits the pose to, through L^+. Deleting the
    rows of an omitted sensor from the full H would keep that sensor's information inside
    L^+, and inflating its variance instead is numerically poor. The sub-mechanism has the
    metrology f_s restricted to the kept rows, so its forward transform, inverse transform
    and H use the kept readings only, with Sigma_as restricted to them.
    """
    unknown = [s for s in keep if s not in model.sensor_names]
    if unknown:
        raise UnknownNameError(
            f"unknown sensor(s) {', '.join(unknown)} for model {model.name}; "
            f"known: {', '.join(model.sensor_names)}"
        )
    if not keep:
        raise InputError("a sensor subset needs at least one sensor")
    rows = tuple(i for i, s in enumerate(model.sensor_names) if s in set(keep))
    base = model.parent if isinstance(model, SensorSubset) else model
    rows = tuple(model.rows[i] for i in rows) if isinstance(model, SensorSubset) else rows
    kw = {f.name: getattr(base, f.name) for f in fields(Mechanism) if not f.name.startswith("_")}
    sensors = tuple(base.sensor_names[i] for i in rows)
    kept = {*base.actuator_names, *sensors}
    groups = {k: tuple(r for r in v if r in kept) for k, v in base.reading_groups.items()}
    kw.update(
        name=f"{base.name}[{','.join(sensors)}]",
        f_s=base.f_s.extract(list(rows), [0]),
        sensor_names=sensors,
        groups={k: v for k, v in groups.items() if v} if base.groups is not None else None,
        reading_units=None
        if base.reading_units is None
        else tuple(base.reading_units[: base.n_a])
        + tuple(base.reading_units[base.n_a + r] for r in rows),
    )
    return SensorSubset(**kw, parent=base, rows=rows)


def subset_covariance(model: Mechanism, Sigma_as: np.ndarray, sub: SensorSubset) -> np.ndarray:
    """Sigma_as of the kept readings (actuators and kept sensors)."""
    keep = list(range(model.n_a)) + [model.n_a + r for r in sub.rows]
    return np.asarray(Sigma_as, float)[np.ix_(keep, keep)]


def observed_parameters(sub: Mechanism, names: Sequence[str]) -> tuple[list[str], list[str]]:
    """Split ``names`` into parameters that appear in the (sub-)mechanism's equations and
    those that do not (e.g. the zero offset of an omitted sensor)."""
    present = sub.f_c.free_symbols | sub.f_s.free_symbols
    sym = dict(zip(sub.parameter_names, sub.g, strict=True))
    return [n for n in names if sym[n] in present], [n for n in names if sym[n] not in present]


def sensor_study(
    model: Mechanism,
    q_a: np.ndarray | None = None,
    g: np.ndarray | None = None,
    Sigma_as: np.ndarray | None = None,
    names: Sequence[str] | None = None,
    K: int = 200,
    seed: int = 0,
    scaling: str = "tolerance",
) -> list[dict]:
    """Which parameters each non-empty subset of sensors identifies.

    ``q_a``: the pose set (practical); None draws K random reachable settings
    (structural). ``names``: the parameters to analyse (default: the default set); add the
    sensor offsets (e.g. off_sx) to study them too: an offset of an omitted sensor leaves
    the equations and is listed under ``absent``. With no sensor there is no redundancy
    (n_a readings for n_a DoF) and nothing is identifiable, so the empty set is left out.
    """
    g = model.nominal if g is None else np.asarray(g, float)
    Sigma_as = noise_covariance(model, Sigma_as)
    names = list(model.default_names if names is None else names)
    model.index(names)
    settings = random_settings(model, K, seed) if q_a is None else np.asarray(q_a, float)
    out = []
    for size in range(1, model.n_s + 1):
        for keep in itertools.combinations(model.sensor_names, size):
            sub = sensor_subset(model, keep)
            S = subset_covariance(model, Sigma_as, sub)
            present, absent = observed_parameters(sub, names)
            H, ok = redundancy_at_settings(sub, settings, g, S)
            ident = analyse(sub, H[ok], S, present, scaling)
            out.append(
                dict(
                    sensors=list(keep),
                    redundancy=sub.redundancy,
                    poses=int(ok.sum()),
                    rank=ident.rank,
                    n_parameters=len(present),
                    absent=absent,
                    null_combinations=ident.null_combinations(),
                    weak_combinations=ident.weak_combinations(),
                    dependent_parameters=ident.dependent,
                    verdicts=ident.verdicts,
                    singular_values=ident.singular_values.tolist(),
                    log_det=_finite(ident.log_det),
                )
            )
    return out
