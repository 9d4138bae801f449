"""Serial chains from URDF: the paper's forward type (eq. 1) for a robot description.

A model file of ``kind = "urdf"`` names a URDF (parsed by yourdfpy, without meshes), the
chain from ``base_link`` to ``tip_link`` and what is measured: one or several points fixed
in ``tip_link`` (``measure = "point"``: 3 readings each) or the tip frame's pose
(``measure = "pose"``: the position of the tool point and the rotation vector of the tip
frame, 6 readings), in a measurement frame W. Actuator columns are the URDF joint names.

Joint placement (URDF): ``T_origin = Trans(xyz) Rz(yaw) Ry(pitch) Rx(roll)``, then
``Rot(axis, q + offset)`` (revolute, continuous) or ``Trans(axis (q + offset))``
(prismatic); fixed joints add their origin only. With ``base = true`` the robot base sits
in W at ``Trans(base xyz) R(base rpy)`` (6 parameters).

The paper's form. The pose p is the chain's configuration (one coordinate per moving joint),
so that the inverse transform (eq. 3) is defined for any number of joints and measured
coordinates: ``f_c = p - q_a`` (the actuators read the joints), ``f_s = FK(p, g)`` (the
sensors read the forward kinematics). This is the forward type: the ``ml`` forward
transform fits the joints to all readings, which is the same estimation problem as
``f_c = point - FK(q_a', g)`` with the point as pose, but also for a 7-joint arm whose 3
measured coordinates do not determine its joints. Redundancy per pose = the number of
measured coordinates.

Levels: ``joint_offset`` (one zero offset per moving joint) or ``full`` (per moving joint
its origin's x, y, z, roll, pitch, yaw and its offset; fixed joints stay as the URDF says).
Parameters are named after the URDF (``panda_joint3.offset``, ``panda_joint3.y``,
``panda_joint3.pitch``, ``base.x``, ``tool.z`` or ``tool1.z``, ``tool2.z``, ... for several
points), in metres and radians; their nominal values are the URDF's, so that the estimate
of ``panda_joint4.x`` is the calibrated origin's x. No redundancy rule is coded: which
parameters the data identify is for the identifiability analysis to say.

Kinematics and Jacobians are evaluated numerically, vectorised over poses (a symbolic
product of eight or more transforms grows too large to differentiate and compile): every
parameter moves the chain by a twist, ``dx = omega x x + v`` in W, so that the Jacobians of
all measured points and of the tip rotation follow from one pass along the chain. Tests
check them against central differences and the chain against pinocchio.
"""

from __future__ import annotations

import hashlib
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import sympy as sp
from redcal.estimation.errors import InputError
from redcal.estimation.mechanism import CORE, PARAM, Compiled, Mechanism, Parameter
from scipy.linalg import null_space
from scipy.spatial.transform import Rotation

LEVELS = ("joint_offset", "full")
MEASURES = ("point", "pose")
MOVING = ("revolute", "continuous", "prismatic")
JOINT_TYPES = (*MOVING, "fixed")
# default tolerances (one std of the spread between machines), by kind of parameter; a
# model file's [tolerances] table overrides them by kind or by parameter name
TOLERANCES = {
    "offset": 1e-3,  # rad (revolute) or m (prismatic): joint zero offsets
    "origin_xyz": 1e-3,  # m: joint origin position
    "origin_rpy": 1e-3,  # rad: joint origin orientation
    "base_xyz": 1.0,  # m: robot base in the measurement frame
    "base_rpy": 1.0,  # rad
    "tool": 1e-2,  # m: measured points in tip_link
}
ORIGIN = ("x", "y", "z", "roll", "pitch", "yaw")
KEYS_REQUIRED = ("urdf", "base_link", "tip_link")
KEYS_OPTIONAL = (
    "level",
    "base",
    "base_guess",
    "tool",
    "sensors",
    "sigma_a",
    "sigma_s",
    "measure",
    "tolerances",
)


@dataclass(frozen=True)
class Joint:
    """One URDF joint of the chain: its type, origin (xyz [m], rpy [rad]), unit axis and
    limits (None where the URDF gives none)."""

    name: str
    type: str
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    axis: tuple[float, float, float]
    lower: float | None = None
    upper: float | None = None


