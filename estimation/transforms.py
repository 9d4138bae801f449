"""Inverse (eq. 3-9) and forward (eq. 11-14) coordinate transforms, vectorised over poses.

Arrays over poses have the pose axis first: (K, n) for vectors, (K, rows, cols) for
Jacobians. Every pose's Newton iteration runs at once in batched linear algebra.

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
from redcal.estimation.mechanism import Mechanism


# batched linear algebra ------------------------------------------------------------
def lstsq(A: np.ndarray, b: np.ndarray, rcond: float = 1e-13) -> tuple[np.ndarray, np.ndarray]:
    """Batched min ||A x - b|| by Householder QR (LAPACK, one call for all poses), then
    Q^T b and a back substitution vectorised over the pose axis.

    A (K, m, n) with m >= n, b (K, m, k) -> x (K, n, k) and a mask of the poses whose A
    has full column rank (the others get x = 0). The loop runs over columns, not poses.
    """
    K, m, n = A.shape
    ok = np.all(np.isfinite(A), axis=(1, 2)) & np.all(np.isfinite(b), axis=(1, 2))
    if n == 0:
        return np.zeros((K, 0, b.shape[-1])), ok
    Q, R = np.linalg.qr(np.where(ok[:, None, None], A, 0.0))
    diag = np.diagonal(R, axis1=1, axis2=2)
    scale = np.abs(diag).max(axis=1, initial=0.0)
    ok &= np.all(np.abs(diag) > rcond * np.maximum(scale, 1e-300)[:, None], axis=1)
    y = Q.mT @ np.where(ok[:, None, None], b, 0.0)
    d = np.where(ok[:, None], diag, 1.0)
    x = np.empty((K, n, b.shape[-1]))
    for j in range(n - 1, -1, -1):
        acc = y[:, j] - np.einsum("ki,kij->kj", R[:, j, j + 1 : n], x[:, j + 1 : n])
        x[:, j] = acc / d[:, j, None]
    x[~ok] = 0.0
    return x, ok


def _solve(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched square solve (LU); singular or non-finite poses get x = 0 and ok = False.

    With more right-hand sides than unknowns the LU inverse times b is used: numpy's
    stacked solve costs about 8x more there (measured: 6 x 6 with 51 right-hand sides on
    4096 poses, 49 ms against 6 ms), for the same accuracy at regular poses."""
    ok = np.all(np.isfinite(A), axis=(1, 2))
    many = b.shape[-1] > A.shape[-1]
    if ok.all():
        try:
            return (np.linalg.inv(A) @ b if many else np.linalg.solve(A, b)), ok
        except np.linalg.LinAlgError:
            pass
    ok &= np.abs(np.linalg.det(np.where(ok[:, None, None], A, 0.0))) > 0
    A = np.where(ok[:, None, None], A, np.eye(A.shape[-1]))
    b = np.where(ok[:, None, None], b, 0.0)
    x = np.linalg.inv(A) @ b if many else np.linalg.solve(A, b)
    x[~ok] = 0.0
    return x, ok


