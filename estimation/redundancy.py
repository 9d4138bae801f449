"""The forward-inverse composition h (eq. 15), the discrepancy Delta_q (eq. 16) and the
redundancy matrix H = A^- L^+ + L^- (eq. 20), for all poses at once.

Arrays over poses have the pose axis first: Delta_q (K, n_q), H (K, n_q, n_g), with the
reading order q = (q_a, q_s) and the full parameter vector g of the model.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np
from redcal.estimation import kernel as compiled_kernel
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.transforms import Forward, forward, inverse, inverse_jacobians


@dataclass
class Redundancy:
    """Delta_q_k(g) and H_k for every pose, with the fitted poses and their convergence.

    The forward transform's result ``fwd`` (the fitted poses p, q_c, q_a' and the warm
    start's state and sensitivity) is built when first asked for: a one-pose call (an online
    linearisation) reads only Delta_q, H and the flags."""

    delta_q: np.ndarray  # (K, n_q), eq. 16
    H: np.ndarray | None  # (K, n_q, n_g), eq. 20 (None when not asked for)
    h: np.ndarray  # (K, n_q), eq. 15
    converged: np.ndarray  # (K,) both transforms converged
    _fwd: Forward | Callable[[], Forward]

    @property
    def fwd(self) -> Forward:
        if not isinstance(self._fwd, Forward):
            self._fwd = self._fwd()
        return self._fwd

    @property
    def p(self) -> np.ndarray:
        """(K, n_p), the forward transform's pose."""
        return self.fwd.p

    @property
    def q_c(self) -> np.ndarray:
        return self.fwd.q_c

    @property
    def q_a_fit(self) -> np.ndarray:
        """q_a' of the ml form (= q_a in the paper form)."""
        return self.fwd.q_a

    @property
    def failed(self) -> np.ndarray:
        """Indices of the poses whose transforms did not converge."""
        return np.flatnonzero(~self.converged)


def _slice(red: Redundancy, sl: slice) -> Redundancy:
    """The poses ``sl`` of a result (enough of it to warm-start the Newton iterations)."""
    f = red.fwd
    fwd = Forward(
        f.p[sl],
        f.q_c[sl],
        f.q_a[sl],
        f.converged[sl],
        f.iterations[sl],
        f.x[sl],
        dx_dg=None if f.dx_dg is None else f.dx_dg[sl],
        g=None if f.g is None else (f.g[sl] if f.g.ndim == 2 else f.g),
    )
    return Redundancy(red.delta_q[sl], None, red.h[sl], red.converged[sl], fwd)


def _predicted_start(warm: Redundancy | None, g: np.ndarray) -> np.ndarray | None:
    """The previous solution moved along its sensitivity dx/dg to the new g: a first-order
    prediction that saves the calibration loop about one Newton iteration per evaluation."""
    if warm is None:
        return None
    fwd = warm.fwd
    if fwd.dx_dg is None or fwd.g is None:
        return fwd.x
    dg = np.asarray(g, float) - fwd.g
    step = (
        np.einsum("kij,...j->ki", fwd.dx_dg, dg)
        if dg.ndim == 1
        else np.einsum("kij,kj->ki", fwd.dx_dg, dg)
    )
    x0 = fwd.x + step
    return np.where(np.isfinite(x0), x0, fwd.x)


