"""Rotations shared by the machine families: fixed-axis roll-pitch-yaw (R = Rz Ry Rx, the URDF
convention and the hexapod's pose angles), rotation about a joint axis, and the rotation
vector's Jacobian; the elementary rotations in sympy for the models derived
symbolically (tetra2dof, the hexapod).

They enter the loop closure f_c and the sensor model f_s of eq. 1 (the hexapod's leg
lengths, the serial chain's forward kinematics) and so their Jacobians A_c, A_s and L_s of
eq. 2 (the rotation vector's Jacobian in the tip-pose readings of a chain). Where scipy's
``Rotation`` is as fast it is used; the batched roll-pitch-yaw matrix is by hand (measured).
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # sympy for the symbolic models only, imported where they are built
    import sympy as sp


def rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll) for rpy (..., 3) -> (..., 3, 3): fixed axes x, y, z (URDF
    rpy; the hexapod's (rx, ry, rz)). By hand: scipy's ``from_euler("xyz")`` takes 8x longer
    at 1e4 angles and 20x at 1000 (measured), and the hexapod's legs need it per pose."""
    r, p, y = np.moveaxis(np.asarray(rpy, float), -1, 0)
    cr, sr, cp, sp_, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack(
        [
            np.stack([cy * cp, cy * sp_ * sr - sy * cr, cy * sp_ * cr + sy * sr], -1),
            np.stack([sy * cp, sy * sp_ * sr + cy * cr, sy * sp_ * cr - cy * sr], -1),
            np.stack([-sp_, cp * sr, cp * cr], -1),
        ],
        -2,
    )


def axis_rotation(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation about the unit ``axis`` (3,) by ``angle`` (K,) -> (K, 3, 3): exp([axis angle]x)
    by scipy. Rodrigues by hand was 2.6x slower at 1e4 angles and 1.3x faster at one; in the
    Panda's chain evaluation the two do not differ beyond the noise (measured)."""
    from scipy.spatial.transform import Rotation

    angle = np.asarray(angle, float)
    return Rotation.from_rotvec(angle[:, None] * np.asarray(axis, float)).as_matrix()


def rotvec_inverse_jacobian(phi: np.ndarray) -> np.ndarray:
    """J_l^-1(phi) (K, 3, 3): d phi = J_l^-1 d omega for R = exp([phi]x) perturbed by
    [d omega]x R (the left Jacobian of SO(3), e.g. Barfoot, State Estimation for Robotics,
    eq. 7.77b)."""
    t = np.linalg.norm(phi, axis=1)
    S = np.zeros((len(phi), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -phi[:, 2], phi[:, 1], -phi[:, 0]
    S = S - S.transpose(0, 2, 1)
    small = t < 1e-6
    ts = np.where(small, 1.0, t)
    coef = np.where(small, 1.0 / 12.0, (1.0 / ts**2) - (1.0 + np.cos(ts)) / (2.0 * ts * np.sin(ts)))
    return np.eye(3) - 0.5 * S + coef[:, None, None] * (S @ S)


def rot_x(a) -> sp.Matrix:
    """The rotation about x by the angle ``a`` in sympy (the models derived symbolically)."""
    import sympy as sp

    return sp.Matrix([[1, 0, 0], [0, sp.cos(a), -sp.sin(a)], [0, sp.sin(a), sp.cos(a)]])


def rot_y(a) -> sp.Matrix:
    """The rotation about y by the angle ``a`` in sympy."""
    import sympy as sp

    return sp.Matrix([[sp.cos(a), 0, sp.sin(a)], [0, 1, 0], [-sp.sin(a), 0, sp.cos(a)]])


def rot_z(a) -> sp.Matrix:
    """The rotation about z by the angle ``a`` in sympy."""
    import sympy as sp

    return sp.Matrix([[sp.cos(a), -sp.sin(a), 0], [sp.sin(a), sp.cos(a), 0], [0, 0, 1]])


def rpy_matrix_symbolic(rx, ry, rz) -> sp.Matrix:
    """``rpy_matrix`` in sympy: Rz(rz) Ry(ry) Rx(rx)."""
    return rot_z(rz) * rot_y(ry) * rot_x(rx)


def rpy_of(R: np.ndarray, near: np.ndarray | None = None) -> np.ndarray:
    """URDF roll, pitch, yaw of a rotation matrix (fixed axes x, y, z: R = Rz Ry Rx). Of the
    two solutions, (r, p, y) and (r + pi, pi - p, y + pi), the one nearer ``near`` (e.g. the
    URDF's own angles, so that a calibrated origin reads as a small change of them)."""
    from scipy.spatial.transform import Rotation

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # gimbal lock: any one solution
        rpy = Rotation.from_matrix(R).as_euler("xyz")
    if near is None:
        return rpy
    other = rpy + np.array([np.pi, 0.0, np.pi])
    other[..., 1] = np.pi - rpy[..., 1]

    def wrap(a):
        return (a + np.pi) % (2 * np.pi) - np.pi

    options = [wrap(rpy - near) + near, wrap(other - near) + near]
    return min(options, key=lambda a: float(np.sum((a - near) ** 2)))
