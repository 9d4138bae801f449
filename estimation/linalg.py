"""Batched linear algebra over poses: QR, LU and whitening for the Newton steps of the
transforms (eq. 6 and 13) and the sensitivity of eq. 14.

Arrays over poses have the pose axis first, (K, rows, cols). ``factorise`` eliminates the
loop closure (f_c = 0 of eq. 1, the paper's infinite weight M_c) exactly and solves the
least-squares problem left in the other unknowns by Householder QR: the constrained
Gauss-Newton step, never normal equations with huge weights. ``whitener`` gives the W with
W^T W = Sigma^-1 that turns the weights of eq. 12 and 17-19 (M_s, M_as: inverse
covariances) into plain least squares. One pose (an online update) calls LAPACK directly,
where numpy's stacked routines cost most of the time.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from redcal.estimation.errors import InputError


def finite(*arrays: np.ndarray | None) -> np.ndarray:
    """(K,) mask of the poses whose entries are all finite in every (K, ...) array given."""
    arrays = [a for a in arrays if a is not None]
    ok = np.isfinite(arrays[0]).reshape(len(arrays[0]), -1).all(axis=1)
    for a in arrays[1:]:
        ok &= np.isfinite(a).reshape(len(a), -1).all(axis=1)
    return ok


@functools.cache
def lapack():
    """scipy's LAPACK wrappers, imported where a small system first needs them (one pose, an
    online update's dense solve): scipy.linalg costs a command ~0.2 s of start-up that the
    batched paths and the compiled kernel never use."""
    from scipy.linalg import lapack

    return lapack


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
    lp = lapack()
    qr, tau, _, _ = lp.dgeqrf(A[0])
    Q, _, _ = lp.dorgqr(qr, tau)
    return Q[None], (qr[: A.shape[2]] * _upper(A.shape[2]))[None]


def _back(R: np.ndarray, y: np.ndarray) -> np.ndarray:
    """x = R^-1 y for upper triangular R (K, n, n) with a non-zero diagonal, y (K, n, k)."""
    n = R.shape[1]
    if n == 0:
        return np.zeros((len(R), 0, y.shape[2]))
    if len(R) == 1:
        return lapack().dtrtrs(R[0], y[0])[0][None]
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
        lp = lapack()
        lu, piv, info = lp.dgetrf(A[0])
        if info == 0:
            A_inv, info = lp.dgetri(lu, piv)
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
class ConstrainedFactorisation:
    """Every pose's factorisation of  min ||r + J dx||  subject to  c + C dx = 0: the
    elimination dx_d = a + B dx_i of the leading m_c unknowns (a = -C_d^-1 c,
    B = -C_d^-1 C_i) and the QR of the reduced Jacobian J_d B + J_i. Built once by
    ``factorise``, solved for any right-hand sides at the same C and J: eq. 14's sensitivity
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
        ok = self.ok & finite(c, r)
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

    def put(self, rows: np.ndarray, other: ConstrainedFactorisation) -> None:
        """Take the factorisation of the poses ``rows`` from ``other`` (a Newton iteration
        on the poses still moving)."""
        for f in ("ok", "C_inv", "B", "J_d", "Q", "R"):
            mine = getattr(self, f)
            if mine is not None:
                mine[rows] = getattr(other, f)
        self.P = None


def factorise(
    C: np.ndarray | None, J: np.ndarray | None, rcond: float = 1e-13
) -> ConstrainedFactorisation:
    """Factorise  min ||r + J dx||  subject to  c + C dx = 0  for every pose.

    C (K, m_c, n), J (K, m_r, n); either may be None. The constraints are eliminated, not
    weighted: the leading m_c unknowns depend on the others through C = [C_d | C_i] (C_d
    square, regular at a non-singular pose), and the least-squares problem left in the
    independent unknowns is solved by Householder QR (LAPACK, one call for all poses). A
    pose is not ``ok`` when C_d is singular or the reduced Jacobian's column rank is below
    full (|R_jj| <= rcond max |R_ii|)."""
    m_c = 0 if C is None else C.shape[1]
    out = ConstrainedFactorisation(m_c, None)
    if m_c:
        n = C.shape[2]
        if m_c > n:
            raise InputError(f"{m_c} constraints on {n} unknowns")
        out.C_inv, ok = _inverse(C[:, :, :m_c], finite(C))
        out.B = -(out.C_inv @ C[:, :, m_c:])
        if J is None or n == m_c:
            out.ok = ok
            return out
        out.J_d = J[:, :, :m_c]
        A = out.J_d @ out.B + J[:, :, m_c:]
        ok = ok & finite(A)
    else:
        A = J
        ok = finite(A)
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
    of the poses whose A has full column rank (the others get x = 0); see ``factorise``."""
    return factorise(None, A, rcond).solve(None, -b)


def solve(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched square solve A x = b by the LU inverse times b (numpy's stacked solve costs
    about 8x more with more right-hand sides than unknowns, measured: 6 x 6 with 51 of them
    on 4096 poses, 49 ms against 6 ms); singular or non-finite poses get x = 0, ok = False."""
    A_inv, ok = _inverse(A, finite(A))
    x = A_inv @ b
    ok = ok & finite(x)
    if not ok.all():
        x[~ok] = 0.0
    return x, ok


def constrained_lstsq(
    c: np.ndarray | None, C: np.ndarray | None, r: np.ndarray | None, J: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """Batched  min ||r + J dx||  subject to  c + C dx = 0  (see ``factorise``).

    c (K, m_c, k), C (K, m_c, n), r (K, m_r, k), J (K, m_r, n); either pair may be None.
    Returns dx (K, n, k) and a mask of poses whose linear systems were regular.
    """
    return factorise(C, J).solve(c, r)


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
