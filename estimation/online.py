"""Online calibration with iSAM2: poses one at a time (or in small batches), the estimate
and its marginal covariance after every update, at a cost that does not grow with K (with
drift every update goes through iSAM2 and reads every segment's estimate and summary, in one
array each: measured 0.56 ms at 6-8 segments, 0.66 ms at 24-26 and at 100-102, where an
update without drift took 0.14 ms; the scaling study's online rows).

Design (see architecture.md, "iSAM2 with a single shared variable"): with one shared
variable g, plain iSAM2 re-linearises every pose factor on every update (O(K)). Instead,
each time segment j has one variable g_j and one summary factor: the Gauss-Newton
information of all its poses, a HessianFactor (Lambda, eta at a linearisation point
g_lin) wrapped in a LinearContainerFactor and swapped through ``removeFactorIndices``.
A new pose is linearised once, at the current estimate, and added to its segment's
summary (O(1)). When the estimate has moved more than ``relinearize`` predicted standard
deviations from g_lin, the summary is rebuilt from the stored readings (one vectorised
pass; rare, since the std shrinks as the poses accumulate). ``finalize()`` re-linearises
until convergence, which reproduces the batch estimate. Without drift (one segment, one
variable) an update solves the same linear factors densely instead of in iSAM2
(``_dense``: the estimate and its covariance from one Cholesky of the free parameters'
information); iSAM2's summary factor is brought up to date at the next swap or rebuild. On
the compiled kernel a pose's normal equations (``kernel.Gram``) and the dense solve
(``kernel.Dense``) are one C call each.

Slow drift of g (thermal): with ``drift`` set, a new segment starts every
``segment_poses`` poses (or ``segment_seconds`` of the ``t`` column), linked to the
previous one by a random walk g_{j+1} - g_j ~ N(0, diag(drift^2)).
Until the first poses (plus prior) determine every free direction at least as well as
the tolerances do (identifiability's WEAK threshold), updates only collect
poses: the estimate stays at g0 and its std is reported as unknown (None).

State that survives a restart (``save`` / ``load``, see real-machines.md, "Live streams
and state"): one ``.npz`` file (numpy arrays and a JSON header; never pickle) with the
estimate of every segment, each segment's summary (Lambda, eta, f at g_lin), the stored
readings (needed to re-linearise) with their pose ids and times, the options, the model's
name, spec and fingerprint, the redcal version and a format version. It is written
atomically (``io.atomic_write``: temporary file in the same folder, fsync, rename, fsync of
the folder). ``load`` rebuilds iSAM2 from the summaries; pose ids already folded in are
recognised (``has``) and refused by ``update``.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import gtsam
import numpy as np
from redcal.estimation import factors, linalg
from redcal.estimation import kernel as compiled_kernel
from redcal.estimation.errors import CalibrationError, DuplicatePoseError, InputError, StateError
from redcal.estimation.identifiability import WEAK
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.problem import Problem, pose_weights
from redcal.estimation.redundancy import redundancy
from redcal.estimation.results import CalibrationResult

STATE_FORMAT = "redcal-online-state"
STATE_VERSION = 1  # bump when the layout changes; newer states are refused


@dataclass
class _Segment:
    """The poses of one time segment (its summary: row ``index`` of ``_Summaries``)."""

    index: int
    rows: list[int] = field(default_factory=list)
    factor_index: int | None = None

    @property
    def key(self) -> int:
        return gtsam.symbol("g", self.index)


class _Summaries:
    """Every segment's summary factor, stacked: row j holds segment j's Lambda, eta and f at
    its linearisation point g_lin (free parameters), ``has[j]`` whether it holds poses yet.
    What is read of every segment at once (the distances from their linearisation points,
    the chi-square, a saved state) is then one product over the rows, not small products
    segment by segment, which made an update with drift cost more with each segment."""

    FIELDS = ("has", "g_lin", "Lam", "eta", "f")  # as a saved state names them

    def __init__(self, n: int):
        self.size, self.version = 0, 0  # version: counts changes (caches' key)
        self.g_lin, self.Lam, self.eta = np.zeros((4, n)), np.zeros((4, n, n)), np.zeros((4, n))
        self.f, self.has = np.zeros(4), np.zeros(4, bool)

    def add_segment(self) -> None:
        if self.size == len(self.f):  # capacity doubled: amortised O(1) a segment
            for name in self.FIELDS:
                a = getattr(self, name)
                setattr(self, name, np.concatenate((a, np.zeros_like(a))))
        self.size += 1

    def held(self) -> np.ndarray:
        """Indices of the segments holding poses."""
        return np.flatnonzero(self.has[: self.size])

    def terms(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(j, u'Lambda u, u'eta) of the segments j holding poses, u = X[j] - g_lin[j]: the
        summary's quadratic model f - 2 u'eta + u'Lambda u at estimates X (S, n)."""
        j = self.held()
        U = X[j] - self.g_lin[j]
        LU = np.matmul(self.Lam[j], U[:, :, None])[:, :, 0]
        return j, np.einsum("si,si->s", U, LU), np.einsum("si,si->s", U, self.eta[j])


