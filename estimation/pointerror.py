"""The error the field reports: a tracked point's error is a distance.

A laser tracker or a motion-capture system reads a point's coordinates, two or three
sensor readings of f_s (eq. 1) that a model declares as one point (``Mechanism.tracked_points``).
Per reading the RMSE of a three-axis point is 1/sqrt(3) of its distance RMSE, and the
largest axis error is not the largest distance; a metrologist compares the distances

    d_k = || e_k,point ||,   RMSE = sqrt(mean_k d_k^2),   max = max_k d_k,

with e_k = q_s,k - s_hat_k the measured minus predicted readings of pose k. Every output
that reports an error (validate, cross-validation, compare, calibrate's training errors)
takes them from ``point_figures``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from redcal.estimation.mechanism import Mechanism


def consecutive(
    sensors: Sequence[str], labels: Sequence[str], size: int = 3
) -> dict[str, tuple[str, ...]]:
    """Points of a model whose sensor readings start with blocks of ``size`` coordinates
    (x, y, z of each tracked point, in order): label -> its reading names, for as many of
    ``labels`` as there are whole blocks."""
    n = min(len(labels), len(sensors) // size)
    return {labels[i]: tuple(sensors[size * i : size * i + size]) for i in range(n)}


def point_figures(model: Mechanism, errors: np.ndarray) -> dict[str, dict[str, float]]:
    """Per tracked point of ``model``, the RMSE and the max of its error norm over the poses
    of ``errors`` (K, n_s), measured minus predicted sensor readings (module docstring);
    empty when the model declares no points."""
    e = np.asarray(errors, float).reshape(-1, model.n_s)
    out = {}
    for name, cols in model.point_columns.items():
        d = np.linalg.norm(e[:, cols], axis=1)
        out[name] = dict(rmse=float(np.sqrt(np.mean(d**2))), max=float(np.max(d)))
    return out


def point_lines(model: Mechanism, errors: np.ndarray, label: str) -> list[str]:
    """``label`` followed by each point's RMSE and max of the error norm, one line per point
    (the form every summary prints them in)."""
    unit = model.length_unit
    return [
        f"{label} point {name}: RMSE {f['rmse']:.4e} {unit}, max {f['max']:.4e} {unit} (error norm)"
        for name, f in point_figures(model, errors).items()
    ]
