"""Frame gauges: directions of the geometry g that no reading sees because they move a
frame's points rigidly (the null space of the identification Jacobian, see ``nullspace``).

A rigid motion (v, ω) of points p_j given in a frame changes them by δp_j = ω × p_j + v,
compensated by the pose; the families (hexapod, tripod, delta) declare it as their
``platform frame`` gauge, keeping the columns their sensors leave unseen.
"""

from __future__ import annotations

import numpy as np


def rigid_motion(gv: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """(n_g, 6) columns v_x, v_y, v_z, ω_x, ω_y, ω_z of δp = ω × p + v at g = ``gv`` for the
    points p whose x, y, z are the entries ``rows`` (n, 3) of g; zero elsewhere."""
    gv = np.asarray(gv, float)
    rows = np.asarray(rows).reshape(-1, 3)
    px, py, pz = gv[rows].T
    basis = np.zeros((len(gv), 6))
    basis[rows, np.arange(3)] = 1.0
    # ω × p = (ω_y p_z - ω_z p_y, ω_z p_x - ω_x p_z, ω_x p_y - ω_y p_x)
    basis[rows[:, 0], 4], basis[rows[:, 0], 5] = pz, -py
    basis[rows[:, 1], 3], basis[rows[:, 1], 5] = -pz, px
    basis[rows[:, 2], 3], basis[rows[:, 2], 4] = py, -px
    return basis