class OnlineCalibrator:
    """Incremental (iSAM2) calibration of a ``problem`` (redcal.estimation.problem.Problem;
    or a model and ``Problem.build``'s keywords, as for ``Calibrator``).

    Settings: ``relinearize`` (threshold in predicted std), ``drift`` (random-walk std per
    segment, mm; scalar or per free parameter), ``segment_poses`` / ``segment_seconds``
    (segment length when drifting). ``kernel``: the per-pose kernel of every evaluation
    (``auto``, ``compiled``, ``numpy``; None: REDCAL_KERNEL), as for ``Calibrator``; a
    computing choice, so not among the options a resumed state must match.
    """

    def __init__(
        self,
        problem: Problem | Mechanism,
        relinearize: float = 1.0,
        drift: float | Sequence[float] | None = None,
        segment_poses: int | None = None,
        segment_seconds: float | None = None,
        kernel: str | None = None,
        **problem_options,
    ):
        if problem_options.get("robust"):
            raise InputError("robust losses are available in batch calibration only")
        problem = Problem.of(problem, "OnlineCalibrator", **problem_options)
        if problem.auto:
            raise InputError(
                'fix="auto": only batch calibration fixes parameters automatically; '
                "name the parameters to fix"
            )
        if kernel is not None:
            compiled_kernel.use_compiled(problem.model, kernel)  # a bad choice: InputError now
        self.kernel = kernel
        self.problem = problem
        self.model = model = problem.model
        self.free = problem.free
        self._free = np.asarray(problem.free, np.intp)  # for indexing (a list index is slower)
        # the compiled kernel's normal equations and dense solve, made once asked for
        self._gram: compiled_kernel.Gram | None = None
        self._solve: compiled_kernel.Dense | None = None
        self._use: tuple[str | None, bool] | None = None  # (REDCAL_KERNEL, use_compiled)
        self._g0 = problem.geometry
        n = len(self.free)
        if relinearize <= 0:
            raise InputError(f"relinearize must be positive, got {relinearize}")
        self.relinearize = relinearize
        self.drift = None
        if drift is not None:
            d = np.broadcast_to(np.asarray(drift, float), (n,)).copy()
            if not np.all(np.isfinite(d)) or np.any(d <= 0):
                raise InputError("drift std must be positive")
            if (segment_poses is None) == (segment_seconds is None):
                raise InputError("with drift, give exactly one of segment_poses or segment_seconds")
            self.drift = d
        self.segment_poses, self.segment_seconds = segment_poses, segment_seconds
        self.W = factors.whitener(problem.Sigma_as, "Sigma_as")
        self._q = np.empty((64, model.n_q))  # grows by doubling: appending is O(1) per pose
        self._w = np.empty(64)  # per-pose weights (pose k's covariance Sigma_as / w_k)
        self._weighted = False  # whether any pose has a weight other than 1
        self._n_q = model.n_q
        self._n = 0
        self.ids: list[str] = []
        self._seen: set[str] = set()
        self.t: list[float] = []
        self.segments: list[_Segment] = []
        self.isam: gtsam.ISAM2 | None = None
        self._sum = _Summaries(len(self.free))
        # the estimate after the last update, a row per segment; None before iSAM2 starts
        self._X: np.ndarray | None = None
        # where the estimate was solved densely (_dense), iSAM2's summary factor left as it
        # was: the covariance's factor F = T R^-1 (covariance F F'); None where iSAM2 holds it
        self._F: np.ndarray | None = None
        self._std: np.ndarray | None = None  # the diagonal of F F', square-rooted
        self._quad: tuple | None = None  # (version, estimate, _terms) last computed
        self._prior_y: tuple[np.ndarray, np.ndarray] | None = None  # the prior, in y
        self.history: list[dict] = []
        self.relinearizations = 0
        self._x0 = self._g0[self.free]
        n = len(self.free)
        # iSAM2's variable is y with x = c + T y (see _precondition)
        self._c, self._T, self._Ti, self._K_pre = self._x0.copy(), np.eye(n), np.eye(n), 0

    # ----------------------------------------------------------------------------
    @property
    def names(self) -> list[str]:
        return list(self.problem.names)

    @property
    def q(self) -> np.ndarray:
        """The stored readings, (K, n_q)."""
        return self._q[: self._n]

    @property
    def weights(self) -> np.ndarray:
        """The stored poses' weights, (K,) (1 where none was given)."""
        return self._w[: self._n]

    def _append(self, q: np.ndarray, w: np.ndarray | None) -> None:
        """Store readings q (k, n_q) with their weights (None: 1)."""
        if self._n + len(q) > len(self._q):
            size = max(2 * len(self._q), self._n + len(q))
            grown, grown_w = np.empty((size, self._q.shape[1])), np.empty(size)
            grown[: self._n], grown_w[: self._n] = self._q[: self._n], self._w[: self._n]
            self._q, self._w = grown, grown_w
        self._q[self._n : self._n + len(q)] = q
        self._w[self._n : self._n + len(q)] = 1.0 if w is None else w
        self._weighted = self._weighted or (w is not None and bool(np.any(w != 1.0)))
        self._n += len(q)

    def _choose_kernel(self) -> None:
        """Ask ``kernel.use_compiled`` again where REDCAL_KERNEL changed (at every update
        and ``finalize``; reading the environment once costs about 1 us), with the
        problem's ``kernel.Gram`` and ``kernel.Dense`` made once (noise model and form do not
        change)."""
        env = os.environ.get("REDCAL_KERNEL")
        if self._use is None or self._use[0] != env:
            use = compiled_kernel.use_compiled(self.model, self.kernel)
            if use and self._gram is None:
                p = self.problem
                pl = compiled_kernel.plan(p.model, p.Sigma_as, p.form, p.M_c, True)
                self._gram = compiled_kernel.Gram(p.model, pl, p.form, self.W, self._free, self._g0)
                self._solve = compiled_kernel.Dense(len(self._free))
            self._use = (env, use)

    def _compiled(self) -> bool:
        """Whether the compiled kernel runs the evaluations (as last chosen)."""
        if self._use is None:
            self._choose_kernel()
        return self._use[1]

    def _evaluate(self, q: np.ndarray, g: np.ndarray):
        """Delta_q (eq. 15-16), H (eq. 20) and the convergence flags of readings q (K, n_q)
        at g: ``redundancy``'s, with no ``Redundancy`` record kept."""
        p = self.problem
        red = redundancy(p.model, q, g, p.Sigma_as, p.form, p.M_c, kernel=self.kernel)
        return red.delta_q, red.H, red.converged

    def _linearise(
        self, rows: np.ndarray | slice, x: np.ndarray, shift: np.ndarray | None = None
    ) -> np.ndarray:
        """G = M'M ((n_free + 1, n_free + 1)) of the whitened Jacobian and residual M = [J |
        e] (k n_q rows) of the stored poses ``rows`` (an index array or a slice) at free
        parameters x (vectorised; eq. 20's H on the free columns, eq. 16's Delta_q): J'J,
        J'e and e'e at once. ``shift`` d: the rows [J | e + J d] instead, shifted to first
        order to x + d (a summary's linearisation point). The compiled kernel forms G
        itself (``kernel.Gram``); where it cannot (a pose that did not converge, a row that
        is not finite), the poses' rows say which."""
        q = self._q[rows]
        scale = np.sqrt(self._w[rows]) if self._weighted else None
        if self._compiled():
            G = self._gram(q, x, scale, shift)
            if G is not None:
                return G
        delta_q, H, converged = self._evaluate(q, self._g(x))
        if not converged.all():
            bad = [self.ids[k] for k in np.arange(self._n)[rows][~converged]]
            raise CalibrationError(f"transforms did not converge at poses {', '.join(bad)}")
        with np.errstate(over="ignore", invalid="ignore"):
            M = self._rows(delta_q, H, scale, shift)
            if math.isfinite(float(np.vdot(M, M))):  # the usual case (one BLAS dot product)
                M = M.reshape(-1, len(self._free) + 1)
                return M.T @ M
            finite = np.isfinite(np.einsum("kij,kij->k", M, M))
        poses = np.arange(self._n)[rows]
        bad = [self.ids[k] for k in poses[~finite]] or [self.ids[k] for k in poses]
        raise CalibrationError(  # e.g. a reading of 1e300 mm: its square overflows the summary
            f"the residuals of poses {', '.join(bad)} are not finite (readings far outside "
            "what the model can produce)"
        )

    def _rows(
        self,
        delta_q: np.ndarray,
        H: np.ndarray,
        scale: np.ndarray | None,
        shift: np.ndarray | None = None,
    ) -> np.ndarray:
        """The whitened rows [J | e] (k, n_q, n_free + 1) of poses' Delta_q and H (e + J d
        with ``shift`` d)."""
        B = np.concatenate((H.take(self._free, axis=2), delta_q[:, :, None]), axis=2)
        if shift is not None:
            B[:, :, -1] += B[:, :, :-1] @ shift
        M = factors.left(self.W, B)
        if scale is not None:
            M *= scale[:, None, None]
        return M

    def _g(self, x: np.ndarray) -> np.ndarray:
        g = self._g0.copy()
        g[self._free] = x
        return g

    def _assign(self, start: int, n: int) -> dict[int, slice]:
        """Put the poses start..start+n-1 into segments (opening new ones as the current one
        fills up: by pose count or by the time column); returns the rows of each segment (a
        range of rows: a slice). Works segment by segment, not pose by pose."""
        if not self.segments:
            self._new_segment()
        if self.drift is None:  # one segment: every pose goes there
            self.segments[-1].rows.extend(range(start, start + n))
            return {len(self.segments) - 1: slice(start, start + n)}
        groups: dict[int, slice] = {}
        t = np.asarray(self.t[start : start + n], float)
        i = 0
        while i < n:
            seg = self.segments[-1]
            if self.segment_poses is not None:
                take = self.segment_poses - len(seg.rows)
            else:  # time segments; without times (NaN) every pose stays in this one
                t0 = self.t[seg.rows[0]] if seg.rows else t[i]
                take = int(np.searchsorted(t[i:], t0 + self.segment_seconds, side="left"))
            if take <= 0:
                self._new_segment()
                continue
            rows = range(start + i, start + min(i + take, n))
            seg.rows.extend(rows)
            groups[len(self.segments) - 1] = slice(rows.start, rows.stop)
            i += len(rows)
        return groups

    def _summarise(self, seg: _Segment, x: np.ndarray) -> None:
        """Rebuild a segment's summary from its stored readings, linearised at x."""
        G = self._linearise(np.array(seg.rows), x)
        self._sum.has[seg.index] = False
        self._add_to_summary(seg, G, x)

    def _add_to_summary(self, seg: _Segment, G: np.ndarray, x: np.ndarray) -> None:
        """Add poses' G of ``_linearise`` to a segment's summary: linearised at x where the
        summary is empty (it is then linearised there), else shifted to its g_lin (``shift``
        g_lin - x: e + J (g_lin - x), to first order): Lambda += J'J, eta -= J'e, f += e'e."""
        n, s, j = len(self._free), self._sum, seg.index
        s.version += 1
        if not s.has[j]:
            s.has[j] = True
            s.g_lin[j], s.Lam[j], s.eta[j], s.f[j] = x, G[:n, :n], -G[:n, n], G[n, n]
            return
        Lam, eta = s.Lam[j], s.eta[j]  # views, added to in place
        Lam += G[:n, :n]
        eta -= G[:n, n]
        s.f[j] += G[n, n]

    # iSAM2's coordinates ----------------------------------------------------------
    def _precondition(self, centre: np.ndarray) -> None:
        """Choose iSAM2's variable y, x = c + T y, with T' Lambda T = I for the information
        Lambda collected so far (prior included). GTSAM's Cholesky refuses a system whose
        diagonally equilibrated matrix has an estimated reciprocal condition number below
        sqrt(eps) (IndeterminateSystemException); a g that the poses determine but with
        strongly correlated parameters reaches 1e-10 in x (a raster scan: one actuator held
        while the other steps), and ~1 in y. A linear change of variable leaves every
        estimate and covariance as it is."""
        lam, V = np.linalg.eigh(self._information())
        lam = np.maximum(lam, lam[-1] * np.finfo(float).eps)
        self._c, self._T, self._Ti = centre.copy(), V / np.sqrt(lam), (V * np.sqrt(lam)).T
        self._K_pre = len(self.q)
        parts = self.problem.prior_parts()
        self._prior_y = None
        if parts is not None:  # |A y - b|^2: its normal equations, for _dense
            A, b = self._prior_rows(*parts)
            self._prior_y = A.T @ A, A.T @ b

    def _y(self, x: np.ndarray) -> np.ndarray:
        return self._Ti @ (x - self._c)

    def _x(self, y: np.ndarray) -> np.ndarray:
        return self._c + self._T @ y

    def _linear_factor(self, blocks: dict[int, np.ndarray], b: np.ndarray):
        """The whitened linear factor sum_j A_j y_j - b (exact: linear in y)."""
        args = [v for key, A in blocks.items() for v in (key, A)]
        jf = gtsam.JacobianFactor(*args, b, gtsam.noiseModel.Unit.Create(len(b)))
        lin = gtsam.Values()
        for key in blocks:
            lin.insert(key, np.zeros(len(self.free)))
        return gtsam.LinearContainerFactor(jf, lin)

    def _prior_rows(
        self, pos: np.ndarray, mean: np.ndarray, cov: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The problem's prior x[pos] ~ N(mean, cov) as whitened rows on y: |W (x[pos] -
        mean)|^2 = |A y - b|^2 (x = c + T y)."""
        W = factors.whitener(cov, "prior covariance")
        return W @ self._T[pos], W @ (mean - self._c[pos])

    def _prior_factor(self, key: int, pos: np.ndarray, mean: np.ndarray, cov: np.ndarray):
        """The problem's prior x[pos] ~ N(mean, cov), on y."""
        A, b = self._prior_rows(pos, mean, cov)
        return self._linear_factor({key: A}, b)

    def _walk_factor(self, key_a: int, key_b: int):
        """The drift between two segments, x_b - x_a ~ N(0, diag(drift^2)), on y."""
        A = self._T / self.drift[:, None]
        return self._linear_factor({key_a: -A, key_b: A}, np.zeros(len(self.free)))

    def _summary_factor(self, seg: _Segment) -> gtsam.LinearContainerFactor:
        T, s, j = self._T, self._sum, seg.index
        hf = gtsam.HessianFactor(seg.key, T.T @ s.Lam[j] @ T, T.T @ s.eta[j], float(s.f[j]))
        lin = gtsam.Values()
        lin.insert(seg.key, self._y(s.g_lin[j]))
        return gtsam.LinearContainerFactor(hf, lin)

    def _information(self) -> np.ndarray:
        """The information on the free parameters of all poses so far, and the prior."""
        info = self._sum.Lam[self._sum.held()].sum(axis=0)
        prior = self.problem.prior_information()
        return info if prior is None else info + prior

    def _identifiable(self) -> bool:
        """Whether every direction is known at least as well as the tolerances say (the WEAK
        threshold of identifiability), to eigvalsh's rounding (~eps * the largest)."""
        D = self.model.tolerances[self.free]
        ev = np.linalg.eigvalsh(self._information() * np.outer(D, D))
        return bool(ev[0] >= WEAK**2 - 64 * np.finfo(float).eps * ev[-1])

    # ----------------------------------------------------------------------------
    def _build(self, summarised: list[_Segment], x0: list[np.ndarray]) -> None:
        """A fresh iSAM2 holding the summary factors of ``summarised`` (first, so that their
        factor indices are the first ones), every segment's variable at its ``x0``, the
        prior on the first segment and the drift links between segments."""
        self.isam = gtsam.ISAM2(_isam_params())
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for seg in summarised:
            graph.add(self._summary_factor(seg))
        parts = self.problem.prior_parts()
        for j, seg in enumerate(self.segments):
            values.insert(seg.key, self._y(x0[j]))
            if j == 0 and parts is not None:
                graph.add(self._prior_factor(seg.key, *parts))
            if j > 0:
                graph.add(self._walk_factor(self.segments[j - 1].key, seg.key))
        new = self._isam_update(graph, values).getNewFactorsIndices()
        for seg, index in zip(summarised, new, strict=False):
            seg.factor_index = index

    def _start(self) -> None:
        """Initialise iSAM2 once the collected poses identify g: Gauss-Newton on them."""
        self._precondition(self._x0)
        self._guarded(
            lambda: self._build(self.segments, [self._x0] * len(self.segments)),
            lambda: self._settle(max_passes=50, tol=1e-3),
        )

    def _rebuild(self) -> None:
        """iSAM2 anew from the summaries at the current estimates, in coordinates chosen for
        the information collected by now."""
        x0 = self._estimates()
        self._precondition(x0[-1])
        self._guarded(lambda: self._build(self._held_segments(), x0), self._settle)

    def _guarded(self, *steps) -> None:
        """Run iSAM2 steps; where GTSAM still meets an indeterminate system, drop iSAM2 and
        go on collecting poses (it starts again when the information allows), rather than
        fail the stream. The summaries, hence every pose, are kept."""
        try:
            for step in steps:
                step()
        except RuntimeError:
            self.isam, self._X, self._F = None, None, None

    def _swap(self, seg: _Segment) -> None:
        """Replace the segment's summary factor in iSAM2."""
        graph = gtsam.NonlinearFactorGraph()
        graph.add(self._summary_factor(seg))
        remove = [] if seg.factor_index is None else [seg.factor_index]
        res = self._isam_update(graph, _NO_VALUES, remove)
        seg.factor_index = res.getNewFactorsIndices()[0]

    def _isam_update(self, graph, values, remove=()) -> gtsam.ISAM2Result:
        """One iSAM2 update, then its estimate read once (the only estimate crossing), every
        segment's in one array (extractVectors: the values in key order, g_0, g_1, ...)."""
        res = self.isam.update(graph, values, list(remove))
        Y = gtsam.utilities.extractVectors(self.isam.calculateEstimate(), "g")
        self._X = self._c + Y @ self._T.T
        self._F = None
        return res

    def _fold(self, groups: dict[int, slice]) -> None:
        """Bring the estimate up to date with the summaries of the segments ``groups`` names:
        with one segment (no drift) densely (``_dense``), else by swapping their summary
        factors in iSAM2."""
        if self.drift is None and self._dense():
            return
        for j in groups:
            self._swap(self.segments[j])

    def _dense(self) -> bool:
        """The estimate and its covariance where one segment holds every pose, solved in
        iSAM2's coordinates y (x = c + T y): the summary f - 2 eta'd + d'Lambda d (d = x -
        g_lin) plus the prior's |A y - b|^2 is least at (T'Lambda T + A'A) y = T'(Lambda
        (g_lin - c) + eta) + A'b, with covariance T (T'Lambda T + A'A)^-1 T'. That is what
        iSAM2 computes from the same factors (all linear: one variable, one clique, exact),
        without building a HessianFactor, eliminating and reading the marginal in GTSAM
        per pose (about 0.1 ms of a 0.3 ms update). iSAM2's summary factor is then left as it
        was until the next swap (``_settle``, ``finalize``) or rebuild; ``covariance`` gives
        this one meanwhile. False (nothing changed) where the system is not positive
        definite: the caller swaps in iSAM2, as before. The covariance is kept as its factor
        F = T R^-1 (A = R'R, covariance F F'): an update reads only its diagonal."""
        s, T = self._sum, self._T
        Lam, eta, g_lin = s.Lam[0], s.eta[0], s.g_lin[0]
        if self._compiled():  # the same algebra in one call (kernel.Dense)
            d = self._solve
            if not d(Lam, eta, g_lin, self._c, T, self._prior_y):
                return False
            self._X, self._F, self._std = d.x[None].copy(), d.F, d.std
            self._cache_terms(_FIRST, *d.quad.tolist())
            return True
        A = T.T @ Lam @ T
        b = T.T @ (Lam @ (g_lin - self._c) + eta)
        if self._prior_y is not None:
            A, b = A + self._prior_y[0], b + self._prior_y[1]
        lp = linalg.lapack()
        R, info = lp.dpotrf(A, clean=1)  # A = R'R (LAPACK direct: numpy.linalg's
        if info:  # checks and error-state set-up cost 3x the 10 x 10 factorisations)
            return False
        Ri = lp.dtrtri(R)[0]
        self._X = self._x(Ri @ (b @ Ri))[None]
        self._F = T @ Ri
        self._std = np.sqrt((self._F * self._F).sum(axis=1))
        return True

    def _estimate(self, j: int) -> np.ndarray:
        """Segment j's current estimate (the start x0 before iSAM2 starts)."""
        return self._x0 if self._X is None else self._X[j]

    def _estimates(self) -> np.ndarray:
        """Every segment's current estimate, (S, n)."""
        if self._X is None:
            return np.tile(self._x0, (len(self.segments), 1))
        return self._X

    def _held_segments(self) -> list[_Segment]:
        return [self.segments[j] for j in self._sum.held()]

    def _terms(self) -> tuple[np.ndarray, np.ndarray, float, float]:
        """(j, dist, worst, chi2) of the segments j holding poses, at their current estimates:
        each one's distance from its summary's linearisation point in predicted std per free
        parameter (the Mahalanobis distance over sqrt(n); None after a dense solve, whose one
        segment's distance is the largest), the largest, and the chi-square of the summaries'
        quadratic models f - 2 u'eta + u'Lambda u (u = x - g_lin). Computed once per estimate
        and summaries (the dense solve's from its own terms)."""
        c = self._quad
        if c is None or c[0] != self._sum.version or c[1] is not self._X:
            self._cache_terms(*self._sum.terms(self._estimates()))
        return self._quad[2]

    def _cache_terms(self, j: np.ndarray, uLu, ue) -> None:
        """Keep ``_terms`` from the segments j's u'Lambda u and u'eta: arrays, or floats for
        the one segment of a dense solve (in floats: a few numpy calls on 1-element arrays
        cost a tenth of a whole update)."""
        n, f = len(self.free), self._sum.f
        if isinstance(uLu, float):
            worst = math.sqrt(max(uLu, 0.0) / n)
            terms = (j, None, worst, f.item(j[0]) + uLu - 2.0 * ue)
        else:
            dist = np.sqrt(np.maximum(uLu, 0.0) / n)
            worst = float(dist.max()) if len(j) else 0.0
            terms = (j, dist, worst, float(f[j].sum() + uLu.sum() - 2.0 * ue.sum()))
        self._quad = (self._sum.version, self._X, terms)

    def _settle(self, max_passes: int = 1, tol: float | None = None, force: bool = False) -> None:
        """Re-linearise the segments that moved more than ``tol`` (default: the threshold)
        predicted std from their summaries' linearisation points (``force``: every segment
        in the first pass, so that the result no longer depends on the path taken). Stops
        early when a pass no longer halves the largest move: that is the numerical floor
        of the transforms (measured: ~1e-8 std at K = 1e4, where a 1e-9 tolerance took 40
        passes and 35 s instead of a few)."""
        tol = self.relinearize if tol is None else tol
        previous = np.inf
        for k in range(max_passes):
            X, forced = self._estimates(), force and k == 0
            # adding poses moves the estimate by about sqrt(added / K) of its distance from
            # the linearisation point, so re-linearising at 1 happens each time K doubles
            j, dist, worst, _ = self._terms()
            if not forced and worst <= tol:
                break
            moved = j if forced or len(j) == 1 else j[dist > tol]
            if not len(moved) or (not forced and worst > 0.5 * previous):
                break
            previous = worst
            for i in moved:
                seg = self.segments[i]
                self._summarise(seg, X[i])
                self._swap(seg)
                self.relinearizations += 1

    def update(
        self,
        q: np.ndarray,
        pose_ids: Sequence | None = None,
        t: Sequence | None = None,
        weights: Sequence | None = None,
    ) -> dict:
        """Add one pose (q of shape (n_q,)) or a few (k, n_q); returns the new state.
        ``weights``: known per-pose weights, as for ``Calibrator.fit`` (a measurement's ``w``
        column: pose k's reading covariance is Sigma_as / w_k)."""
        self._choose_kernel()
        q = np.asarray(q, float)
        if q.ndim == 1:
            q = q[None]
        if q.ndim != 2 or q.shape[1] != self._n_q or not np.isfinite(q).all():
            raise InputError(f"readings must be finite, of shape (k, {self._n_q})")
        w = pose_weights(weights, len(q))
        start = self._n
        ids = (
            [str(start + i) for i in range(len(q))]
            if pose_ids is None
            else [str(p) for p in pose_ids]
        )
        if len(ids) != len(q):
            raise InputError(f"{len(ids)} pose ids for {len(q)} poses")
        known = [p for p in ids if p in self._seen]
        if known or len(set(ids)) < len(ids):
            raise DuplicatePoseError(
                f"pose id(s) {', '.join(known or ids)} already folded in (or repeated)"
            )
        tt = [math.nan] * len(q) if t is None else np.asarray(t, float).reshape(-1).tolist()
        self.t.extend(tt)
        self._append(q, w)
        self.ids += ids
        relins = self.relinearizations
        groups = self._assign(start, len(q))
        try:
            lin = {}
            for j, rows in groups.items():
                x = self._estimate(j)
                shift = self._sum.g_lin[j] - x if self._sum.has[j] else None
                lin[j] = (x, self._linearise(rows, x, shift))
        except CalibrationError as exc:  # the poses are not kept
            self._n = start
            del self.ids[start:], self.t[start:]
            for seg in self.segments:
                seg.rows = [r for r in seg.rows if r < start]
            raise CalibrationError(f"pose(s) {', '.join(ids)} not added: {exc}") from None
        for j, (x, G) in lin.items():
            self._add_to_summary(self.segments[j], G, x)
        self._seen.update(ids)
        if self.isam is None:
            if self._identifiable():
                self._start()
        elif self._n >= 4 * self._K_pre:  # coordinates for what is known by now
            self._rebuild()
        else:
            self._guarded(lambda: self._fold(groups), self._settle)
            if self.isam is None:
                self._rebuild()
        return self._record(
            ids[-1],
            None if math.isnan(tt[-1]) else tt[-1],
            len(ids),
            self.relinearizations > relins,
        )

    def has(self, pose_id) -> bool:
        """Whether the pose ``pose_id`` is already folded into the estimate."""
        return str(pose_id) in self._seen

    def chi2(self) -> float:
        """Sum of squared whitened residuals of all poses at the current estimate, from the
        summaries (their quadratic model: f - 2 eta.d + d.Lambda.d, d = x - g_lin)."""
        return self._terms()[3]

    def _new_segment(self) -> None:
        j = len(self.segments)
        start = self._estimate(j - 1) if self.isam is not None else None
        self.segments.append(_Segment(j))
        self._sum.add_segment()
        if self.isam is not None:  # a new variable, linked to the previous one by the random walk
            prev = self.segments[j - 1]
            graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            values.insert(self.segments[j].key, self._y(start))
            graph.add(self._walk_factor(prev.key, self.segments[j].key))
            self._isam_update(graph, values)

    def _record(self, pose: str, t, poses: int = 1, relinearised: bool = False) -> dict:
        est, std = self.estimate_free, None
        if self._F is not None:  # the diagonal of F F'
            std = self._std
        elif self.isam is not None:
            std = np.sqrt(np.diag(self.covariance()))
        row = dict(
            n=self._n,
            pose=pose,
            t=None if t is None else float(t),
            segment=len(self.segments) - 1,
            estimate=est.tolist(),
            std=None if std is None else std.tolist(),
            poses=poses,
            chi2=self.chi2(),
            relinearised=bool(relinearised),
        )
        self.history.append(row)
        return row

    def replay(
        self,
        q: np.ndarray,
        pose_ids: Sequence | None = None,
        t: Sequence | None = None,
        weights: Sequence | None = None,
    ) -> OnlineCalibrator:
        """One update per pose, in order (a recorded stream)."""
        q = np.asarray(q, float)
        for i in range(len(q)):
            self.update(
                q[i],
                None if pose_ids is None else [pose_ids[i]],
                None if t is None else [t[i]],
                None if weights is None else [weights[i]],
            )
        return self

    # ----------------------------------------------------------------------------
    @property
    def estimate_free(self) -> np.ndarray:
        """Current estimate of the free parameters (latest segment)."""
        if self.isam is None:
            return self._x0.copy()
        return self._X[-1].copy()

    @property
    def estimate(self) -> np.ndarray:
        return self._g(self.estimate_free)

    def covariance(self, segment: int = -1) -> np.ndarray:
        """Marginal covariance of a segment's free parameters (iSAM2)."""
        if self.isam is None:
            raise CalibrationError("not identifiable yet: more poses (or a prior) are needed")
        if self._F is not None:  # solved densely (one segment)
            self.segments[segment]  # (an index error as iSAM2's path gives)
            return self._F @ self._F.T
        T = self._T
        return T @ self.isam.marginalCovariance(self.segments[segment].key) @ T.T

    def finalize(self, max_passes: int = 50) -> CalibrationResult:
        """Re-linearise every segment until converged and return the estimate of the latest
        segment with its marginal covariance (without drift: the batch estimate), and the
        residuals of all poses, each at its own segment's estimate."""
        if self.isam is None:
            raise CalibrationError(
                f"{len(self.q)} poses do not identify the free parameters; fix some or give a prior"
            )
        self._choose_kernel()
        self._settle(max_passes=max_passes, tol=1e-9, force=True)
        # once more at the converged estimate: the summaries (hence the covariance) are then
        # those of that estimate alone, whatever way the stream took (restarts included)
        self._settle(max_passes=1, force=True)
        X = self._X
        x = X[-1]
        # residuals of every pose at its own segment's estimate; the random-walk links add
        # n_free equations per link, so the dof are those of one g: K r (+ prior) - n_free
        e = np.empty((len(self.q), self.model.n_q))
        for seg, x_seg in zip(self.segments, X, strict=True):
            if not seg.rows:  # opened for a pose that was then refused
                continue
            rows = np.array(seg.rows)
            delta_q, H, _ = self._evaluate(self._q[rows], self._g(x_seg))
            scale = np.sqrt(self._w[rows]) if self._weighted else None
            e[rows] = self._rows(delta_q, H, scale)[:, :, -1]
        dof = len(self.q) * self.model.redundancy - len(self.free)
        parts = self.problem.prior_parts()
        prior_chi2 = 0.0
        if parts is not None:
            pos, mean, cov = parts
            d = X[0][pos] - mean
            prior_chi2, dof = float(d @ np.linalg.solve(cov, d)), dof + len(pos)
        if len(X) > 1:  # the random-walk links' squared steps
            prior_chi2 += float(np.sum((np.diff(X, axis=0) / self.drift) ** 2))
        return CalibrationResult(
            problem=self.problem,
            g=self._g(x),
            information=np.linalg.inv(self.covariance()),
            residuals=e,
            dof=dof,
            iterations=self.relinearizations,
            converged=True,
            method="online (iSAM2)"
            + (f", {len(self.segments)} drift segments" if self.drift is not None else ""),
            pose_ids=np.array(self.ids),
            prior_chi2=prior_chi2,
            settings=dict(self.settings(), segments=len(self.segments)),
            history=self.history,
            q=self.q.copy(),
        ).check_finite()

    # ----------------------------------------------------------------------------
    def settings(self) -> dict:
        """The online settings (drift model, re-linearisation threshold), as JSON."""
        return dict(
            relinearize=self.relinearize,
            drift=None if self.drift is None else self.drift.tolist(),
            segment_poses=self.segment_poses,
            segment_seconds=self.segment_seconds,
        )

    def options(self) -> dict:
        """Everything that shapes the estimate, as JSON: a state is resumed only under the
        same options (the problem: free parameters, noise, form, start, prior; and the
        drift model). The start geometry is recorded as used (nominal when not given)."""
        problem = dict(self.problem.to_dict(), g0=self._g0.tolist())
        problem.pop("auto")
        return dict(problem, **self.settings())

    def save(self, path: str | Path, extra: dict | None = None) -> None:
        """Write the state to ``path`` (.npz: arrays plus a JSON header, no pickle),
        atomically. ``extra`` (JSON) is kept in the header for the caller (the command line
        records how far its output file was written)."""
        from importlib.metadata import PackageNotFoundError, version

        from redcal.estimation.io import atomic_write

        try:  # the library does not import the package root (that is the command line's)
            redcal_version = version("redcal")
        except PackageNotFoundError:
            redcal_version = "source"
        S, summaries = len(self.segments), self._sum
        seg_of = np.empty(len(self.q), int)
        for j, seg in enumerate(self.segments):
            seg_of[seg.rows] = j
        header = dict(
            format=STATE_FORMAT,
            format_version=STATE_VERSION,
            redcal_version=redcal_version,
            model=dict(
                name=self.model.name, spec=self.model.spec, fingerprint=self.model.fingerprint
            ),
            options=self.options(),
            started=self.isam is not None,
            poses=len(self.q),
            segments=S,
            relinearizations=self.relinearizations,
            extra=extra or {},
        )

        arrays = dict(
            header=np.array(json.dumps(header)),
            q=self.q,
            w=self.weights,
            ids=np.array(self.ids, dtype=str),
            t=np.array(self.t, float),
            segment=seg_of,
            # a segment's summary where it holds poses (zeros where not)
            **{k: getattr(summaries, k)[:S] for k in summaries.FIELDS},
            estimate=self._estimates(),
        )
        with atomic_write(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **arrays)

    @staticmethod
    def read_header(path: str | Path) -> dict:
        """The JSON header of a state file (checked to be one, of a format this reads)."""
        return _read_state(Path(path))[0]

    @classmethod
    def load(cls, path: str | Path, model, expect: OnlineCalibrator | None = None):
        """The calibrator saved in ``path``, for ``model`` (its fingerprint must match).
        With ``expect`` (a calibrator built from the current options), other options are
        refused too, naming the ones that differ. Raises StateError."""
        path = Path(path)
        header, arrays = _read_state(path)
        saved = header["model"]
        if saved["fingerprint"] != model.fingerprint:
            raise StateError(
                f"{path}: state of model '{saved['name']}' (spec {saved.get('spec')}, "
                f"fingerprint {saved['fingerprint'][:12]}), not of '{model.name}' (spec "
                f"{model.spec}, fingerprint {model.fingerprint[:12]}); "
                "use another state file for another model"
            )
        opts = header["options"]
        if expect is not None:
            now = json.loads(json.dumps(expect.options()))
            differ = [k for k in sorted(set(opts) | set(now)) if opts.get(k) != now.get(k)]
            if differ:
                raise StateError(
                    f"{path}: state written with other options ({', '.join(differ)} differ: "
                    + "; ".join(f"{k} was {opts.get(k)!r}, now {now.get(k)!r}" for k in differ)
                    + "); resume with the same options or use another state file"
                )
        oc = cls(
            Problem.from_dict(model, opts),
            relinearize=opts["relinearize"],
            drift=opts["drift"],
            segment_poses=opts["segment_poses"],
            segment_seconds=opts["segment_seconds"],
        )
        oc._restore(header, arrays)
        return oc

    def _restore(self, header: dict, a: dict) -> None:
        q = a["q"].reshape(-1, self.model.n_q)
        self._n = 0
        self._append(q, a["w"] if "w" in a else None)  # states before weights: 1
        self.ids = [str(i) for i in a["ids"]]
        self._seen = set(self.ids)
        self.t = a["t"].tolist()
        self.relinearizations = int(header["relinearizations"])
        s = self._sum
        for j in range(int(header["segments"])):
            self.segments.append(_Segment(j, np.flatnonzero(a["segment"] == j).tolist()))
            s.add_segment()
        S = s.size
        for k in s.FIELDS:  # rows not held are never read
            getattr(s, k)[:S] = a[k]
        if not header["started"]:
            return
        # iSAM2 from the summaries, the prior and the drift links, at the saved estimates
        x0 = a["estimate"].reshape(S, len(self.free)).copy()
        self._precondition(x0[-1])
        self._guarded(lambda: self._build(self._held_segments(), x0))