def rpy_of(R: np.ndarray, near: np.ndarray | None = None) -> np.ndarray:
    """URDF roll, pitch, yaw of a rotation matrix (fixed axes x, y, z: R = Rz Ry Rx). Of the
    two solutions, (r, p, y) and (r + pi, pi - p, y + pi), the one nearer ``near`` (e.g. the
    URDF's own angles, so that a calibrated origin reads as a small change of them)."""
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


def read_chain(path: str | Path, base_link: str, tip_link: str) -> tuple[Joint, ...]:
    """The joints from ``base_link`` down to ``tip_link`` of the URDF at ``path``.

    InputError naming the file for a URDF that does not parse, the links when they are not
    in the file or do not connect, and the joint and its type for a joint of the chain that
    is not revolute, continuous, prismatic or fixed."""
    import yourdfpy
    from lxml import etree

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: URDF file not found")
    try:
        etree.parse(str(path), etree.XMLParser(remove_blank_text=True))
        robot = yourdfpy.URDF.load(
            str(path),
            build_scene_graph=False,
            build_collision_scene_graph=False,
            load_meshes=False,
            load_collision_meshes=False,
        ).robot
    except Exception as exc:  # lxml syntax errors, yourdfpy's own on missing elements
        raise InputError(f"{path}: not a URDF that can be read ({exc})") from None
    links = {link.name for link in robot.links}
    for what, name in (("base_link", base_link), ("tip_link", tip_link)):
        if name not in links:
            known = ", ".join(sorted(links)[:30])
            raise InputError(f"{path}: {what} {name!r} is not a link of the URDF; links: {known}")
    above = {j.child: j for j in robot.joints}
    chain, link = [], tip_link
    while link != base_link:
        if link not in above:
            raise InputError(
                f"{path}: links {base_link!r} and {tip_link!r} do not connect: going up from "
                f"{tip_link!r} the chain ends at {link!r} without passing {base_link!r}"
            )
        joint = above[link]
        chain.append(joint)
        link = joint.parent
        if len(chain) > len(robot.joints):
            raise InputError(f"{path}: the joints above {tip_link!r} form a loop")
    out = []
    for j in reversed(chain):
        if j.type not in JOINT_TYPES:
            raise InputError(
                f"{path}: joint {j.name!r} is of type {j.type!r}; a chain can have "
                f"{', '.join(JOINT_TYPES)} joints"
            )
        T = np.eye(4) if j.origin is None else np.asarray(j.origin, float)
        axis = np.array([1.0, 0.0, 0.0] if j.axis is None else j.axis, float)
        if j.type in MOVING:
            norm = np.linalg.norm(axis)
            if not np.isfinite(norm) or norm == 0:
                raise InputError(f"{path}: joint {j.name!r} has a zero axis")
            axis = axis / norm
        limit = j.limit
        lower = None if limit is None or limit.lower is None else float(limit.lower)
        upper = None if limit is None or limit.upper is None else float(limit.upper)
        if j.type == "continuous":
            lower = upper = None
        out.append(
            Joint(
                j.name,
                j.type,
                j.parent,
                j.child,
                tuple(T[:3, 3].tolist()),
                tuple(rpy_of(T[:3, :3]).tolist()),
                tuple(axis.tolist()),
                lower,
                upper,
            )
        )
    return tuple(out)


# batched rotations -----------------------------------------------------------------------
def rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll) for rpy (..., 3) -> (..., 3, 3)."""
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
    """Rodrigues: rotation about the unit ``axis`` (3,) by ``angle`` (K,) -> (K, 3, 3)."""
    a = np.asarray(axis, float)
    S = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * S + (1.0 - c) * (S @ S)


def _rotvec_inverse_jacobian(phi: np.ndarray) -> np.ndarray:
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


# the chain's parameters and kinematics ----------------------------------------------------
@dataclass
class _Element:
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

    ``points(theta, g)`` gives the measured points x_j (K, n_pts, 3) and the tip rotation
    (K, 3, 3); ``twists`` the W-frame twist (omega, v) of every joint and parameter, so that
    a point x moves by ``omega x x + v`` (its rotation by ``omega``)."""

    def __init__(self, elements: list[_Element], tool: list[list[int]], tool0: np.ndarray):
        self.elements = elements
        self.tool = tool  # positions in g of each point's x, y, z
        self.tool0 = np.asarray(tool0, float).reshape(-1, 3)

    @staticmethod
    def _values(g: np.ndarray, idx: list[int] | None, const: np.ndarray) -> np.ndarray:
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
            xyz = self._values(g, e.xyz, e.xyz0)
            rpy = self._values(g, e.rpy, e.rpy0)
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
            [self._values(g, idx, c) for idx, c in zip(self.tool, self.tool0, strict=True)], 1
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


