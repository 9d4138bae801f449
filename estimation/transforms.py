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

import functools
from dataclasses import dataclass

import numpy as np
from redcal.estimation import FORMS
from redcal.estimation.errors import InputError
from redcal.estimation.mechanism import Mechanism
from scipy.linalg import lapack


# batched linear algebra ------------------------------------------------------------
def _finite(*arrays: np.ndarray | None) -> np.ndarray:
    """(K,) mask of the poses whose entries are all finite in every (K, ...) array given."""
    arrays = [a for a in arrays if a is not None]
    ok = np.isfinite(arrays[0]).reshape(len(arrays[0]), -1).all(axis=1)
    for a in arrays[1:]:
        ok &= np.isfinite(a).reshape(len(a), -1).all(axis=1)
    return ok


@functools.cache
def _upper(n: int) -> np.ndarray:
    return np.triu(np.ones((n, n)))


# One pose (an online update) calls LAPACK directly: numpy's stacked qr takes 13-15 us
# where dgeqrf + dorgqr take 2-3 (5 x 4, 10 x 7), and a Python loop over the columns of a
# back substitution ~28 us where dtrtrs takes ~1 (7 x 7; measured).
def _qr(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reduced Householder QR of every pose's A (K, m, n), m >= n: Q (K, m, n), R (K, n, n)."""
    if len(A) > 1:
        return np.linalg.qr(A)
    qr, tau, _, _ = lapack.dgeqrf(A[0])
    Q, _, _ = lapack.dorgqr(qr, tau)
    return Q[None], (qr[: A.shape[2]] * _upper(A.shape[2]))[None]


def _back(R: np.ndarray, y: np.ndarray) -> np.ndarray:
    """x = R^-1 y for upper triangular R (K, n, n) with a non-zero diagonal, y (K, n, k)."""
    n = R.shape[1]
    if n == 0:
        return np.zeros((len(R), 0, y.shape[2]))
    if len(R) == 1:
        return lapack.dtrtrs(R[0], y[0])[0][None]
    x = np.empty(y.shape)
    d = np.diagonal(R, axis1=1, axis2=2)
    for j in range(n - 1, -1, -1):  # over columns, vectorised over poses
        acc = y[:, j] - np.einsum("ki,kij->kj", R[:, j, j + 1 : n], x[:, j + 1 : n])
        x[:, j] = acc / d[:, j, None]
    return x


def _inverse(A: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of every pose's square A (LU); singular poses and those not ``ok`` get the
    identity and ok = False."""
    if len(A) == 1 and ok[0]:
        lu, piv, info = lapack.dgetrf(A[0])
        if info == 0:
            A_inv, info = lapack.dgetri(lu, piv)
            if info == 0:
                return A_inv[None], ok
    if ok.all():
        try:
            return np.linalg.inv(A), ok
        except np.linalg.LinAlgError:
            pass
    ok = ok & (np.abs(np.linalg.det(np.where(ok[:, None, None], A, 0.0))) > 0)
    return np.linalg.inv(np.where(ok[:, None, None], A, np.eye(A.shape[-1]))), ok


@dataclass
class Factor:
    """Every pose's factorisation of  min ||r + J dx||  subject to  c + C dx = 0: the
    elimination dx_d = a + B dx_i of the leading m_c unknowns (a = -C_d^-1 c,
    B = -C_d^-1 C_i) and the QR of the reduced Jacobian J_d B + J_i. Built once by
    ``factor``, solved for any right-hand sides at the same C and J: eq. 14's sensitivity
    uses the last Newton step's."""

    m_c: int
    ok: np.ndarray  # (K,) C_d regular and the reduced Jacobian of full column rank
    C_inv: np.ndarray | None = None  # (K, m_c, m_c)
    B: np.ndarray | None = None  # (K, m_c, n - m_c)
    J_d: np.ndarray | None = None  # (K, m_r, m_c)
    Q: np.ndarray | None = None  # (K, m_r, n - m_c)
    R: np.ndarray | None = None  # (K, n - m_c, n - m_c), identity at poses not ok
    P: np.ndarray | None = None  # (K, n - m_c, m_r) = R^-1 Q^T, made for many right-hand sides

    def _reduced(self, rhs: np.ndarray) -> np.ndarray:
        """argmin ||rhs + A dx_i|| for the reduced Jacobian A = Q R: -R^-1 Q^T rhs. With more
        right-hand sides than residuals through the operator R^-1 Q^T, made once: one back
        substitution for the m_r columns of Q^T instead of one per right-hand side."""
        if rhs.shape[2] <= rhs.shape[1]:
            return -_back(self.R, self.Q.mT @ rhs)
        if self.P is None:
            self.P = _back(self.R, self.Q.mT)
        return -(self.P @ rhs)

    def solve(self, c: np.ndarray | None, r: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """dx (K, n, k) for c (K, m_c, k) and r (K, m_r, k), and the mask of poses whose
        systems were regular and right-hand sides finite (the others get dx = 0)."""
        ok = self.ok & _finite(c, r)
        if self.m_c:
            a = -(self.C_inv @ c)
            if self.Q is None:
                dx = a
            else:
                dx_i = self._reduced(r + self.J_d @ a)
                dx = np.concatenate([a + self.B @ dx_i, dx_i], axis=1)
        else:
            dx = self._reduced(r)
        if not ok.all():
            dx[~ok] = 0.0
        return dx, ok

    def put(self, rows: np.ndarray, other: Factor) -> None:
        """Take the factorisation of the poses ``rows`` from ``other`` (a Newton iteration
        on the poses still moving)."""
        for f in ("ok", "C_inv", "B", "J_d", "Q", "R"):
            mine = getattr(self, f)
            if mine is not None:
                mine[rows] = getattr(other, f)
        self.P = None


def factor(C: np.ndarray | None, J: np.ndarray | None, rcond: float = 1e-13) -> Factor:
    """Factorise  min ||r + J dx||  subject to  c + C dx = 0  for every pose.

    C (K, m_c, n), J (K, m_r, n); either may be None. The constraints are eliminated, not
    weighted: the leading m_c unknowns depend on the others through C = [C_d | C_i] (C_d
    square, regular at a non-singular pose), and the least-squares problem left in the
    independent unknowns is solved by Householder QR (LAPACK, one call for all poses). A
    pose is not ``ok`` when C_d is singular or the reduced Jacobian's column rank is below
    full (|R_jj| <= rcond max |R_ii|)."""
    m_c = 0 if C is None else C.shape[1]
    out = Factor(m_c, None)
    if m_c:
        n = C.shape[2]
        if m_c > n:
            raise InputError(f"{m_c} constraints on {n} unknowns")
        out.C_inv, ok = _inverse(C[:, :, :m_c], _finite(C))
        out.B = -(out.C_inv @ C[:, :, m_c:])
        if J is None or n == m_c:
            out.ok = ok
            return out
        out.J_d = J[:, :, :m_c]
        A = out.J_d @ out.B + J[:, :, m_c:]
        ok = ok & _finite(A)
    else:
        A = J
        ok = _finite(A)
    if not ok.all():
        A = np.where(ok[:, None, None], A, 0.0)
    K, m_r, n_i = A.shape
    if n_i == 0:
        out.Q, out.R = np.zeros((K, m_r, 0)), np.zeros((K, 0, 0))
        out.ok = ok
        return out
    out.Q, out.R = _qr(A)
    diag = np.abs(np.diagonal(out.R, axis1=1, axis2=2))
    ok &= diag.min(axis=1) > rcond * diag.max(axis=1)
    if not ok.all():
        out.R[~ok] = np.eye(n_i)
    out.ok = ok
    return out


def lstsq(A: np.ndarray, b: np.ndarray, rcond: float = 1e-13) -> tuple[np.ndarray, np.ndarray]:
    """Batched min ||A x - b|| (A (K, m, n), m >= n; b (K, m, k)) -> x (K, n, k) and a mask
    of the poses whose A has full column rank (the others get x = 0); see ``factor``."""
    return factor(None, A, rcond).solve(None, -b)


def _solve(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched square solve A x = b by the LU inverse times b (numpy's stacked solve costs
    about 8x more with more right-hand sides than unknowns, measured: 6 x 6 with 51 of them
    on 4096 poses, 49 ms against 6 ms); singular or non-finite poses get x = 0, ok = False."""
    A_inv, ok = _inverse(A, _finite(A))
    x = A_inv @ b
    ok = ok & _finite(x)
    if not ok.all():
        x[~ok] = 0.0
    return x, ok


def constrained_lstsq(
    c: np.ndarray | None, C: np.ndarray | None, r: np.ndarray | None, J: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """Batched  min ||r + J dx||  subject to  c + C dx = 0  (see ``factor``).

    c (K, m_c, k), C (K, m_c, n), r (K, m_r, k), J (K, m_r, n); either pair may be None.
    Returns dx (K, n, k) and a mask of poses whose linear systems were regular.
    """
    return factor(C, J).solve(c, r)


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
        raise InputError(f"{what} must be a square matrix, got shape {Sigma.shape}")
    if not np.all(np.isfinite(Sigma)) or not np.allclose(Sigma, Sigma.T, rtol=1e-10, atol=0):
        raise InputError(f"{what} must be finite and symmetric")
    try:
        L = np.linalg.cholesky(Sigma)
    except np.linalg.LinAlgError:
        raise InputError(f"{what} is not positive definite (singular or negative)") from None
    return np.linalg.inv(L)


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
    factor: Factor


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
        f = factor(C, J)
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
    M, ok = _solve(np.concatenate([b["A_c"], b["B_c"]], axis=2), -b["B_a"])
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
        G, ok = sol.factor.solve(*E)
        dx = G @ np.concatenate([bp["L_c"], bp["L_s"]], axis=1)
        out.L_plus = dx[:, : model.n_p, :]
        out.param_blocks = bp
        out.dx_dg = dx
        out.converged &= ok
    return out


def kinematics(model: Mechanism, q_a: np.ndarray, g: np.ndarray, **kw) -> Forward:
    """Forward kinematics: the pose reached at actuator settings q_a (loop closure alone)."""
    return forward(model, q_a, None, g, form="paper", **kw)