_FIRST = np.array([0])  # the one segment a dense solve is of
_NO_VALUES = gtsam.Values()  # no new variables (iSAM2 takes the values by const reference)


def _isam_params() -> gtsam.ISAM2Params:
    """iSAM2's settings for the summary swaps: a removed factor's slot is reused by the next
    one (``findUnusedFactorSlots``). GTSAM's default appends every new factor and leaves the
    removed one's slot empty, so the factor graph grows by one slot per update and the
    update's cost with it (measured, one 10-parameter HessianFactor swapped: 22 us per update
    over the first 1,000 swaps, 130 us after 20,000; with the slots reused, 17 us flat).
    Every factor is linear (LinearContainerFactor), so relinearisation is off: redcal
    re-linearises the summaries itself (``_settle``)."""
    params = gtsam.ISAM2Params()
    params.findUnusedFactorSlots = True
    params.enableRelinearization = False
    return params


_STATE_ARRAYS = ("q", "ids", "t", "segment", "has", "g_lin", "Lam", "eta", "f", "estimate")
_STATE_KEYS = ("model", "options", "started", "segments", "relinearizations")


def _read_state(path: Path) -> tuple[dict, dict]:
    if not path.exists():
        raise StateError(f"{path}: no such state file")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        header = json.loads(str(arrays.pop("header")))
        if not isinstance(header, dict):
            raise ValueError("header is not an object")
    except (EOFError, zipfile.BadZipFile) as exc:
        why = str(exc) or type(exc).__name__
        raise StateError(
            f"{path}: not a redcal online state file (empty, cut short or damaged: {why})"
        ) from None
    except (OSError, ValueError, KeyError) as exc:
        raise StateError(f"{path}: not a redcal online state file ({exc})") from None
    if header.get("format") != STATE_FORMAT:
        raise StateError(f"{path}: not a redcal online state file")
    version = header.get("format_version")
    if not isinstance(version, int) or version > STATE_VERSION:
        raise StateError(
            f"{path}: state format {version} was written by a newer redcal "
            f"({header.get('redcal_version')}); this one reads up to format {STATE_VERSION}"
        )
    missing = [k for k in _STATE_KEYS if k not in header] + [
        f"array {k}" for k in _STATE_ARRAYS if k not in arrays
    ]
    if missing:
        raise StateError(f"{path}: not a whole state file ({', '.join(missing)} missing)")
    K, S = len(arrays["ids"]), header["segments"]
    sizes = {k: len(np.atleast_1d(arrays[k])) for k in _STATE_ARRAYS}
    wrong = [k for k in ("q", "t", "segment") if sizes[k] != K] + [
        k for k in ("has", "g_lin", "Lam", "eta", "f", "estimate") if sizes[k] != S
    ]
    if wrong or not isinstance(S, int):
        raise StateError(
            f"{path}: not a whole state file (arrays of inconsistent sizes: {', '.join(wrong)} "
            f"for {K} poses in {S} segments)"
        )
    return header, arrays
