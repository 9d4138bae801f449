"""Online calibration with iSAM2: poses one at a time (or in small batches), the estimate
and its marginal covariance after every update, at a cost that does not grow with K.

Design (see architecture.md, "iSAM2 with a single shared variable"): with one shared
variable g, plain iSAM2 re-linearises every pose factor on every update (O(K)). Instead,
each time segment j has one variable g_j and one summary factor: the Gauss-Newton
information of all its poses, a HessianFactor (Lambda, eta at a linearisation point
g_lin) wrapped in a LinearContainerFactor and swapped through ``removeFactorIndices``.
A new pose is linearised once, at the current estimate, and added to its segment's
summary (O(1)). When the estimate has moved more than ``relinearize`` predicted standard
deviations from g_lin, the summary is rebuilt from the stored readings (one vectorised
pass; rare, since the std shrinks as the poses accumulate). ``finalize()`` re-linearises
until convergence, which reproduces the batch estimate.

Slow drift of g (thermal): with ``drift`` set, a new segment starts every
``segment_poses`` poses (or ``segment_seconds`` of the ``t`` column), linked to the
previous one by a random walk g_{j+1} - g_j ~ N(0, diag(drift^2)).
Until the first poses (plus prior) determine every free direction at least as well as
the tolerances do (identifiability's WEAK threshold), updates only collect
poses: the estimate stays at g0 and its std is reported as unknown (None).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np
from redcal.estimation import factors
from redcal.estimation.calibrate import CalibrationError, Calibrator
from redcal.estimation.identifiability import WEAK
from redcal.estimation.redundancy import redundancy
from redcal.estimation.results import CalibrationResult


@dataclass
class _Segment:
    """The poses of one time segment and its summary factor."""

    key: int
    rows: list[int] = field(default_factory=list)
    g_lin: np.ndarray | None = None  # linearisation point of the summary (free part)
    Lam: np.ndarray | None = None
    eta: np.ndarray | None = None
    f: float = 0.0
    factor_index: int | None = None


class OnlineCalibrator:
    """Incremental (iSAM2) calibration; the configuration is that of ``Calibrator``.

    Parameters beyond Calibrator's: ``relinearize`` (threshold in predicted std),
    ``drift`` (random-walk std per segment, mm; scalar or per free parameter),
    ``segment_poses`` / ``segment_seconds`` (segment length when drifting).
    """

    def __init__(
        self,
        model,
        relinearize: float = 1.0,
        drift: float | Sequence[float] | None = None,
        segment_poses: int | None = None,
        segment_seconds: float | None = None,
        **options,
    ):
        if options.get("robust"):
            raise ValueError("robust losses are available in batch calibration only")
        self.config = Calibrator(model, **options)
        self.model = model
        self.free = self.config.free
        n = len(self.free)
        if relinearize <= 0:
            raise ValueError(f"relinearize must be positive, got {relinearize}")
        self.relinearize = relinearize
        self.drift = None
        if drift is not None:
            d = np.broadcast_to(np.asarray(drift, float), (n,)).copy()
            if not np.all(np.isfinite(d)) or np.any(d <= 0):
                raise ValueError("drift std must be positive")
            if (segment_poses is None) == (segment_seconds is None):
                raise ValueError("with drift, give exactly one of segment_poses or segment_seconds")
            self.drift = d
        self.segment_poses, self.segment_seconds = segment_poses, segment_seconds
        self.W = factors.whitener(self.config.Sigma_as, "Sigma_as")
        self._q = np.empty((64, model.n_q))  # grows by doubling: appending is O(1) per pose
        self._n = 0
        self.ids: list[str] = []
        self.t: list[float] = []
        self.state = np.empty((0, 0))  # per-pose forward states, to warm-start
        self.segments: list[_Segment] = []
        self.isam: gtsam.ISAM2 | None = None
        self.history: list[dict] = []
        self.relinearizations = 0
        self._x0 = self.config.g0[self.free]

    # ----------------------------------------------------------------------------
    @property
    def names(self) -> list[str]:
        return self.config.names

    @property
    def q(self) -> np.ndarray:
        """The stored readings, (K, n_q)."""
        return self._q[: self._n]

    def _append(self, q: np.ndarray) -> None:
        if self._n + len(q) > len(self._q):
            grown = np.empty((max(2 * len(self._q), self._n + len(q)), self._q.shape[1]))
            grown[: self._n] = self._q[: self._n]
            self._q = grown
        self._q[self._n : self._n + len(q)] = q
        self._n += len(q)

    def _key(self, j: int) -> int:
        return gtsam.symbol("g", j)

    def _linearise(self, rows: np.ndarray, x: np.ndarray):
        """Whitened e and J (per pose) of stored poses at free parameters x (vectorised)."""
        red = redundancy(
            self.model,
            self.q[rows],
            self._g(x),
            self.config.Sigma_as,
            self.config.form,
            self.config.M_c,
        )
        if not red.converged.all():
            bad = [self.ids[rows[i]] for i in np.flatnonzero(~red.converged)]
            raise CalibrationError(f"transforms did not converge at poses {', '.join(bad)}")
        e = red.delta_q @ self.W.T
        J = factors.left(self.W, red.H[:, :, self.free])
        return e, J

    def _g(self, x: np.ndarray) -> np.ndarray:
        g = self.config.g0.copy()
        g[self.free] = x
        return g

    def _assign(self, start: int, n: int) -> dict[int, np.ndarray]:
        """Put the poses start..start+n-1 into segments (opening new ones as the current one
        fills up: by pose count or by the time column); returns the rows of each segment.
        Works segment by segment, not pose by pose."""
        groups: dict[int, np.ndarray] = {}
        t = np.asarray(self.t[start : start + n], float)
        if not self.segments:
            self._new_segment()
        i = 0
        while i < n:
            seg = self.segments[-1]
            if self.drift is None:
                take = n - i
            elif self.segment_poses is not None:
                take = self.segment_poses - len(seg.rows)
            else:  # time segments; without times (NaN) every pose stays in this one
                t0 = self.t[seg.rows[0]] if seg.rows else t[i]
                take = int(np.searchsorted(t[i:], t0 + self.segment_seconds, side="left"))
            if take <= 0:
                self._new_segment()
                continue
            rows = np.arange(start + i, start + min(i + take, n))
            seg.rows.extend(rows.tolist())
            groups[len(self.segments) - 1] = rows
            i += len(rows)
        return groups

    def _summarise(self, seg: _Segment, x: np.ndarray) -> None:
        """Rebuild a segment's summary from its stored readings, linearised at x."""
        e, J = self._linearise(np.array(seg.rows), x)
        J2 = J.reshape(-1, len(self.free))
        e2 = e.reshape(-1)
        seg.g_lin, seg.Lam, seg.eta, seg.f = x.copy(), J2.T @ J2, -J2.T @ e2, float(e2 @ e2)

    def _add_to_summary(self, seg: _Segment, e: np.ndarray, J: np.ndarray, x: np.ndarray) -> None:
        """Add poses linearised at x to a summary linearised at g_lin (first-order shift)."""
        if seg.Lam is None:
            seg.g_lin = x.copy()
            n = len(self.free)
            seg.Lam, seg.eta, seg.f = np.zeros((n, n)), np.zeros(n), 0.0
        J2 = J.reshape(-1, len(self.free))
        e2 = e.reshape(-1) + J2 @ (seg.g_lin - x)
        seg.Lam += J2.T @ J2
        seg.eta -= J2.T @ e2
        seg.f += float(e2 @ e2)

    def _summary_factor(self, seg: _Segment) -> gtsam.LinearContainerFactor:
        hf = gtsam.HessianFactor(seg.key, seg.Lam, seg.eta, seg.f)
        lin = gtsam.Values()
        lin.insert(seg.key, seg.g_lin)
        return gtsam.LinearContainerFactor(hf, lin)

    def _identifiable(self) -> bool:
        info = sum(s.Lam for s in self.segments if s.Lam is not None)
        prior = self.config.prior_information()
        if prior is not None:
            info = info + prior
        D = self.model.tolerances[self.free]
        # start when every direction is known at least as well as the tolerances say (the
        # WEAK threshold of identifiability): earlier, iSAM2's Cholesky would meet a
        # nearly indeterminate system
        ev = np.linalg.eigvalsh(info * np.outer(D, D))
        return bool(ev[0] >= WEAK**2 - 1e-10 * ev[-1])  # eigvalsh is exact to ~eps * ev[-1]

    # ----------------------------------------------------------------------------
    def _start(self) -> None:
        """Initialise iSAM2 once the collected poses identify g: Gauss-Newton on them."""
        self.isam = gtsam.ISAM2(gtsam.ISAM2Params())
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for seg in self.segments:  # summaries first: their factor indices are the first ones
            graph.add(self._summary_factor(seg))
        parts = self.config._prior_parts()
        for j, seg in enumerate(self.segments):
            values.insert(seg.key, self._x0)
            if j == 0 and parts is not None:
                graph.add(factors.prior_factor(seg.key, *parts))
            if j > 0:
                graph.add(
                    factors.random_walk_factor(
                        self.segments[j - 1].key, seg.key, np.diag(self.drift**2)
                    )
                )
        new = self.isam.update(graph, values).getNewFactorsIndices()
        for seg, index in zip(self.segments, new, strict=False):
            seg.factor_index = index
        self._settle(max_passes=50, tol=1e-3)

    def _swap(self, seg: _Segment) -> None:
        """Replace the segment's summary factor in iSAM2."""
        graph = gtsam.NonlinearFactorGraph()
        graph.add(self._summary_factor(seg))
        remove = [] if seg.factor_index is None else [seg.factor_index]
        res = self.isam.update(graph, gtsam.Values(), remove)
        seg.factor_index = res.getNewFactorsIndices()[0]

    def _current(self) -> dict[int, np.ndarray]:
        est = self.isam.calculateEstimate()
        return {s.key: est.atVector(s.key) for s in self.segments}

    def _moved(self, seg: _Segment, x: np.ndarray) -> float:
        """Distance of x from the summary's linearisation point, in predicted std per free
        parameter (the Mahalanobis distance over sqrt(n)). Adding poses moves the estimate by
        about sqrt(added / K) of this, so re-linearising at 1 happens each time K doubles."""
        d = x - seg.g_lin
        return float(np.sqrt(max(d @ seg.Lam @ d, 0.0) / len(d)))

    def _settle(self, max_passes: int = 1, tol: float | None = None) -> None:
        """Re-linearise the segments that moved more than ``tol`` (default: the threshold)
        predicted std from their summaries' linearisation points."""
        tol = self.relinearize if tol is None else tol
        for _ in range(max_passes):
            est = self._current()
            moved = [s for s in self.segments if self._moved(s, est[s.key]) > tol]
            if not moved:
                break
            for seg in moved:
                self._summarise(seg, est[seg.key])
                self._swap(seg)
                self.relinearizations += 1

    def update(
        self, q: np.ndarray, pose_ids: Sequence | None = None, t: Sequence | None = None
    ) -> dict:
        """Add one pose (q of shape (n_q,)) or a few (k, n_q); returns the new state."""
        q = np.atleast_2d(np.asarray(q, float))
        if q.shape[1] != self.model.n_q or not np.all(np.isfinite(q)):
            raise ValueError(f"readings must be finite, of shape (k, {self.model.n_q})")
        start = len(self.q)
        ids = (
            [str(start + i) for i in range(len(q))]
            if pose_ids is None
            else [str(p) for p in pose_ids]
        )
        tt = np.full(len(q), np.nan) if t is None else np.atleast_1d(np.asarray(t, float))
        self.t.extend(tt.tolist())
        self._append(q)
        self.ids += ids
        groups = self._assign(start, len(q))
        current = self._current() if self.isam is not None else {}
        try:
            lin = {}
            for j, rows in groups.items():
                x = current.get(self.segments[j].key, self._x0)
                lin[j] = (x, *self._linearise(rows, x))
        except CalibrationError as exc:  # the poses are not kept
            self._n = start
            del self.ids[start:], self.t[start:]
            for seg in self.segments:
                seg.rows = [r for r in seg.rows if r < start]
            raise CalibrationError(f"pose(s) {', '.join(ids)} not added: {exc}") from None
        for j, (x, e, J) in lin.items():
            self._add_to_summary(self.segments[j], e, J, x)
        if self.isam is None:
            if self._identifiable():
                self._start()
        else:
            for j in groups:
                self._swap(self.segments[j])
            self._settle()
        return self._record(ids[-1], None if np.isnan(tt[-1]) else tt[-1])

    def _new_segment(self) -> None:
        j = len(self.segments)
        start = self._current()[self.segments[-1].key] if self.isam is not None else None
        self.segments.append(_Segment(self._key(j)))
        if self.isam is not None:  # a new variable, linked to the previous one by the random walk
            prev = self.segments[j - 1]
            graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            values.insert(self.segments[j].key, start)
            graph.add(
                factors.random_walk_factor(prev.key, self.segments[j].key, np.diag(self.drift**2))
            )
            self.isam.update(graph, values)

    def _record(self, pose: str, t) -> dict:
        est, std = self.estimate_free, None
        if self.isam is not None:
            std = np.sqrt(np.diag(self.covariance()))
        row = dict(
            n=len(self.q),
            pose=pose,
            t=None if t is None else float(t),
            segment=len(self.segments) - 1,
            estimate=est.tolist(),
            std=None if std is None else std.tolist(),
        )
        self.history.append(row)
        return row

    def replay(
        self, q: np.ndarray, pose_ids: Sequence | None = None, t: Sequence | None = None
    ) -> OnlineCalibrator:
        """One update per pose, in order (a recorded stream)."""
        q = np.asarray(q, float)
        for i in range(len(q)):
            self.update(
                q[i], None if pose_ids is None else [pose_ids[i]], None if t is None else [t[i]]
            )
        return self

    # ----------------------------------------------------------------------------
    @property
    def estimate_free(self) -> np.ndarray:
        """Current estimate of the free parameters (latest segment)."""
        if self.isam is None:
            return self._x0.copy()
        return self._current()[self.segments[-1].key]

    @property
    def estimate(self) -> np.ndarray:
        return self._g(self.estimate_free)

    def covariance(self, segment: int = -1) -> np.ndarray:
        """Marginal covariance of a segment's free parameters (iSAM2)."""
        if self.isam is None:
            raise CalibrationError("not identifiable yet: more poses (or a prior) are needed")
        return self.isam.marginalCovariance(self.segments[segment].key)

    def finalize(self, max_passes: int = 50) -> CalibrationResult:
        """Re-linearise every segment until converged and return the estimate of the latest
        segment with its marginal covariance (without drift: the batch estimate), and the
        residuals of all poses, each at its own segment's estimate."""
        if self.isam is None:
            raise CalibrationError(
                f"{len(self.q)} poses do not identify the free parameters; fix some or give a prior"
            )
        self._settle(max_passes=max_passes, tol=1e-9)
        est = self._current()
        x = est[self.segments[-1].key]
        # residuals of every pose at its own segment's estimate; the random-walk links add
        # n_free equations per link, so the dof are those of one g: K r (+ prior) - n_free
        e = np.empty((len(self.q), self.model.n_q))
        for seg in self.segments:
            e[seg.rows] = self._linearise(np.array(seg.rows), est[seg.key])[0]
        dof = len(self.q) * self.model.redundancy - len(self.free)
        parts = self.config._prior_parts()
        prior_chi2 = 0.0
        if parts is not None:
            pos, mean, cov = parts
            d = est[self.segments[0].key][pos] - mean
            prior_chi2, dof = float(d @ np.linalg.solve(cov, d)), dof + len(pos)
        for a, b in zip(self.segments, self.segments[1:], strict=False):
            step = est[b.key] - est[a.key]
            prior_chi2 += float(np.sum((step / self.drift) ** 2))
        return CalibrationResult(
            model=self.model,
            g=self._g(x),
            free=self.free,
            information=np.linalg.inv(self.covariance()),
            residuals=e,
            dof=dof,
            iterations=self.relinearizations,
            converged=True,
            form=self.config.form,
            method="online (iSAM2)"
            + (f", {len(self.segments)} drift segments" if self.drift is not None else ""),
            pose_ids=np.array(self.ids),
            prior=None if self.config.prior is None else self.config.prior.label,
            prior_chi2=prior_chi2,
            options=dict(
                relinearize=self.relinearize,
                drift=None if self.drift is None else self.drift.tolist(),
                segment_poses=self.segment_poses,
                segment_seconds=self.segment_seconds,
                Sigma_as=self.config.Sigma_as.tolist(),
                segments=len(self.segments),
            ),
            history=self.history,
            q=self.q.copy(),
        )
