"""Simulated readings: actuator settings, true geometry and seeded Gaussian noise."""

from __future__ import annotations

import numpy as np
from redcal.estimation.errors import InputError, UnreachableError
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.transforms import kinematics

MAX_GRID = 10**6  # settings in one grid: 1e6 poses of readings is already ~100 MB of CSV


def grid(model: Mechanism, n: int) -> np.ndarray:
    """An n x ... x n grid of actuator settings over the reference ranges, (n^n_a, n_a); at
    most MAX_GRID settings (the size is checked before anything is allocated)."""
    if n < 1:
        raise InputError(f"grid size must be at least 1, got {n}")
    if n**model.n_a > MAX_GRID:
        largest = int(MAX_GRID ** (1 / model.n_a) + 1e-9)
        raise InputError(
            f"a grid of {n} per actuator is {n}^{model.n_a} = {n**model.n_a:,} settings of "
            f"{model.name}'s {model.n_a} actuators; at most {MAX_GRID:,} (grid size {largest} "
            "or less)"
        )
    axes = [np.linspace(lo, hi, n) for lo, hi in model.actuator_ranges]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, model.n_a)


def random_settings(model: Mechanism, K: int, seed: int | None = 0) -> np.ndarray:
    """K actuator settings drawn uniformly over the reference ranges."""
    rng = np.random.default_rng(seed)
    lo, hi = model.actuator_ranges.T
    return lo + (hi - lo) * rng.random((K, model.n_a))


def unreachable(model: Mechanism, q_a: np.ndarray) -> np.ndarray:
    """(K, n_a) mask of actuator readings outside the travel limits (or not finite)."""
    q_a = np.asarray(q_a, float).reshape(-1, model.n_a)
    lo, hi = model.actuator_limits.T
    return (q_a < lo) | (q_a > hi) | ~np.isfinite(q_a)


def unreachable_reason(model: Mechanism, q_a: np.ndarray, row: int, col: int) -> str:
    """Why one actuator reading is unreachable, naming its column."""
    lo, hi = model.actuator_limits.T
    value = np.asarray(q_a, float).reshape(-1, model.n_a)[row, col]
    return (
        f"column '{model.actuator_names[col]}': {value:g} is outside the reachable "
        f"range [{lo[col]:g}, {hi[col]:g}] of model {model.name}"
    )


def check_reachable(model: Mechanism, q_a: np.ndarray) -> None:
    """Raise UnreachableError naming the first offending row and actuator."""
    bad = unreachable(model, q_a)
    if bad.any():
        rows, cols = np.nonzero(bad)
        n = len(np.unique(rows))
        raise UnreachableError(
            f"row {rows[0] + 1}, {unreachable_reason(model, q_a, rows[0], cols[0])}"
            + (f" ({n} rows in all)" if n > 1 else ""),
            np.unique(rows),
        )


def true_readings(model: Mechanism, q_a: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Noise-free readings (q_a, f_s(p)) (K, n_q) at actuator settings q_a, geometry g."""
    q_a = np.asarray(q_a, float).reshape(-1, model.n_a)
    check_reachable(model, q_a)
    fk = kinematics(model, q_a, g)
    b = model.evaluate(fk.p, q_a, fk.q_c, g)
    closed = np.all(np.abs(b["f_c"]) <= 1e-9 * (1.0 + np.abs(fk.x).max(axis=1, keepdims=True)), 1)
    if not (fk.converged & closed).all():
        rows = np.flatnonzero(~(fk.converged & closed))
        raise UnreachableError(
            f"the kinematics of model {model.name} do not converge at rows "
            f"{', '.join(str(r + 1) for r in rows[:10])}",
            rows,
        )
    f_s = b["f_s"]
    return np.hstack([q_a, f_s])


def simulate(
    model: Mechanism,
    q_a: np.ndarray,
    g: np.ndarray,
    Sigma_as: np.ndarray,
    seed: int | None = 0,
) -> np.ndarray:
    """Readings (K, n_q) at settings q_a with Gaussian noise of covariance Sigma_as (seeded)."""
    q = true_readings(model, q_a, g)
    L = np.linalg.cholesky(np.asarray(Sigma_as, float))
    rng = np.random.default_rng(seed)
    return q + rng.standard_normal(q.shape) @ L.T