def constrained_lstsq(
    c: np.ndarray | None, C: np.ndarray | None, r: np.ndarray | None, J: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """Batched  min ||r + J dx||  subject to  c + C dx = 0.

    c (K, m_c, k), C (K, m_c, n), r (K, m_r, k), J (K, m_r, n); either pair may be None.
    The constraints are eliminated, not weighted: the leading m_c unknowns depend on the
    others through C = [C_d | C_i] (C_d square, regular at a non-singular pose), and the
    remaining least-squares problem in the independent unknowns is solved by QR.
    Returns dx (K, n, k) and a mask of poses whose linear systems were regular.
    """
    if C is None or C.shape[1] == 0:
        return lstsq(J, -r)
    K, m_c, n = C.shape
    if m_c > n:
        raise ValueError(f"{m_c} constraints on {n} unknowns")
    k = c.shape[-1]
    # dx_d = a + B dx_i  with  a = -C_d^-1 c,  B = -C_d^-1 C_i   (one LU for both)
    ab, ok = _solve(C[:, :, :m_c], -np.concatenate([c, C[:, :, m_c:]], axis=2))
    a, B = ab[:, :, :k], ab[:, :, k:]
    if n == m_c or J is None:
        return a, ok
    J_d, J_i = J[:, :, :m_c], J[:, :, m_c:]
    dx_i, ok_i = lstsq(J_d @ B + J_i, -(r + J_d @ a))
    return np.concatenate([a + B @ dx_i, dx_i], axis=1), ok & ok_i


def left(W: np.ndarray, A: np.ndarray) -> np.ndarray:
    """W @ A_k for every pose: W (m, r), A (K, r, n) -> (K, m, n) (broadcast matmul: measured
    3x faster than one tensordot with its transposes at K = 4000, (10, 65) blocks)."""
    return W @ A


_WHITENERS: dict[bytes, np.ndarray] = {}  # the few reading covariances of a process


def whitener(Sigma: np.ndarray, what: str = "covariance") -> np.ndarray:
    """W with W^T W = Sigma^-1 (W = L^-1 for Sigma = L L^T); clear error if not SPD.
    Cached by value: the single-pose path (online updates) asks for the same one often."""
    Sigma = np.asarray(Sigma, float)
    key = Sigma.tobytes() + repr(Sigma.shape).encode()
    if key not in _WHITENERS:
        if len(_WHITENERS) > 64:
            _WHITENERS.clear()
        _WHITENERS[key] = _whitener(Sigma, what)
    return _WHITENERS[key].copy()


def _whitener(Sigma: np.ndarray, what: str) -> np.ndarray:
    if Sigma.ndim != 2 or Sigma.shape[0] != Sigma.shape[1]:
        raise ValueError(f"{what} must be a square matrix, got shape {Sigma.shape}")
    if not np.all(np.isfinite(Sigma)) or not np.allclose(Sigma, Sigma.T, rtol=1e-10, atol=0):
        raise ValueError(f"{what} must be finite and symmetric")
    try:
        L = np.linalg.cholesky(Sigma)
    except np.linalg.LinAlgError:
        raise ValueError(f"{what} is not positive definite (singular or negative)") from None
    return np.linalg.inv(L)


def reading_covariance(model: Mechanism, sigma_a: float, sigma_s: float) -> np.ndarray:
    """Sigma_as for independent readings: sigma_a on each actuator, sigma_s on each sensor."""
    for name, s in (("sigma_a", sigma_a), ("sigma_s", sigma_s)):
        if not np.isfinite(s) or s <= 0:
            raise ValueError(f"{name} must be a positive number, got {s}")
    return np.diag([sigma_a**2] * model.n_a + [sigma_s**2] * model.n_s)


# Newton iterations -------------------------------------------------------------------
@dataclass
class Solution:
    """One batched Newton solve: the state x (K, n), per-pose convergence and iterations,
    and the model blocks at the last linearisation point."""

    x: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    blocks: dict
    C: np.ndarray | None = None
    J: np.ndarray | None = None


ETOL = 1e-12  # relative error left after the last step, estimated from the convergence rate


def _newton(linearise, x0: np.ndarray, max_iter: int, xtol: float) -> Solution:
    """Gauss-Newton on all poses at once. ``linearise(x)`` returns (c, C, r, J, blocks).

    A pose has converged when its step is below ``xtol`` (relative), or when the error left
    after it, estimated as step * (step / previous step), is below ETOL: with the fast
    convergence of these small-residual problems that saves the last, confirming step."""
    x = np.array(x0, float)
    K = x.shape[0]
    iterations = np.zeros(K, int)
    done = np.zeros(K, bool)
    ok = np.ones(K, bool)
    previous = np.full(K, np.inf)
    for _ in range(max_iter):
        c, C, r, J, blocks = linearise(x)
        dx, regular = constrained_lstsq(
            None if c is None else c[..., None], C, None if r is None else r[..., None], J
        )
        dx = dx[..., 0]
        ok = regular & np.all(np.isfinite(dx), axis=1)
        dx[~ok] = 0.0
        step = np.max(np.abs(dx) / (1.0 + np.abs(x)), axis=1, initial=0.0)
        known = np.isfinite(previous) & (previous > 0)
        rate = np.divide(step, previous, out=np.ones_like(step), where=known)
        small = (step <= xtol) | (step * np.minimum(1.0, rate) <= ETOL)
        previous = np.where(done, previous, step)
        iterations += ~done
        x = x + np.where(done[:, None], 0.0, dx)
        done |= small & ok
        if done.all():
            break
    # blocks are those of the last linearisation, one converged step away from x; whether
    # the loop closure holds at x is checked by the callers that evaluate the model there
    converged = done & np.all(np.isfinite(x), axis=1)
    return Solution(x, converged, iterations, blocks, C, J)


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
    q_a0 = model.actuator_ranges.mean(axis=1) if q_a0 is None else q_a0
    q_c0 = model.q_c0 if q_c0 is None else q_c0
    x0 = np.hstack([_as2d(q_a0, model.n_a, K), _as2d(q_c0, model.n_c, K)])
    W_c = np.eye(model.n_fc) if M_c is None else np.linalg.cholesky(M_c).T
    n_a = model.n_a

    def linearise(x):
        b = model.evaluate(p, x[:, :n_a], x[:, n_a:], g)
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
    W_c = np.eye(model.n_fc) if W_c is None else W_c
    WB = left(W_c, np.concatenate([b["B_a"], b["B_c"]], axis=2))
    rhs = -left(W_c, np.concatenate([b["A_c"], b["L_c"]], axis=2))
    # a square system (as many loop closures as joints) has the exact solution
    d, ok = (_solve if WB.shape[1] == WB.shape[2] else lstsq)(WB, rhs)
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
    dx_dg: np.ndarray | None = None  # (K, n_x, n_g) sensitivity of the whole state
    g: np.ndarray | None = None  # the geometry it was solved at


def _forward_parts(model, form, q_a, q_s, W, W_s, W_c):
    """State layout, linearisation and parameter sensitivity of one forward form."""
    n_p, n_c, n_a = model.n_p, model.n_c, model.n_a
    K = q_a.shape[0]
    use_s = q_s is not None

    if form == "ml":

        def split(x):
            return x[:, :n_p], x[:, n_p + n_c :], x[:, n_p : n_p + n_c]

        def linearise(x, g):
            p, qa, qc = split(x)
            b = model.evaluate(p, qa, qc, g)
            C = np.concatenate([b["A_c"], b["B_c"], b["B_a"]], axis=2)
            e = np.hstack([qa - q_a, b["f_s"] - q_s])
            Jx = np.zeros((K, model.n_q, n_p + n_c + n_a))
            Jx[:, :n_a, n_p + n_c :] = np.eye(n_a)
            Jx[:, n_a:, :n_p] = b["A_s"]
            return b["f_c"], C, e @ W.T, left(W, Jx), b

        def sensitivity(bp):
            r_g = np.concatenate([np.zeros((K, n_a, bp["L_s"].shape[2])), bp["L_s"]], axis=1)
            return bp["L_c"], left(W, r_g)

        return split, linearise, sensitivity

    def split(x):
        return x[:, :n_p], q_a, x[:, n_p:]

    def linearise(x, g):
        p, qa, qc = split(x)
        b = model.evaluate(p, qa, qc, g)
        C = np.concatenate([b["A_c"], b["B_c"]], axis=2)
        r = J = None
        if use_s:
            r = (b["f_s"] - q_s) @ W_s.T
            J = np.concatenate([left(W_s, b["A_s"]), np.zeros((K, model.n_s, n_c))], axis=2)
        if W_c is None:
            return b["f_c"], C, r, J, b
        rc, Jc = b["f_c"] @ W_c.T, left(W_c, C)
        if r is None:
            return None, None, rc, Jc, b
        return None, None, np.hstack([rc, r]), np.concatenate([Jc, J], axis=1), b

    def sensitivity(bp):
        if W_c is None:
            return bp["L_c"], left(W_s, bp["L_s"]) if use_s else None
        r_c = left(W_c, bp["L_c"])
        return None, np.concatenate([r_c, left(W_s, bp["L_s"])], axis=1) if use_s else r_c

    return split, linearise, sensitivity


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
    ``x0`` warm-starts the state (as returned in ``Forward.x``); the default start is the
    model's nominal pose p0 and q_c0.
    """
    if form not in FORMS:
        raise ValueError(f"unknown form {form!r}; choose one of {', '.join(FORMS)}")
    q_a = _as2d(q_a, model.n_a)
    K = q_a.shape[0]
    if q_s is not None:
        q_s = _as2d(q_s, model.n_s)
    if form == "ml" and q_s is None:
        form = "paper"  # no readings to weigh: plain kinematics
    W = W_s = W_c = None
    if q_s is not None:
        if Sigma_as is None:
            raise ValueError("the forward transform with sensor readings needs Sigma_as")
        W = whitener(Sigma_as, "Sigma_as")
        W_s = whitener(np.asarray(Sigma_as)[model.n_a :, model.n_a :], "Sigma_s")
    if M_c is not None and form == "paper":
        W_c = np.linalg.cholesky(np.asarray(M_c, float)).T
    split, linearise, sensitivity = _forward_parts(model, form, q_a, q_s, W, W_s, W_c)
    if x0 is None:
        p0 = model.p0 if model.pose_start is None else model.pose_start(q_a)
        parts = [
            np.broadcast_to(p0, (K, model.n_p)),
            np.broadcast_to(model.q_c0, (K, model.n_c)),
        ]
        x0 = np.hstack(parts + ([q_a] if form == "ml" else []))
    sol = _newton(lambda x: linearise(x, g), x0, max_iter, xtol)
    p, qa, qc = split(sol.x)
    out = Forward(p, qc, np.array(qa), sol.converged, sol.iterations, sol.x, g=np.asarray(g, float))
    if jacobians:
        # eq. 14: differentiate the (constrained) fit by g, with the Jacobians of the last
        # Newton step (the step taken after them is below xtol)
        C, J = sol.C, sol.J
        bp = model.evaluate_param(p, qa, qc, g)
        c_g, r_g = sensitivity(bp)
        dx, ok = constrained_lstsq(c_g, C if c_g is not None else None, r_g, J)
        out.L_plus = dx[:, : model.n_p, :]
        out.param_blocks = bp
        out.dx_dg = dx
        out.converged &= ok
    return out


def kinematics(model: Mechanism, q_a: np.ndarray, g: np.ndarray, **kw) -> Forward:
    """Forward kinematics: the pose reached at actuator settings q_a (loop closure alone)."""
    return forward(model, q_a, None, g, form="paper", **kw)
