"""Inverse (eq. 3-9) and forward (eq. 11-14) coordinate transforms, vectorised over poses.

Arrays over poses have the pose axis first: (K, n) for vectors, (K, rows, cols) for
Jacobians. Every pose's Newton iteration runs at once in batched linear algebra (``linalg``).

Loop closure is a hard constraint wherever the paper's weight M_c would be infinite: the
Newton steps solve the linearised constrained least-squares problem by the null-space
method (QR of the constraint Jacobian), never normal equations with huge weights.

Forward-transform forms:
    ``paper``  eq. 12 as written: q_a exact, sensors weighted by M_s = Sigma_s^-1, loop
               closure held exactly (or weighted by a finite M_c when one is given).
    ``ml``     actuator readings noisy too: fit (p, q_c, q_a') to all readings weighted by
               Sigma_as^-1 with f_c(p, q_a', q_c) = 0 held; the profile likelihood.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from redcal.estimation import FORMS
from redcal.estimation.errors import InputError
from redcal.estimation.linalg import (
    ConstrainedFactorisation,
    factorise,
    left,
    lstsq,
    solve,
    whitener,
)
from redcal.estimation.mechanism import Mechanism


def reading_covariance(model: Mechanism, sigma_a: float, sigma_s: float) -> np.ndarray:
    """Sigma_as for independent readings: sigma_a on each actuator, sigma_s on each sensor."""
    for name, s in (("sigma_a", sigma_a), ("sigma_s", sigma_s)):
        if not np.isfinite(s) or s <= 0:
            raise InputError(f"{name} must be a positive number, got {s}")
    return np.diag([sigma_a**2] * model.n_a + [sigma_s**2] * model.n_s)


# Newton iterations -------------------------------------------------------------------
@dataclass
class Solution:
    """One batched Newton solve: the state x (K, n), per-pose convergence and iterations,
    and the model blocks and the step's factorisation at each pose's last linearisation."""

    x: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    blocks: dict
    factorisation: ConstrainedFactorisation


ETOL = 1e-12  # relative error left after the last step, estimated from the convergence rate


def _take(a: np.ndarray | None, rows: np.ndarray | None) -> np.ndarray | None:
    """The poses ``rows`` of a per-pose array (all of them for None); a shared g stays."""
    return a if rows is None or a is None or a.ndim < 2 else a[rows]


def _put(store: dict, rows: np.ndarray, new: dict) -> None:
    for k, v in new.items():
        if not store[k].flags.writeable:  # a broadcast constant block
            store[k] = store[k].copy()
        store[k][rows] = v


def _newton(linearise, x0: np.ndarray, max_iter: int, xtol: float) -> Solution:
    """Gauss-Newton on all poses at once. ``linearise(x, rows)`` returns (c, C, r, J, blocks)
    at the states x of the poses ``rows`` (None: all poses).

    A pose has converged when its step is below ``xtol`` (relative), or when the error left
    after it, estimated as step * (step / previous step), is below ETOL: with the fast
    convergence of these small-residual problems that saves the last, confirming step.
    Each iteration works on the poses still moving only; a pose whose system is singular
    or whose step is not finite stops there, not converged."""
    x = np.array(x0, float)
    K = x.shape[0]
    iterations = np.zeros(K, int)
    done = np.zeros(K, bool)
    previous = np.zeros(K)  # each pose's last step (> 0 for every pose still moving)
    rows = np.arange(K)  # the poses still moving
    blocks = fac = None
    for it in range(max_iter):
        sel = None if len(rows) == K else rows
        xs = x if sel is None else x[rows]
        c, C, r, J, b = linearise(xs, sel)
        f = factorise(C, J)
        dx, ok = f.solve(None if c is None else c[..., None], None if r is None else r[..., None])
        dx = dx[..., 0]
        ok &= np.isfinite(dx).all(axis=1)
        if not ok.all():
            dx[~ok] = 0.0
        step = (np.abs(dx) / (1.0 + np.abs(xs))).max(axis=1, initial=0.0)
        left_after = step if it == 0 else step * np.minimum(1.0, step / previous[rows])
        small = (step <= xtol) | (left_after <= ETOL)
        if sel is None:
            blocks, fac = b, f
            x += dx
        else:
            _put(blocks, rows, b)
            fac.put(rows, f)
            x[rows] += dx
        previous[rows] = step
        iterations[rows] += 1
        done[rows[small & ok]] = True
        rows = rows[~small & ok]
        if not len(rows):
            break
    # blocks are those of each pose's last linearisation, one converged step away from x;
    # whether the loop closure holds at x is checked by the callers that evaluate there
    converged = done & np.isfinite(x).all(axis=1)
    return Solution(x, converged, iterations, blocks, fac)


def _as2d(v: np.ndarray, n: int, K: int | None = None) -> np.ndarray:
    v = np.asarray(v, float)
    if n == 0:
        return np.zeros((K if K is not None else len(v), 0))
    if v.ndim == 1 and K is not None and v.size == n:
        v = np.broadcast_to(v, (K, n))
    return v.reshape(-1, n)


# inverse transform (eq. 3-9) ---------------------------------------------------------
@dataclass
class Inverse:
    """q_a = f_c^-(p, g) (eq. 3) with q_c, and, when asked, A_c^- and L_c^- (eq. 7-9)."""

    q_a: np.ndarray
    q_c: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    blocks: dict
    A_c_minus: np.ndarray | None = None
    L_c_minus: np.ndarray | None = None


def inverse(
    model: Mechanism,
    p: np.ndarray,
    g: np.ndarray,
    q_a0: np.ndarray | None = None,
    q_c0: np.ndarray | None = None,
    M_c: np.ndarray | None = None,
    jacobians: bool = False,
    max_iter: int = 50,
    xtol: float = 1e-9,
) -> Inverse:
    """Inverse transform: min_{q_a, q_c} f_c^T M_c f_c (eq. 4) by Newton (eq. 6).

    ``p`` (K, n_p); starts from ``q_a0``/``q_c0`` (default: middle of the actuator
    ranges and the model's nominal q_c0). M_c defaults to identity (it does not matter
    where the pose is reachable, as the loop closure then holds exactly).
    """
    p = _as2d(p, model.n_p)
    K = p.shape[0]
    g = np.asarray(g, float)
    q_a0 = model.actuator_ranges.mean(axis=1) if q_a0 is None else q_a0
    q_c0 = model.q_c0 if q_c0 is None else q_c0
    x0 = np.hstack([_as2d(q_a0, model.n_a, K), _as2d(q_c0, model.n_c, K)])
    W_c = np.eye(model.n_fc) if M_c is None else np.linalg.cholesky(M_c).T
    n_a = model.n_a

    def linearise(x, rows):
        b = model.evaluate(_take(p, rows), x[:, :n_a], x[:, n_a:], _take(g, rows))
        B = np.concatenate([b["B_a"], b["B_c"]], axis=2)
        return None, None, b["f_c"] @ W_c.T, left(W_c, B), b

    sol = _newton(linearise, x0, max_iter, xtol)
    out = Inverse(sol.x[:, :n_a], sol.x[:, n_a:], sol.converged, sol.iterations, sol.blocks)
    if jacobians:
        # blocks of the last Newton step (converged: the step taken after them is below
        # xtol, so their error is second order in it)
        b = dict(sol.blocks, **model.evaluate_param(p, out.q_a, out.q_c, g))
        out.A_c_minus, out.L_c_minus, ok = inverse_jacobians(model, b, W_c)
        out.blocks = b
        out.converged &= ok
    return out


def inverse_jacobians(
    model: Mechanism, b: dict, W_c: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A_c^- = dq_a/dp and L_c^- = dq_a/dg of the inverse transform (eq. 7-9), solved as the
    least-squares problem behind eq. 9 (no normal equations), from the blocks at a solution."""
    WB = np.concatenate([b["B_a"], b["B_c"]], axis=2)
    rhs = -np.concatenate([b["A_c"], b["L_c"]], axis=2)
    if W_c is not None:
        WB, rhs = left(W_c, WB), left(W_c, rhs)
    # a square system (as many loop closures as joints) has the exact solution
    d, ok = (solve if WB.shape[1] == WB.shape[2] else lstsq)(WB, rhs)
    return d[:, : model.n_a, : model.n_p], d[:, : model.n_a, model.n_p :], ok


