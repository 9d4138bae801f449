"""GTSAM factors on the shared geometry variable g (the free part of it).

Every pose k is one factor: error Delta_q_k(g) (eq. 16), Jacobian H_k (eq. 20), noise
model Sigma_as so that M_as = Sigma_as^-1 (eq. 17). The pose unknowns are eliminated
inside the factor by the forward-inverse composition. A block factor carries many poses in
one callback, pre-whitened, and is the sum of its per-pose factors to the last digit.

All factors of one problem share a PoseEvaluator: the first factor GTSAM asks at a new g
triggers one vectorised evaluation of every pose; the others slice it.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import gtsam
import numpy as np
from redcal.estimation.linalg import left, whitener
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.redundancy import Redundancy, redundancy


class PoseEvaluator:
    """Delta_q_k and H_k of a fixed set of readings at any g, cached for the last g.

    ``free`` indexes the parameters the GTSAM variable holds; the others stay at their
    values in ``g_base``. Poses whose transforms fail at some g are recorded in ``failed``
    and contribute nothing (never silently kept). ``weights`` (K,) are known per-pose
    weights: pose k's reading covariance is Sigma_as / weights[k] (a per-pose weight column;
    a uniform scale of Sigma_as does not move the ml fit, so only the whitening changes).
    ``kernel`` is passed to every ``redundancy`` call (None: REDCAL_KERNEL).
    """

    def __init__(
        self,
        model: Mechanism,
        q: np.ndarray,
        Sigma_as: np.ndarray,
        free: np.ndarray,
        g_base: np.ndarray,
        form: str = "ml",
        M_c: np.ndarray | None = None,
        weights: np.ndarray | None = None,
        kernel: str | None = None,
    ):
        self.kernel = kernel
        self.weights = None if weights is None else np.asarray(weights, float)
        self.model, self.q, self.Sigma_as, self.form, self.M_c = model, q, Sigma_as, form, M_c
        self.free = np.asarray(free, int)
        self.g_base = np.asarray(g_base, float).copy()
        self.W = whitener(Sigma_as, "Sigma_as")
        self.failed: set[int] = set()
        self.evaluations = 0
        self._x: np.ndarray | None = None
        self._red: Redundancy | None = None
        self._prev: tuple[np.ndarray, Redundancy] | None = None
        self._warm: Redundancy | None = None
        self._normal: tuple | None = None  # the last normal equations and their arguments

    def set_free(self, free: np.ndarray) -> None:
        """Hold other parameters at their current values; the cached evaluation stays valid
        (g itself does not change)."""
        if self._x is not None:
            self.g_base = self.g(self._x)
        self.free = np.asarray(free, int)
        if self._x is not None:
            self._x = self.g_base[self.free]
        self._prev = None

    def g(self, x: np.ndarray) -> np.ndarray:
        g = self.g_base.copy()
        g[self.free] = x
        return g

    def __call__(self, x: np.ndarray) -> Redundancy:
        """The poses at g(x), with H always: GTSAM asks for the error at a trial point and,
        once it accepts it (nearly always, with LM's small damping), linearises there next;
        computing H with the error costs less than fitting every pose twice. The evaluation
        before the last is kept too: a rejected last trial leaves the estimate at the point
        before it, which the result then asks for again."""
        x = np.asarray(x, float)
        if self._prev is not None and np.array_equal(x, self._prev[0]):
            self._prev, (self._x, self._red) = (self._x, self._red), self._prev
        elif self._x is None or not np.array_equal(x, self._x):
            red = redundancy(
                self.model,
                self.q,
                self.g(x),
                self.Sigma_as,
                self.form,
                self.M_c,
                warm=self._warm,
                kernel=self.kernel,
            )
            bad = ~red.converged
            if bad.any():
                self.failed.update(np.flatnonzero(bad).tolist())
                red.delta_q[bad] = 0.0
                if red.H is not None:
                    red.H[bad] = 0.0
            else:
                self._warm = red
            if self._x is not None:
                self._prev = (self._x, self._red)
            self._x, self._red = x.copy(), red
            self.evaluations += 1
        return self._red

    def pose_scale(self, rows: np.ndarray, sqrt_w: np.ndarray | None = None) -> np.ndarray | None:
        """Per-pose factor on the whitened rows: sqrt of the known weights times sqrt_w."""
        if self.weights is None:
            return sqrt_w
        s = np.sqrt(self.weights)
        return s if sqrt_w is None else s * sqrt_w

    def residuals(self, x: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Whitened discrepancies (len(rows), n_q), known per-pose weights applied."""
        e = self(x).delta_q[rows] @ self.W.T
        return e if self.weights is None else e * np.sqrt(self.weights[rows, None])

    def whitened(self, x: np.ndarray, rows: np.ndarray, sqrt_w=None, jacobians: bool = True):
        """W Delta_q and W H[:, :, free] of ``rows`` (J None unless asked), times
        sqrt(weight) per pose (the known weights and ``sqrt_w``)."""
        red = self(x)
        sqrt_w = self.pose_scale(rows, sqrt_w)
        e = red.delta_q[rows] @ self.W.T
        if sqrt_w is not None:
            e = e * sqrt_w[rows, None]
        if not jacobians:
            return e.reshape(-1), None
        J = left(self.W, red.H[rows][:, :, self.free])
        if sqrt_w is not None:
            J = J * sqrt_w[rows, None, None]
        return e.reshape(-1), J.reshape(-1, len(self.free))

    def normal_equations(
        self, x: np.ndarray, rows: np.ndarray, sqrt_w: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """Lambda = J^T J, eta = -J^T e and f = e^T e of ``whitened(x, rows, sqrt_w)``; the
        last ones are kept (read-only: a caller adding to them copies), so that a calibration's
        rank check and first linearisation, and its last linearisation and the result's
        information, share one product each."""
        key = (np.asarray(x, float), rows, sqrt_w, self.free)
        last = self._normal
        if last is None or not all(map(_same, last[0], key)):
            out = self._normal_equations(x, rows, sqrt_w)
            for a in out[:2]:
                a.flags.writeable = False
            key = tuple(None if a is None else np.array(a) for a in key)
            self._normal = last = (key, out)
        return last[1]

    def _normal_equations(
        self, x: np.ndarray, rows: np.ndarray, sqrt_w: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """``normal_equations`` computed, without the copies ``whitened`` makes: every column
        of H is whitened (one broadcast matmul, no copy of the rows when they are all the
        poses) and the free ones are taken from the (n_g, n_g) product, which costs less than
        copying the free columns of every pose's H first."""
        red = self(x)
        scale = self.pose_scale(rows, sqrt_w)
        every = len(rows) == len(self.q) and np.array_equal(rows, np.arange(len(self.q)))
        H = red.H if every else red.H[rows]
        dq = red.delta_q if every else red.delta_q[rows]
        d = np.diag(self.W)
        if np.array_equal(self.W, np.diag(d)):  # uncorrelated readings: one product each
            c = d if scale is None else scale[rows, None] * d
            J, e = H * c[..., None], dq * c
        else:
            J, e = left(self.W, H), dq @ self.W.T
            if scale is not None:
                J *= scale[rows, None, None]
                e *= scale[rows, None]
        J, e = J.reshape(-1, J.shape[-1]), e.reshape(-1)
        Lam = (J.T @ J)[np.ix_(self.free, self.free)]
        return Lam, -(e @ J)[self.free], float(e @ e)


def _same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    return a is b or (a is not None and b is not None and np.array_equal(a, b))


def _pose_error(ev: PoseEvaluator, k: int, this: gtsam.CustomFactor, values: gtsam.Values, H):
    red = ev(values.atVector(this.keys()[0]))
    if H is not None:
        H[0] = red.H[k][:, ev.free]
    return red.delta_q[k]


def gaussian(cov: np.ndarray) -> gtsam.noiseModel.Base:
    """A Gaussian noise model that keeps every covariance entry. GTSAM's "smart" default
    judges diagonality with an absolute tolerance and, at nanometre scales (covariances
    of ~1e-9 mm^2), silently drops correlations: measured here, so smart is off."""
    return gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, float), False)


def pose_factor(
    ev: PoseEvaluator, k: int, key: int, robust: gtsam.noiseModel.mEstimator.Base | None = None
) -> gtsam.CustomFactor:
    """Pose k's factor: error Delta_q_k, Jacobian H_k, noise Sigma_as / weight_k (optionally
    robust)."""
    noise = gaussian(ev.Sigma_as if ev.weights is None else ev.Sigma_as / ev.weights[k])
    if robust is not None:
        noise = gtsam.noiseModel.Robust.Create(robust, noise)
    return gtsam.CustomFactor(noise, [key], partial(_pose_error, ev, k))


def _block_error(ev, rows, sqrt_w, this: gtsam.CustomFactor, values: gtsam.Values, H):
    e, J = ev.whitened(values.atVector(this.keys()[0]), rows, sqrt_w, H is not None)
    if H is not None:
        H[0] = J
    return e


def block_factor(
    ev: PoseEvaluator, rows: np.ndarray, key: int, sqrt_w: np.ndarray | None = None
) -> gtsam.CustomFactor:
    """Poses ``rows`` in one factor: pre-whitened errors W Delta_q_k (times per-pose
    sqrt(weight) for robust IRLS), unit noise. Equal to the sum of the per-pose factors."""
    rows = np.asarray(rows, int)
    noise = gtsam.noiseModel.Unit.Create(len(rows) * ev.model.n_q)
    return gtsam.CustomFactor(noise, [key], partial(_block_error, ev, rows, sqrt_w))


def _prior_error(idx, mean, this, values, H):
    x = values.atVector(this.keys()[0])
    if H is not None:
        S = np.zeros((len(idx), len(x)))
        S[np.arange(len(idx)), idx] = 1.0
        H[0] = S
    return x[idx] - mean


def prior_factor(
    key: int, idx: Sequence[int], mean: np.ndarray, cov: np.ndarray
) -> gtsam.CustomFactor:
    """Gaussian prior on the entries ``idx`` of the variable: N(mean, cov)."""
    return gtsam.CustomFactor(
        gaussian(cov), [key], partial(_prior_error, np.asarray(idx, int), np.asarray(mean, float))
    )


def _between_error(this, values, H):
    a, b = (values.atVector(k) for k in this.keys())
    if H is not None:
        n = len(a)
        H[0] = -np.eye(n)
        H[1] = np.eye(n)
    return b - a


def random_walk_factor(key_a: int, key_b: int, cov: np.ndarray) -> gtsam.CustomFactor:
    """Drift of g between two time segments: g_b - g_a ~ N(0, cov)."""
    return gtsam.CustomFactor(gaussian(cov), [key_a, key_b], _between_error)


def blocks(n: int, size: int) -> list[np.ndarray]:
    """Pose index blocks of at most ``size``."""
    return [np.arange(i, min(i + size, n)) for i in range(0, n, size)]
