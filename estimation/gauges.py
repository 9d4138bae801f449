"""Frame gauges: directions of the geometry g that no reading sees because they move a
frame's points rigidly (the null space of the identification Jacobian, see ``nullspace``).

A rigid motion (v, ω) of points p_j given in a frame changes them by δp_j = ω × p_j + v,
compensated by the pose; the families (hexapod, tripod, delta) declare it as their
``platform frame`` gauge, keeping the columns their sensors leave unseen.
"""

from __future__ import annotations

from dataclasses import dataclass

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


def _rigid(gv: np.ndarray, rows: list[int], keep: list[int]) -> np.ndarray:
    """``rigid_motion`` of the points at ``rows`` (flat x, y, z triples), columns ``keep``."""
    return rigid_motion(gv, np.asarray(rows, int))[:, keep]


def _units(gv: np.ndarray, columns: list[list[int]]) -> np.ndarray:
    """A constant basis: column k is 1 at the rows ``columns[k]`` (entries that move
    together, e.g. a joint's two placements)."""
    basis = np.zeros((len(gv), len(columns)))
    for k, rows in enumerate(columns):
        basis[rows, k] = 1.0
    return basis


def _planar(gv: np.ndarray, points: list[int], turns: list[int]) -> np.ndarray:
    """(n_g, 3) columns v_x, v_y, ω of a planar rigid motion of the points whose x, y are
    the entries ``points[i]``, ``points[i] + 1``; the angles at ``turns`` turn along."""
    basis = np.zeros((len(gv), 3))
    for ix in points:
        px, py = gv[ix : ix + 2]
        basis[ix : ix + 2, :2] = np.eye(2)
        basis[ix : ix + 2, 2] = (-py, px)  # ω e_z × p
    basis[turns, 2] = 1.0
    return basis


def _probed_base(gv: np.ndarray, start: int) -> np.ndarray:
    """The tripod's base-frame gauge of probes: (n_g, 4) columns v_x, v_y, v_z, ω_z of
    moving rails, axes and probes rigidly (the probes read distances only, and no reading
    is against the base plane's x, y or height, nor its rotation about z): δr = v + ω_z e_z
    × r (the foot kept on z = 0 by moving along the rail: δq0 = v_z / u_z), δu = ω_z e_z ×
    u, δaz = ω_z, δm = v + ω_z e_z × m, δo = v_z. Legs are 8 entries from 0, probes 3 from
    ``start``."""
    n_g = len(gv)
    basis = np.zeros((n_g, 4))
    for i in range(3):
        rx, ry, ux, uy = gv[8 * i : 8 * i + 4]
        uz = np.sqrt(1 - ux**2 - uy**2)
        basis[8 * i : 8 * i + 2, :2] = np.eye(2)
        basis[8 * i : 8 * i + 2, 2] = (-ux / uz, -uy / uz)
        basis[8 * i + 4, 2] = 1 / uz
        basis[8 * i : 8 * i + 4, 3] = (-ry, rx, -uy, ux)
        basis[8 * i + 5, 3] = 1.0
    for j in range(start, n_g, 3):
        mx, my = gv[j : j + 2]
        basis[j : j + 2, :2] = np.eye(2)
        basis[j : j + 2, 3] = (-my, mx)
        basis[j + 2, 2] = 1.0
    return basis


BASES = {"rigid": _rigid, "units": _units, "planar": _planar, "probed base": _probed_base}


@dataclass
class Gauge:
    """A declared gauge as data: ``kind`` names one of the bases above (``BASES``),
    ``args`` its integer arguments (JSON data); called with g it gives the (n_g, k) basis.
    Data, not a closure, so that a model declaring it is held by the model cache and a
    second run needs no sympy (``mechanism.cache_entry``)."""

    kind: str
    args: dict

    def __post_init__(self) -> None:
        if self.kind not in BASES:
            raise ValueError(f"unknown gauge kind {self.kind!r}; one of {', '.join(BASES)}")
        self.args = {k: _ints(v) for k, v in self.args.items()}

    def __call__(self, gv: np.ndarray) -> np.ndarray:
        return BASES[self.kind](np.asarray(gv, float), **self.args)

    def to_dict(self) -> dict:
        return {"kind": self.kind, "args": self.args}


def _ints(value):
    """Integer arguments as plain ints or (nested) lists of them (JSON round-trips them)."""
    if np.ndim(value) == 0:
        return int(value)
    return [_ints(v) for v in value]