# the mechanism ------------------------------------------------------------------------------
@dataclass
class SerialChain(Mechanism):
    """A serial chain from URDF in the paper's form (see the module docstring): the pose p is
    the joint configuration, ``f_c = p - q_a``, ``f_s`` the measured points (or the tip
    pose) by ``Kinematics``, evaluated and differentiated numerically (``f_s`` is kept as
    the undefined functions ``fk_<sensor>(p, g)`` for the symbolic bookkeeping)."""

    kinematics: Kinematics | None = None
    measure: str = "point"
    urdf: Path | None = None
    joints: tuple[Joint, ...] = ()
    base_link: str = ""
    tip_link: str = ""
    level: str = "joint_offset"

    @property
    def compiled(self) -> Compiled:
        if self._compiled is None:
            self._compiled = Compiled(self._core, self._param)
        return self._compiled

    @property
    def fingerprint(self) -> str:
        """SHA-256 of the chain (joints, origins, axes), level, measurement, parameters and
        reading names."""
        if self._fingerprint is None:
            parts = [
                self.name,
                self.level,
                self.measure,
                *(repr(j) for j in self.joints),
                *(
                    f"{q.name}|{q.nominal!r}|{q.unit}|{q.tolerance!r}|{q.extra}"
                    for q in self.parameters
                ),
                *self.reading_names,
            ]
            self._fingerprint = hashlib.sha256("\n".join(parts).encode()).hexdigest()
        return self._fingerprint

    # numerical model --------------------------------------------------------------------
    def _unpack(self, columns: list, K: int) -> tuple[np.ndarray, np.ndarray]:
        n_a = self.n_a
        theta = np.column_stack([np.broadcast_to(c, (K,)) for c in columns[:n_a]])
        gcols = columns[2 * n_a :]
        if all(np.ndim(c) == 0 for c in gcols):
            g = np.array(gcols, float)[None, :]
        else:
            g = np.column_stack([np.broadcast_to(c, (K,)) for c in gcols])
        return theta, g

    def _measurements(self, theta: np.ndarray, g: np.ndarray, params: bool) -> tuple:
        """f_s (K, n_s), A_s (K, n_s, n_p) and, with ``params``, L_s (K, n_s, n_g)."""
        kin = self.kinematics
        ch = kin.chain(theta, g)
        K, n_g = ch["K"], len(self.g)
        w_q, v_q, w_g, v_g = kin.twists(ch, n_g, self.n_a, params)
        x = ch["x"]  # (K, n_pts, 3)
        points = x if self.measure == "point" else x[:, :1]
        # dx_j = omega x x_j + v for every joint / parameter: (K, n_pts, 3, n)
        A = np.cross(w_q[:, None, :, :], points[:, :, None, :]) + v_q[:, None]
        A = A.transpose(0, 1, 3, 2).reshape(K, -1, self.n_a)
        L = None
        if params:
            L = np.cross(w_g[:, None, :, :], points[:, :, None, :]) + v_g[:, None]
            L = L.transpose(0, 1, 3, 2).reshape(K, -1, n_g)
            for j, idx in enumerate(kin.tool[: points.shape[1]]):
                if idx is not None:
                    L[:, 3 * j : 3 * j + 3, idx] = ch["R"]
        f = points.reshape(K, -1)
        if self.measure == "pose":
            phi = Rotation.from_matrix(ch["R"]).as_rotvec()
            Jinv = _rotvec_inverse_jacobian(phi)
            f = np.hstack([f, phi])
            A = np.concatenate([A, Jinv @ w_q.transpose(0, 2, 1)], axis=1)
            if params:
                L = np.concatenate([L, Jinv @ w_g.transpose(0, 2, 1)], axis=1)
        return f, A, L

    def _blocks(self, columns: list, K: int, core: bool, params: bool) -> list[np.ndarray]:
        """The blocks of Compiled.core (``core``) and Compiled.param (``params``), from one
        walk along the chain."""
        theta, g = self._unpack(columns, K)
        f_s, A_s, L_s = self._measurements(theta, g, params=params)
        out = []
        if core:
            q_a = np.column_stack(
                [np.broadcast_to(c, (K,)) for c in columns[self.n_a : 2 * self.n_a]]
            )
            eye = np.broadcast_to(np.eye(self.n_a), (K, self.n_a, self.n_a))
            out += [(theta - q_a)[..., None], f_s[..., None], eye, -eye]
            out += [np.zeros((K, self.n_a, 0)), A_s]
        if params:
            out += [np.zeros((K, self.n_a, len(self.g))), L_s]
        return out

    def _core(self, columns: list, K: int) -> list[np.ndarray]:
        return self._blocks(columns, K, core=True, params=False)

    def _param(self, columns: list, K: int) -> list[np.ndarray]:
        return self._blocks(columns, K, core=False, params=True)

    def evaluate_all(self, p, q_a, q_c, g) -> dict[str, np.ndarray]:
        blocks = self._blocks(*self._columns(p, q_a, q_c, g), core=True, params=True)
        return self._named(blocks, CORE + PARAM)

    def evaluate_tool(self, p, g) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The measured points (K, 3 n_pts) (the tool point for ``measure = "pose"``) and
        their Jacobians by the joints p and by g."""
        theta = np.atleast_2d(np.asarray(p, float))
        g = np.atleast_2d(np.asarray(g, float))
        f, A, L = self._measurements(theta, g, params=True)
        n = 3 * (self.kinematics.tool0.shape[0] if self.measure == "point" else 1)
        return f[:, :n], A[:, :n], L[:, :n]

    def points(self, q_a: np.ndarray, g: np.ndarray) -> np.ndarray:
        """Forward kinematics: the measured points (K, n_pts, 3) in W at joints q_a."""
        return self.kinematics.chain(np.atleast_2d(np.asarray(q_a, float)), g)["x"]

    def tip_frame(self, q_a: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The tip_link frame in W at joints q_a: rotation (K, 3, 3) and origin (K, 3)."""
        ch = self.kinematics.chain(np.atleast_2d(np.asarray(q_a, float)), g)
        return ch["R"], ch["t"]