# forward transform (eq. 11-14) -------------------------------------------------------
@dataclass
class Forward:
    """p = f_cs^+(q_a, q_s, g) (eq. 11) with q_c, the fitted actuator values q_a' (``ml``;
    equal to q_a in ``paper``), and, when asked, L^+ = dp/dg (eq. 14)."""

    p: np.ndarray
    q_c: np.ndarray
    q_a: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    x: np.ndarray
    L_plus: np.ndarray | None = None
    param_blocks: dict | None = None  # L_c, L_s at the solution (with jacobians)
    blocks: dict | None = None  # every block of eq. 1-2 at the solution (with jacobians)
    dx_dg: np.ndarray | None = None  # (K, n_x, n_g) sensitivity of the whole state
    g: np.ndarray | None = None  # the geometry it was solved at


def _forward_parts(model, form, q_a, q_s, W, W_s, W_c):
    """State layout, linearisation and parameter sensitivity of one forward form. The
    sensitivity is the pair of constant matrices (E_c, E_r) that give the right-hand sides
    of eq. 14, c_g = E_c [L_c; L_s] and r_g = E_r [L_c; L_s] (None where a side is absent)."""
    n_p, n_c, n_a = model.n_p, model.n_c, model.n_a
    use_s = q_s is not None

    if form == "ml":
        W_a_part, W_s_part = W[:, :n_a], W[:, n_a:]

        def split(x, rows=None):
            return x[:, :n_p], x[:, n_p + n_c :], x[:, n_p : n_p + n_c]

        def linearise(x, g, rows):
            p, qa, qc = split(x)
            b = model.evaluate(p, qa, qc, _take(g, rows))
            C = np.concatenate([b["A_c"], b["B_c"], b["B_a"]], axis=2)
            e = np.concatenate([qa - _take(q_a, rows), b["f_s"] - _take(q_s, rows)], axis=1)
            # W times the residual Jacobian [[0, 0, I], [A_s, 0, 0]] by state (p, q_c, q_a')
            WJ = np.zeros((len(x), model.n_q, n_p + n_c + n_a))
            WJ[:, :, :n_p] = W_s_part @ b["A_s"]
            WJ[:, :, n_p + n_c :] = W_a_part
            return b["f_c"], C, e @ W.T, WJ, b

        # constraints' g-Jacobian L_c; W times the residuals' g-Jacobian [0; L_s]
        sensitivity = (
            np.eye(model.n_fc, model.n_fc + model.n_s),
            np.hstack([np.zeros((model.n_q, model.n_fc)), W_s_part]),
        )

        return split, linearise, sensitivity

    def split(x, rows=None):
        return x[:, :n_p], _take(q_a, rows), x[:, n_p:]

    def linearise(x, g, rows):
        p, qa, qc = split(x, rows)
        b = model.evaluate(p, qa, qc, _take(g, rows))
        C = np.concatenate([b["A_c"], b["B_c"]], axis=2)
        r = J = None
        if use_s:
            r = (b["f_s"] - _take(q_s, rows)) @ W_s.T
            J = np.concatenate([left(W_s, b["A_s"]), np.zeros((len(x), model.n_s, n_c))], axis=2)
        if W_c is None:
            return b["f_c"], C, r, J, b
        rc, Jc = b["f_c"] @ W_c.T, left(W_c, C)
        if r is None:
            return None, None, rc, Jc, b
        return None, None, np.hstack([rc, r]), np.concatenate([Jc, J], axis=1), b

    n_fc, n_s = model.n_fc, model.n_s
    s_rows = np.hstack([np.zeros((n_s, n_fc)), W_s]) if use_s else None
    if W_c is None:
        sensitivity = (np.eye(n_fc, n_fc + n_s), s_rows)
    else:
        c_rows = np.hstack([W_c, np.zeros((n_fc, n_s))])
        sensitivity = (None, c_rows if s_rows is None else np.vstack([c_rows, s_rows]))

    return split, linearise, sensitivity


