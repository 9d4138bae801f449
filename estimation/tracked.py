"""Tracked points on a platform (hexapod, tripod): the parameters c_j of the points a
tracker reads (platform frame) and the tracker's sensor model f_s of eq. 1,

    f_s = t + R c_j                   (measure = "points", every point)
    f_s = (t + R c, rx, ry, rz)       (measure = "pose", one point and the orientation)
"""

from __future__ import annotations

import numpy as np
import sympy as sp
from redcal.estimation.errors import InputError
from redcal.estimation.mechanism import Parameter


def check_points(points: np.ndarray, measure: str, source) -> None:
    """InputError unless the ``points`` key holds one point (``pose``) or more (``points``)."""
    if len(points) < 1 or (measure == "pose" and len(points) != 1):
        raise InputError(
            f"{source}: key 'points' needs one point (measure = 'pose') or more ('points')"
        )


def point_tags(n: int) -> list[str]:
    """The name tags of n tracked points: ``c_x`` for one, ``c1_x``, ``c2_x``, ... else."""
    return [""] if n == 1 else [str(j) for j in range(1, n + 1)]


def point_parameters(points: np.ndarray, tolerance: float) -> list[Parameter]:
    """The parameters ``c{tag}_x, _y, _z`` (mm, platform frame) of the tracked points."""
    return [
        Parameter(
            f"c{tag}_{axis}",
            float(v),
            "mm",
            tolerance,
            f"tracked point {tag or 1}, {axis} (platform frame)",
        )
        for tag, row in zip(point_tags(len(points)), points, strict=True)
        for axis, v in zip("xyz", row, strict=True)
    ]


def tracker_model(
    tracked: list[sp.Matrix], pose: tuple, measure: str
) -> tuple[sp.Matrix, tuple[str, ...]]:
    """f_s and its default sensor names from the tracked points t + R c_j in the base frame:
    every point's x, y, z (``points``), or the first point and the pose's angles (``pose``)."""
    if measure == "pose":
        return sp.Matrix([*tracked[0], *pose[3:]]), ("x", "y", "z", "rx", "ry", "rz")
    names = tuple(f"{axis}{tag}" for tag in point_tags(len(tracked)) for axis in "xyz")
    return sp.Matrix([e for pt in tracked for e in pt]), names
