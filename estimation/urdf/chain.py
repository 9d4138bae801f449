"""A serial chain from URDF as a Mechanism in the paper's form: the pose p is the joint
configuration, ``f_c = p - q_a`` (the actuators read the joints) and ``f_s = FK(p, g)`` (the
sensors read the forward kinematics, ``kinematics``) in eq. 1, with its parameters,
tolerances and reference scenario (``build_chain``), the frame choices no reading can see
(the gauges, null directions of H in eq. 20) and the base's start by rigid registration.
"""

from __future__ import annotations

import hashlib
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from redcal.estimation.errors import InputError
from redcal.estimation.mechanism import CORE, PARAM, Compiled, Mechanism, Parameter
from redcal.estimation.pointerror import consecutive
from redcal.estimation.rotations import rotvec_inverse_jacobian, rpy_of
from redcal.estimation.urdf.description import MOVING, Joint
from redcal.estimation.urdf.kinematics import Element, Kinematics

LEVELS = ("joint_offset", "full")
MEASURES = ("point", "pose")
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
# the Mechanism fields a chain holds in sympy only for the symbolic bookkeeping: made from
# the names on first use (SerialChain.__getattr__), so that a run that evaluates the chain
# numerically never imports sympy
SYMBOLIC = ("p", "q_a", "q_c", "g", "f_c", "f_s")


@dataclass
class SerialChain(Mechanism):
    """A serial chain from URDF in the paper's form (see the module docstring): the pose p is
    the joint configuration, ``f_c = p - q_a``, ``f_s`` the measured points (or the tip
    pose) by ``Kinematics``, evaluated and differentiated numerically. The symbols and
    expressions of eq. 1 (``SYMBOLIC``: p = theta_<joint>, q_a = q_<joint>, g named after
    the parameters, ``f_c = p - q_a`` and ``f_s`` the undefined functions
    ``fk_<sensor>(p, g)``) are kept for the symbolic bookkeeping only and made from the
    names where first asked for: build a chain with them None."""

    kinematics: Kinematics | None = None
    measure: str = "point"
    urdf: Path | None = None
    joints: tuple[Joint, ...] = ()
    base_link: str = ""
    tip_link: str = ""
    level: str = "joint_offset"

    def __post_init__(self) -> None:
        for name in SYMBOLIC:  # made on first use (__getattr__)
            self.__dict__.pop(name, None)
        super().__post_init__()

    def __getattr__(self, name: str):
        """The symbolic fields (SYMBOLIC), made from the names on first use; called only
        where an attribute is not found (so never again for them once made)."""
        if name not in SYMBOLIC or "parameters" not in self.__dict__:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        import sympy as sp

        p = tuple(sp.Symbol(f"theta_{j}") for j in self.actuator_names)
        q_a = tuple(sp.Symbol(f"q_{j}") for j in self.actuator_names)
        g = tuple(sp.Symbol(par.name) for par in self.parameters)
        f_s = sp.Matrix([sp.Function(f"fk_{s}")(*p, *g) for s in self.sensor_names])
        f_c = sp.Matrix(p) - sp.Matrix(q_a)
        self.__dict__.update(p=p, q_a=q_a, q_c=(), g=g, f_c=f_c, f_s=f_s)
        return self.__dict__[name]

    def _check_equations(self) -> None:
        """Nothing to check: the symbols are made from the names (``__getattr__``)."""

    @property
    def n_fc(self) -> int:
        return self.n_a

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
        K, n_g = ch["K"], self.n_g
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
            from scipy.spatial.transform import Rotation

            phi = Rotation.from_matrix(ch["R"]).as_rotvec()
            Jinv = rotvec_inverse_jacobian(phi)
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
            out += [np.zeros((K, self.n_a, self.n_g)), L_s]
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

    elements: list[Element] = []
    if base:
        elements.append(
            Element(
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
        e = Element(j.name, j.type, np.array(j.xyz), np.array(j.rpy), np.array(j.axis))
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
    if base:  # the frames a metrologist fits first: base and tool, the robot left nominal
        sets["registration"] = tuple(
            n for n in names if kinds[n] in ("base_xyz", "base_rpy", "tool")
        )
    model = SerialChain(
        name=name,
        p=None,
        q_a=None,
        q_c=None,
        parameters=tuple(parameters),
        g=None,
        f_c=None,
        f_s=None,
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
        tracked_points=consecutive(sensors, labels[: 1 if measure == "pose" else None]),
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


def _gauges(model: SerialChain, elements: list[Element], base: bool) -> dict:
    """The frame choices no reading can see (exact, for every pose), as functions of g:

    ``base frame / first joint``: the base and the first moving joint's parameters move the
    rest of the chain by one W twist, whatever the joints; the combinations whose twist
    is zero (e.g. the first joint's offset and the base rotation about its axis);
    ``tool / last joint`` (measured points only): the last moving joint's offset and the
    tool points move the points by a joint-independent map in the last joint's frame; its
    null space (a rotation of the points about the last axis against the offset)."""
    moving = [e for e in elements if e.type in MOVING]
    first, last = moving[0], moving[-1]
    from scipy.linalg import null_space

    n_g = model.n_g

    def cols(e: Element) -> list[int]:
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
    from scipy.spatial.transform import Rotation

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
    g[idx] = np.concatenate([ca - R.apply(cb), rpy_of(R.as_matrix())])
    return g