def start(model: Mechanism, q_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The forward transform's default start (p, q_c) (K, n_p), (K, n_c) at readings q_a.

    The model's ``pose_start`` gives p where it has one. Otherwise the loop closure is
    differentiated at the nominal pose p0 (eq. 5 at q_a0 = f_c^-(p0), nominal geometry):
    d(p, q_c) = -[A_c B_c]^-1 B_a dq_a, a first-order prediction that saves a cold start
    about one Newton iteration (measured: tetra2dof 3-4 -> 3 iterations at 2000 poses;
    the hexapod 5 -> 4, and 38 -> 33 us/pose for Delta_q + H, at K = 1e4). Where p0 is
    not reachable or [A_c B_c] is not square and regular, p0 and q_c0 for every pose."""
    K = len(q_a)
    q_c0 = np.broadcast_to(model.q_c0, (K, model.n_c))
    if model.pose_start is not None:
        return np.broadcast_to(model.pose_start(q_a), (K, model.n_p)), q_c0
    if model._start is None:
        model._start = _start_map(model)
    if not model._start:
        return np.broadcast_to(model.p0, (K, model.n_p)), q_c0
    q_a0, x_0, M = model._start
    x = x_0 + (q_a - q_a0) @ M.T
    return x[:, : model.n_p], x[:, model.n_p :]


def _start_map(model: Mechanism) -> tuple:
    """(q_a0, (p0, q_c at p0), -[A_c B_c]^-1 B_a) for ``start``, or () where it does not exist."""
    n_x = model.n_p + model.n_c
    if model.n_fc != n_x or model.n_a == 0:
        return ()
    p0 = np.asarray(model.p0, float)[None]
    inv = inverse(model, p0, model.nominal)
    if not inv.converged[0]:
        return ()
    b = model.evaluate(p0, inv.q_a, inv.q_c, model.nominal)
    scale = 1.0 + max(np.abs(p0).max(), np.abs(inv.q_a).max(initial=0.0))
    if np.abs(b["f_c"]).max() > 1e-8 * scale:  # p0 is not reached: no closed loop to expand
        return ()
    M, ok = solve(np.concatenate([b["A_c"], b["B_c"]], axis=2), -b["B_a"])
    if not ok[0]:
        return ()
    return inv.q_a[0], np.concatenate([p0[0], inv.q_c[0]]), M[0]


def forward(
    model: Mechanism,
    q_a: np.ndarray,
    q_s: np.ndarray | None,
    g: np.ndarray,
    Sigma_as: np.ndarray | None = None,
    form: str = "ml",
    M_c: np.ndarray | None = None,
    x0: np.ndarray | None = None,
    jacobians: bool = False,
    max_iter: int = 50,
    xtol: float = 1e-9,
) -> Forward:
    """Forward transform (eq. 11-13) in form ``ml`` or ``paper``; see the module docstring.

    With ``q_s=None`` this is the plain forward kinematics from q_a (loop closure only).
    ``x0`` warm-starts the state (as returned in ``Forward.x``); the default start is
    ``start``'s prediction from the nominal pose p0.
    """
    if form not in FORMS:
        raise InputError(f"unknown form {form!r}; choose one of {', '.join(FORMS)}")
    q_a = _as2d(q_a, model.n_a)
    g = np.asarray(g, float)
    if q_s is not None:
        q_s = _as2d(q_s, model.n_s)
    if form == "ml" and q_s is None:
        form = "paper"  # no readings to weigh: plain kinematics
    W = W_s = W_c = None
    if q_s is not None:
        if Sigma_as is None:
            raise InputError("the forward transform with sensor readings needs Sigma_as")
        W = whitener(Sigma_as, "Sigma_as")
        W_s = whitener(np.asarray(Sigma_as)[model.n_a :, model.n_a :], "Sigma_s")
    if M_c is not None and form == "paper":
        W_c = np.linalg.cholesky(np.asarray(M_c, float)).T
    split, linearise, sensitivity = _forward_parts(model, form, q_a, q_s, W, W_s, W_c)
    if x0 is None:
        x0 = np.hstack([*start(model, q_a)] + ([q_a] if form == "ml" else []))
    sol = _newton(lambda x, rows: linearise(x, g, rows), x0, max_iter, xtol)
    p, qa, qc = split(sol.x)
    out = Forward(p, qc, np.array(qa), sol.converged, sol.iterations, sol.x, g=g)
    if jacobians:
        # eq. 14: differentiate the (constrained) fit by g, with the Jacobians of the last
        # Newton step (the step taken after them is below xtol)
        out.blocks = model.evaluate_all(p, qa, qc, g)
        bp = {k: out.blocks[k] for k in ("L_c", "L_s")}
        # dx/dg = G [L_c; L_s]: G solved for the few columns of (E_c, E_r) (as many as
        # constraints plus sensors), not for one right-hand side per parameter
        E = [None if e is None else np.broadcast_to(e, (len(p), *e.shape)) for e in sensitivity]
        G, ok = sol.factorisation.solve(*E)
        dx = G @ np.concatenate([bp["L_c"], bp["L_s"]], axis=1)
        out.L_plus = dx[:, : model.n_p, :]
        out.param_blocks = bp
        out.dx_dg = dx
        out.converged &= ok
    return out


def kinematics(model: Mechanism, q_a: np.ndarray, g: np.ndarray, **kw) -> Forward:
    """Forward kinematics: the pose reached at actuator settings q_a (loop closure alone)."""
    return forward(model, q_a, None, g, form="paper", **kw)