def split_readings(model: Mechanism, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    q = np.asarray(q, float).reshape(-1, model.n_q)
    return q[:, : model.n_a], q[:, model.n_a :]


CHUNK = 4096  # poses per vectorised pass: keeps the working set in cache, cost linear in K


def _concat(parts: list[Redundancy]) -> Redundancy:
    def cat(obj_name: str, name: str):
        objs = [r if obj_name == "" else getattr(r, obj_name) for r in parts]
        first = getattr(objs[0], name)
        return None if first is None else np.concatenate([getattr(o, name) for o in objs])

    fields = ("p", "q_c", "q_a", "converged", "iterations", "x")
    g = parts[0].fwd.g
    if g is not None and g.ndim == 2:
        g = cat("fwd", "g")
    fwd = Forward(*(cat("fwd", f) for f in fields), dx_dg=cat("fwd", "dx_dg"), g=g)
    return Redundancy(*(cat("", n) for n in ("delta_q", "H", "h", "converged")), fwd)


def _compiled(model, q, g, Sigma_as, form, M_c, warm, jacobians) -> Redundancy:
    """``redundancy`` on the compiled kernel: the same start, the same result fields (views
    into the kernel's output buffer; ``fwd`` built when asked for)."""
    res = compiled_kernel.solve(
        model, q, g, Sigma_as, form, M_c, _predicted_start(warm, g), jacobians
    )
    q_a = None if form == "ml" else q[:, : model.n_a].copy()  # the paper form's q_a' = q_a
    return Redundancy(
        res.delta_q, res.H, res.h, res.converged, partial(_forward, model, q_a, g, res)
    )


def _forward(model, q_a, g, res: compiled_kernel.Result) -> Forward:
    """The forward transform's result from the compiled kernel's state x = (p, q_c[, q_a'])
    (``q_a``: the readings' q_a in the paper form, None in the ml form)."""
    n_p, n_pc, x = model.n_p, model.n_p + model.n_c, res.x
    q_a_fit = x[:, n_pc:] if q_a is None else q_a
    dx_dg = res.dx_dg
    L_plus = None if dx_dg is None else dx_dg[:, :n_p]
    return Forward(
        x[:, :n_p],
        x[:, n_p:n_pc],
        q_a_fit,
        res.fwd_converged,
        res.iterations,
        x,
        L_plus,
        dx_dg=dx_dg,
        g=np.asarray(g, float),
    )


def redundancy(
    model: Mechanism,
    q: np.ndarray,
    g: np.ndarray,
    Sigma_as: np.ndarray,
    form: str = "ml",
    M_c: np.ndarray | None = None,
    warm: Redundancy | None = None,
    jacobians: bool = True,
    kernel: str | None = None,
) -> Redundancy:
    """Delta_q = h(q_a, q_s, g) - q (eq. 15-16) and H = A^- L^+ + L^- (eq. 20).

    ``q`` (K, n_q) are the readings (q_a then q_s). ``warm`` is a previous result on the
    same readings, whose poses start the Newton iterations (the calibration loop).
    With ``jacobians=False`` only Delta_q is computed (H is None), at about half the cost.
    ``kernel``: ``auto``, ``compiled`` or ``numpy`` (default: REDCAL_KERNEL, see kernel.py).
    """
    q = np.asarray(q, float).reshape(-1, model.n_q)
    if kernel != "numpy" and compiled_kernel.use_compiled(model, kernel):
        return _compiled(model, q, g, Sigma_as, form, M_c, warm, jacobians)
    if len(q) > CHUNK:
        parts = []
        for i in range(0, len(q), CHUNK):
            sl = slice(i, i + CHUNK)
            w = None if warm is None else _slice(warm, sl)
            parts.append(
                redundancy(
                    model,
                    q[sl],
                    g if np.ndim(g) == 1 else g[sl],
                    Sigma_as,
                    form,
                    M_c,
                    w,
                    jacobians,
                    "numpy",
                )
            )
        return _concat(parts)
    q_a, q_s = split_readings(model, q)
    fwd = forward(
        model,
        q_a,
        q_s,
        g,
        Sigma_as,
        form=form,
        M_c=M_c,
        jacobians=jacobians,
        x0=_predicted_start(warm, g),
    )
    # eq. 15: map the fitted pose back through the inverse transform (eq. 3, 10)
    if M_c is None:
        # loop closure held exactly: the fitted pose is reached with (q_a', q_c), which is
        # then the inverse transform of p (the least squares of eq. 4 have zero residual
        # there); one evaluation at the solution gives f_s and the blocks of eq. 9
        b = fwd.blocks if jacobians else model.evaluate(fwd.p, fwd.q_a, fwd.q_c, g)
        q_a_h = fwd.q_a
        scale = 1.0 + np.abs(fwd.x).max(axis=1)
        converged = fwd.converged & np.all(np.abs(b["f_c"]) <= 1e-8 * scale[:, None], axis=1)
        if jacobians:
            A_c_minus, L_c_minus, ok = inverse_jacobians(model, b)
            converged &= ok
    else:
        inv = inverse(model, fwd.p, g, q_a0=fwd.q_a, q_c0=fwd.q_c, M_c=M_c, jacobians=jacobians)
        b, q_a_h = inv.blocks, inv.q_a
        A_c_minus, L_c_minus = inv.A_c_minus, inv.L_c_minus
        converged = fwd.converged & inv.converged
    h = np.hstack([q_a_h, b["f_s"]])
    if not jacobians:
        return Redundancy(h - q, None, h, converged, fwd)
    A_minus = np.concatenate([A_c_minus, b["A_s"]], axis=1)  # eq. 10
    L_minus = np.concatenate([L_c_minus, b["L_s"]], axis=1)
    H = A_minus @ fwd.L_plus + L_minus  # eq. 20
    converged &= np.all(np.isfinite(H), axis=(1, 2))
    return Redundancy(h - q, H, h, converged, fwd)