# model files ----------------------------------------------------------------------------------
def _number(value, what: str, source, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
        raise InputError(f"{source}: {what} must be a number, got {value!r}")
    if positive and value <= 0:
        raise InputError(f"{source}: {what} must be positive, got {value!r}")
    return float(value)


def _vector(value, n: int, what: str, source) -> np.ndarray:
    if not isinstance(value, list) or len(value) != n:
        raise InputError(f"{source}: {what} must be a list of {n} numbers, got {value!r}")
    return np.array([_number(v, what, source) for v in value])


def _points(value, source) -> np.ndarray:
    """``tool``: one point [x, y, z] or a list of points, in tip_link [m]."""
    if isinstance(value, list) and value and all(isinstance(v, list) for v in value):
        return np.array([_vector(v, 3, "tool", source) for v in value])
    return _vector(value, 3, "tool", source)[None, :]


def _strings(value, what: str, source) -> list[str]:
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise InputError(f"{source}: {what} must be a list of names, got {value!r}")
    return list(value)


def from_config(config: dict, source: Path) -> SerialChain:
    """The SerialChain a ``kind = "urdf"`` model file describes (keys in the module
    docstring and the README); relative paths are relative to the file's folder, and
    ``urdf = { package = ..., path = ... }`` names a file an installed package ships."""
    source = Path(source)
    from redcal.estimation.models import check_keys, model_file_path

    check_keys(config, KEYS_REQUIRED, KEYS_OPTIONAL, source)
    for key in ("base_link", "tip_link"):
        if not isinstance(config[key], str) or not config[key]:
            raise InputError(f"{source}: {key} must be a non-empty string")
    level = config.get("level", "joint_offset")
    if level not in LEVELS:
        raise InputError(f"{source}: level {level!r} is not one of {', '.join(LEVELS)}")
    measure = config.get("measure", "point")
    if measure not in MEASURES:
        raise InputError(f"{source}: measure {measure!r} is not one of {', '.join(MEASURES)}")
    base = config.get("base", False)
    if not isinstance(base, bool):
        raise InputError(f"{source}: base must be true or false, got {base!r}")
    guess = None
    if "base_guess" in config:
        if not base:
            raise InputError(f"{source}: base_guess needs base = true")
        guess = _vector(config["base_guess"], 6, "base_guess", source)
    tool = _points(config.get("tool", [0.0, 0.0, 0.0]), source)
    if measure == "pose" and len(tool) != 1:
        raise InputError(f'{source}: measure = "pose" takes one tool point, got {len(tool)}')
    urdf = model_file_path(config["urdf"], source, "urdf")
    joints = read_chain(urdf, config["base_link"], config["tip_link"])
    moving = [j for j in joints if j.type in MOVING]
    if not moving:
        raise InputError(
            f"{urdf}: the chain from {config['base_link']!r} to {config['tip_link']!r} "
            "has no moving joint"
        )
    n_s = 6 if measure == "pose" else 3 * len(tool)
    if "sensors" in config:
        sensors = _strings(config["sensors"], "sensors", source)
    elif measure == "pose":
        sensors = ["x", "y", "z", "rx", "ry", "rz"]
    else:
        sensors = (
            ["x", "y", "z"]
            if len(tool) == 1
            else [f"{a}{i + 1}" for i in range(len(tool)) for a in "xyz"]
        )
    if len(sensors) != n_s:
        raise InputError(
            f"{source}: sensors names {len(sensors)} columns, the measurement has {n_s} "
            f"({'position and rotation vector' if measure == 'pose' else '3 per tool point'})"
        )
    names = [j.name for j in moving] + sensors
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InputError(f"{source}: reading name {dup!r} appears twice (joints and sensors)")
    sigma_a = _number(config.get("sigma_a", 1e-4), "sigma_a", source, positive=True)
    sigma_s = _number(config.get("sigma_s", 1e-4), "sigma_s", source, positive=True)
    tolerances = config.get("tolerances", {})
    if not isinstance(tolerances, dict):
        raise InputError(f"{source}: tolerances must be a table (kind or parameter = std)")
    return build_chain(
        joints,
        level=level,
        base=base,
        base_guess=guess,
        tool=tool,
        measure=measure,
        sensors=sensors,
        sigma_a=sigma_a,
        sigma_s=sigma_s,
        tolerances={k: _number(v, f"tolerances.{k}", source, True) for k, v in tolerances.items()},
        name=source.stem,
        urdf=urdf,
        base_link=config["base_link"],
        tip_link=config["tip_link"],
        source=source,
    )


def build_chain(
    joints: tuple[Joint, ...],
    level: str = "joint_offset",
    base: bool = False,
    base_guess: np.ndarray | None = None,
    tool: np.ndarray | None = None,
    measure: str = "point",
    sensors: list[str] | None = None,
    sigma_a: float = 1e-4,
    sigma_s: float = 1e-4,
    tolerances: dict[str, float] | None = None,
    name: str = "urdf",
    urdf: Path | None = None,
    base_link: str = "",
    tip_link: str = "",
    source: Path | str = "model",
) -> SerialChain:
    """The SerialChain of ``joints`` (``read_chain``); see ``from_config`` for the options."""
    tool = np.zeros((1, 3)) if tool is None else np.asarray(tool, float).reshape(-1, 3)
    # (name, nominal, unit, kind, description): base, then per moving joint, then tool
    layout: list[tuple] = []
    if base:
        g0 = np.zeros(6) if base_guess is None else np.asarray(base_guess, float)
        for k, axis in enumerate(ORIGIN):
            kind = "base_xyz" if k < 3 else "base_rpy"
            layout.append((f"base.{axis}", g0[k], "m" if k < 3 else "rad", kind, f"base {axis}"))
    for j in joints:
        if j.type not in MOVING:
            continue
        if level == "full":
            for k, axis in enumerate(ORIGIN):
                value = (j.xyz + j.rpy)[k]
                kind = "origin_xyz" if k < 3 else "origin_rpy"
                unit = "m" if k < 3 else "rad"
                layout.append((f"{j.name}.{axis}", value, unit, kind, f"{j.name} origin {axis}"))
        unit = "m" if j.type == "prismatic" else "rad"
        layout.append((f"{j.name}.offset", 0.0, unit, "offset", f"{j.name} zero offset"))
    for i, point in enumerate(tool):
        label = "tool" if len(tool) == 1 else f"tool{i + 1}"
        for k, axis in enumerate("xyz"):
            layout.append((f"{label}.{axis}", point[k], "m", "tool", f"{label} {axis} in tip_link"))
    kinds = {row[0]: row[3] for row in layout}  # parameter name -> kind
    for key in tolerances or {}:
        if key not in TOLERANCES and key not in kinds:
            raise InputError(
                f"{source}: tolerances.{key} names no parameter and no kind "
                f"({', '.join(TOLERANCES)})"
            )
    overrides = tolerances or {}
    parameters = [
        Parameter(
            pname,
            float(nominal),
            unit,
            overrides.get(pname, overrides.get(kind, TOLERANCES[kind])),
            text,
        )
        for pname, nominal, unit, kind, text in layout
    ]
    index = {par.name: i for i, par in enumerate(parameters)}

    elements: list[_Element] = []
    if base:
        elements.append(
            _Element(
                "base",
                "fixed",
                np.zeros(3),
                np.zeros(3),
                np.zeros(3),
                xyz=[index[f"base.{a}"] for a in "xyz"],
                rpy=[index[f"base.{a}"] for a in ("roll", "pitch", "yaw")],
            )
        )
    moving = [j for j in joints if j.type in MOVING]
    for j in joints:
        e = _Element(j.name, j.type, np.array(j.xyz), np.array(j.rpy), np.array(j.axis))
        if j.type in MOVING:
            e.q = moving.index(j)
            e.offset = index[f"{j.name}.offset"]
            if level == "full":
                e.xyz = [index[f"{j.name}.{a}"] for a in "xyz"]
                e.rpy = [index[f"{j.name}.{a}"] for a in ("roll", "pitch", "yaw")]
        elements.append(e)
    labels = ["tool"] if len(tool) == 1 else [f"tool{i + 1}" for i in range(len(tool))]
    tool_idx = [[index[f"{lab}.{a}"] for a in "xyz"] for lab in labels]
    kin = Kinematics(elements, tool_idx, tool)

    n_a = len(moving)
    sensors = list(sensors) if sensors is not None else ["x", "y", "z"]
    p = tuple(sp.Symbol(f"theta_{j.name}") for j in moving)
    q_a = tuple(sp.Symbol(f"q_{j.name}") for j in moving)
    g = tuple(sp.Symbol(par.name) for par in parameters)
    f_s = sp.Matrix([sp.Function(f"fk_{s}")(*p, *g) for s in sensors])
    ranges, limits = [], []
    for j in moving:
        lo, hi = j.lower, j.upper
        if lo is None or hi is None or not hi > lo:
            lo, hi = (-np.pi, np.pi) if j.type != "prismatic" else (-0.1, 0.1)
        span = hi - lo
        ranges.append([lo + 0.1 * span, hi - 0.1 * span])
        limits.append([lo - 0.01 * span, hi + 0.01 * span])
    names = [par.name for par in parameters]
    sets = {"joint_offset": tuple(n for n in names if kinds[n] not in ("origin_xyz", "origin_rpy"))}
    if level == "full":
        sets["full"] = tuple(names)
    model = SerialChain(
        name=name,
        p=p,
        q_a=q_a,
        q_c=(),
        parameters=tuple(parameters),
        g=g,
        f_c=sp.Matrix(p) - sp.Matrix(q_a),
        f_s=f_s,
        actuator_names=tuple(j.name for j in moving),
        sensor_names=tuple(sensors),
        actuator_ranges=ranges,
        actuator_limits=limits,
        p0=np.mean(ranges, axis=1),
        q_c0=[],
        description=(
            f"serial chain {base_link} -> {tip_link} of {urdf.name if urdf else 'a URDF'} "
            f"({n_a} moving joints, level {level}, measure {measure})"
        ),
        scenario=dict(
            deviation=_deviation(parameters),
            sigma_a=sigma_a,
            sigma_s=sigma_s,
            grid=3 if n_a > 4 else 5,
            seed=2026,
        ),
        length_unit="m",
        groups={"joints": tuple(j.name for j in moving), "tool": tuple(sensors)},
        parameter_sets=sets,
        pose_start=_joints_as_pose,
        kinematics=kin,
        measure=measure,
        urdf=urdf,
        joints=tuple(joints),
        base_link=base_link,
        tip_link=tip_link,
        level=level,
    )
    model.gauges = _gauges(model, elements, base)
    if base and base_guess is None:
        model.start = lambda q: registration(model, q)
    return model


def _joints_as_pose(q_a: np.ndarray) -> np.ndarray:
    """The forward transform starts each pose at its read joints."""
    return q_a


def _deviation(parameters: list[Parameter]) -> dict[str, float]:
    """The reference scenario's true geometry (for simulations): every parameter off by a
    seeded normal draw of 0.3 of its tolerance."""
    rng = np.random.default_rng(8)
    return {par.name: float(0.3 * par.tolerance * rng.standard_normal()) for par in parameters}


def _gauges(model: SerialChain, elements: list[_Element], base: bool) -> dict:
    """The frame choices no reading can see (exact, for every pose), as functions of g:

    ``base frame / first joint``: the base and the first moving joint's parameters move the
    rest of the chain by one W twist, whatever the joints; the combinations whose twist
    is zero (e.g. the first joint's offset and the base rotation about its axis);
    ``tool / last joint`` (measured points only): the last moving joint's offset and the
    tool points move the points by a joint-independent map in the last joint's frame; its
    null space (a rotation of the points about the last axis against the offset)."""
    moving = [e for e in elements if e.type in MOVING]
    first, last = moving[0], moving[-1]
    n_g = len(model.g)

    def cols(e: _Element) -> list[int]:
        return [*(e.xyz or []), *(e.rpy or []), e.offset]

    def first_joint(g: np.ndarray) -> np.ndarray:
        ch = model.kinematics.chain(model.p0[None, :], np.asarray(g, float))
        _, _, w, v = model.kinematics.twists(ch, n_g, model.n_a, True)
        c = [*(cols(elements[0])[:-1] if base else []), *cols(first)]
        T = np.vstack([w[0][c].T, v[0][c].T])  # (6, m)
        N = null_space(T, rcond=1e-10)
        out = np.zeros((n_g, N.shape[1]))
        out[c] = N
        return out

    def last_joint(g: np.ndarray) -> np.ndarray:
        theta = model.p0[None, :]
        ch = model.kinematics.chain(theta, np.asarray(g, float))
        _, _, w, v = model.kinematics.twists(ch, n_g, model.n_a, True)
        x = ch["x"][0]  # (n_pts, 3)
        tool = [c for idx in model.kinematics.tool for c in idx]
        c = [last.offset, *tool]
        M = np.zeros((x.size, len(c)))
        M[:, 0] = (np.cross(w[0, last.offset], x) + v[0, last.offset]).ravel()
        for j in range(len(x)):
            M[3 * j : 3 * j + 3, 1 + 3 * j : 4 + 3 * j] = ch["R"][0]
        N = null_space(M, rcond=1e-10)
        out = np.zeros((n_g, N.shape[1]))
        out[c] = N
        return out

    gauges = {}
    if first_joint(model.nominal).shape[1]:
        gauges["base frame / first joint"] = first_joint
    if model.measure == "point" and last_joint(model.nominal).shape[1]:
        gauges["tool / last joint"] = last_joint
    return gauges


def registration(model: SerialChain, q: np.ndarray) -> np.ndarray:
    """Starting geometry with the base found by rigid registration: the rotation and shift
    (Kabsch / Umeyama without scale, scipy ``Rotation.align_vectors`` on the centred point
    sets) that best map the nominal measured points, at the read joints with the base at
    the identity, onto the measured ones."""
    q = np.asarray(q, float).reshape(-1, model.n_q)
    g = model.nominal.copy()
    idx = model.index([f"base.{a}" for a in ORIGIN])
    g[idx] = 0.0
    nominal = model.points(q[:, : model.n_a], g)
    n = nominal.shape[1] if model.measure == "point" else 1
    a = q[:, model.n_a : model.n_a + 3 * n].reshape(-1, 3)  # measured
    b = nominal[:, :n].reshape(-1, 3)
    if len(a) < 3:
        return model.nominal.copy()
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # degenerate sets: any best rotation
        R, _ = Rotation.align_vectors(a - ca, b - cb)
    g[idx] = np.concatenate([ca - R.apply(cb), R.as_euler("xyz")])
    return g


# export -------------------------------------------------------------------------------------
MEASUREMENT_LINK = "redcal_measurement"  # the measurement frame W, added below base_link
TOOL_LINK = "redcal_tool"  # a measured point, added below tip_link (redcal_tool1, ... for several)


def calibrated_origins(model: SerialChain, g: np.ndarray) -> dict[str, tuple[np.ndarray, ...]]:
    """Joint name -> (xyz, rpy) of the calibrated URDF: the origin of geometry g with the
    zero offset folded in (a revolute offset o becomes ``R_o Rot(axis, o)``, a prismatic
    one the shift ``R_o axis o``), so that the joint variable is the reading."""
    g = np.asarray(g, float)
    out = {}
    for e in model.kinematics.elements:
        if e.type not in MOVING:
            continue
        xyz = Kinematics._values(g[None], e.xyz, e.xyz0)[0].copy()
        rpy = Kinematics._values(g[None], e.rpy, e.rpy0)[0].copy()
        off = g[e.offset]
        R_o = rpy_matrix(rpy)
        if e.type == "prismatic":
            xyz = xyz + R_o @ e.axis * off
        else:
            rpy = rpy_of(R_o @ axis_rotation(e.axis, np.array([off]))[0], near=rpy)
        out[e.name] = (xyz, rpy)
    return out


def export_urdf(model: SerialChain, g: np.ndarray, out: str | Path) -> Path:
    """Write the calibrated URDF of ``model`` at geometry g to ``out`` (atomically).

    The chain's joint origins get the calibrated values, with the zero offsets folded in
    (``calibrated_origins``); everything else in the file stays as it was (lxml edits the
    parsed tree in place). With an estimated base, a fixed joint ``redcal_measurement_joint``
    hangs a link ``redcal_measurement`` (the measurement frame) below ``base_link``, at the
    inverse of the base pose, so the tree keeps its root; each measured point becomes a link
    ``redcal_tool`` (``redcal_tool1``, ...) on a fixed joint below ``tip_link``. Joint limits
    stay: they apply to the joint variable, which is the reading."""
    from lxml import etree
    from redcal.estimation.io import atomic_write

    g = np.asarray(g, float)
    if model.urdf is None or not Path(model.urdf).is_file():
        raise InputError(f"{model.urdf}: URDF file not found (the model's source, to edit)")
    tree = etree.parse(str(model.urdf))
    root = tree.getroot()
    origins = calibrated_origins(model, g)
    for joint in root.findall("joint"):  # the robot's joints (not a transmission's)
        if joint.get("name") not in origins:
            continue
        xyz, rpy = origins[joint.get("name")]
        origin = joint.find("origin")
        if origin is None:
            origin = etree.SubElement(joint, "origin")
        origin.set("xyz", " ".join(repr(float(v)) for v in xyz))
        origin.set("rpy", " ".join(repr(float(v)) for v in rpy))
    names = {el.get("name") for el in root if el.tag in ("link", "joint")}
    added = []
    if "base.x" in model.parameter_names:
        b = g[model.index([f"base.{a}" for a in ORIGIN])]
        R = rpy_matrix(b[3:])
        added.append((MEASUREMENT_LINK, model.base_link, -R.T @ b[:3], rpy_of(R.T)))
    labels = sorted({n.split(".")[0] for n in model.parameter_names if n.startswith("tool")})
    for label in labels:
        link = TOOL_LINK + label.removeprefix("tool")
        point = g[model.index([f"{label}.{a}" for a in "xyz"])]
        added.append((link, model.tip_link, point, np.zeros(3)))
    if added and len(root):
        root[-1].tail = "\n  "
    for n, (link, parent, xyz, rpy) in enumerate(added):
        for name in (link, f"{link}_joint"):
            if name in names:
                raise InputError(f"{model.urdf}: already has a link or joint named {name!r}")
        etree.SubElement(root, "link", name=link).tail = "\n  "
        joint = etree.SubElement(root, "joint", name=f"{link}_joint", type="fixed")
        joint.text = "\n    "
        etree.SubElement(joint, "parent", link=parent).tail = "\n    "
        etree.SubElement(joint, "child", link=link).tail = "\n    "
        etree.SubElement(
            joint,
            "origin",
            xyz=" ".join(repr(float(v)) for v in xyz),
            rpy=" ".join(repr(float(v)) for v in rpy),
        ).tail = "\n  "
        joint.tail = "\n" if n == len(added) - 1 else "\n  "
    with atomic_write(out) as tmp:
        tree.write(str(tmp), xml_declaration=True, encoding="utf-8")
    return Path(out)
