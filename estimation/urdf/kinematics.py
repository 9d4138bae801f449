"""Forward kinematics of a serial chain and the twists of its joints and parameters,
vectorised over poses: the sensor model f_s of eq. 1 and its Jacobians A_s = df_s/dp and
L_s = df_s/dg (eq. 2) for a robot description.

Joint placement (URDF): ``T_origin = Trans(xyz) Rz(yaw) Ry(pitch) Rx(roll)``, then
``Rot(axis, q + offset)`` (revolute, continuous) or ``Trans(axis (q + offset))``
(prismatic); fixed joints add their origin only. Every parameter moves the chain by a
twist, ``dx = omega x x + v`` in W, so that the Jacobians of all measured points and of
the tip rotation follow from one pass along the chain.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from redcal.estimation.rotations import axis_rotation, rpy_matrix
from redcal.estimation.urdf.description import MOVING


@dataclass
class Element:
    """One transform of the chain: the base or a joint; ``xyz``/``rpy``/``offset`` are
    positions in g (or None: the constant ``xyz0``/``rpy0``, offset 0); ``q`` the joint's
    column in p (moving joints)."""

    name: str
    type: str
    xyz0: np.ndarray
    rpy0: np.ndarray
    axis: np.ndarray
    xyz: list[int] | None = None
    rpy: list[int] | None = None
    offset: int | None = None
    q: int | None = None


class Kinematics:
    """Forward kinematics of the chain (base, joints, measured points) and the twists of its
    joints and parameters, vectorised over poses.

    ``chain(theta, g)`` gives the measured points x_j (K, n_pts, 3) and the tip rotation
    (K, 3, 3); ``twists`` the W-frame twist (omega, v) of every joint and parameter, so that
    a point x moves by ``omega x x + v`` (its rotation by ``omega``)."""

    def __init__(self, elements: list[Element], tool: list[list[int]], tool0: np.ndarray):
        self.elements = elements
        self.tool = tool  # positions in g of each point's x, y, z
        self.tool0 = np.asarray(tool0, float).reshape(-1, 3)

    @staticmethod
    def values(g: np.ndarray, idx: list[int] | None, const: np.ndarray) -> np.ndarray:
        if idx is None:
            return np.broadcast_to(const, (g.shape[0], len(const)))
        return g[:, idx]

    def chain(self, theta: np.ndarray, g: np.ndarray) -> dict:
        """One pass along the chain: for every element its parent frame in W (R_pre, t_pre),
        its origin (R_o, xyz) and offset; the tip frame (R, t); the points."""
        theta = np.atleast_2d(theta)
        g = np.atleast_2d(g)
        K = max(theta.shape[0], g.shape[0])
        R = np.broadcast_to(np.eye(3), (K, 3, 3))
        t = np.zeros((K, 3))
        parts = []
        for e in self.elements:
            xyz = self.values(g, e.xyz, e.xyz0)
            rpy = self.values(g, e.rpy, e.rpy0)
            R_o = rpy_matrix(rpy)
            off = 0.0 if e.offset is None else g[:, e.offset]
            parts.append(dict(R_pre=R, t_pre=t, R_o=R_o, rpy=rpy, xyz=xyz))
            t = t + np.einsum("kij,kj->ki", R, np.broadcast_to(xyz, (K, 3)))
            R = R @ R_o
            if e.type in ("revolute", "continuous"):
                R = R @ axis_rotation(e.axis, np.broadcast_to(theta[:, e.q] + off, (K,)))
            elif e.type == "prismatic":
                shift = (theta[:, e.q] + off)[:, None] * e.axis
                t = t + np.einsum("kij,kj->ki", R, np.broadcast_to(shift, (K, 3)))
        tool = np.stack(
            [self.values(g, idx, c) for idx, c in zip(self.tool, self.tool0, strict=True)], 1
        )  # (G, n_pts, 3)
        x = t[:, None, :] + np.einsum(
            "kij,kpj->kpi", R, np.broadcast_to(tool, (K, *tool.shape[1:]))
        )
        return dict(parts=parts, R=R, t=t, x=x, K=K)

    def twists(self, ch: dict, n_g: int, n_q: int, params: bool) -> tuple:
        """W-frame twists: omega_q, v_q (K, n_q, 3) of the joints; with ``params`` also
        omega_g, v_g (K, n_g, 3) of the chain parameters (tool points excluded: they move
        their own point only)."""
        K = ch["K"]
        w_q, v_q = np.zeros((K, n_q, 3)), np.zeros((K, n_q, 3))
        w_g = v_g = None
        if params:
            w_g, v_g = np.zeros((K, n_g, 3)), np.zeros((K, n_g, 3))
        for e, part in zip(self.elements, ch["parts"], strict=True):
            R_pre, t_pre, R_o, xyz = part["R_pre"], part["t_pre"], part["R_o"], part["xyz"]
            axis = None
            if e.type in MOVING:
                axis = np.einsum("gij,j->gi", R_o, e.axis)  # in the parent frame
            local = []  # (column, omega, v) in the parent frame, (G or K, 3) each
            if e.type in MOVING:
                revolute = e.type != "prismatic"
                w = axis if revolute else np.zeros_like(axis)
                v = -np.cross(axis, xyz) if revolute else axis
                local.append(("q", e.q, w, v))
                if params and e.offset is not None:
                    local.append(("g", e.offset, w, v))
            if params and e.xyz is not None:
                for k, col in enumerate(e.xyz):
                    unit = np.zeros((1, 3))
                    unit[0, k] = 1.0
                    local.append(("g", col, np.zeros((1, 3)), unit))
            if params and e.rpy is not None:
                # dR_o/dyaw = [e_z]x R_o, dR_o/dpitch = [Rz e_y]x R_o,
                # dR_o/droll = [Rz Ry e_x]x R_o: rotations about the origin point xyz
                zero = np.zeros_like(part["rpy"])
                Rz = rpy_matrix(np.concatenate([zero[:, :2], part["rpy"][:, 2:]], 1))
                Rzy = rpy_matrix(np.concatenate([zero[:, :1], part["rpy"][:, 1:]], 1))
                ez = np.broadcast_to([0.0, 0.0, 1.0], zero.shape)
                ey, ex = Rz[:, :, 1], Rzy[:, :, 0]
                for col, w in zip(e.rpy, (ex, ey, ez), strict=True):
                    local.append(("g", col, w, -np.cross(w, xyz)))
            if not local:
                continue
            # all of the element's twists to W at once: omega_W = R_pre omega,
            # v_W = R_pre v - omega_W x t_pre
            G = max(np.shape(w)[0] for _, _, w, _ in local)
            Wl = np.stack([np.broadcast_to(w, (G, 3)) for _, _, w, _ in local], axis=2)
            Vl = np.stack([np.broadcast_to(v, (G, 3)) for _, _, _, v in local], axis=2)
            wW = (R_pre @ Wl).transpose(0, 2, 1)  # (K, n_i, 3)
            vW = (R_pre @ Vl).transpose(0, 2, 1) - np.cross(wW, t_pre[:, None, :])
            for i, (target, col, _, _) in enumerate(local):
                if target == "q":
                    w_q[:, col], v_q[:, col] = wW[:, i], vW[:, i]
                else:
                    w_g[:, col], v_g[:, col] = wW[:, i], vW[:, i]
        return w_q, v_q, w_g, v_g
