"""Serial arms from a Denavit-Hartenberg table: each row's a, alpha, d, theta offset and
joint type, in the standard (distal) or modified (proximal, Craig) convention, turned into
the chain of URDF joints that the URDF family evaluates (``urdf.build_chain``): the same
levels (``joint_offset``, ``full``), base, tools, point or pose measurement, registration
start and gauges, and the same calibrated URDF on export (``urdf.export_urdf``, or
``redcal export``: the chain's own URDF, ``urdf.chain_urdf``, with g's joint origins,
offsets, base and tool points).

Row i of the table (joint variable q_i, reading plus zero offset):

    standard:  A_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)
    modified:  A_i = Rx(alpha_i) Tx(a_i) Rz(theta_i) Tz(d_i)      (alpha, a of link i - 1)

with theta_i = q_i + theta offset (revolute) or d_i = q_i + d (prismatic). Each row splits
into a part before its joint's motion, the motion (a rotation or shift along z) and a part
after it; URDF joint i gets the origin (after part of row i - 1) (before part of row i), its
axis z, and a fixed joint ``flange_joint`` carries the last row's after part to the link
``flange`` (the tip, where tool points are given). The chain is ``base_link``, ``link1``
.. ``linkN``, ``flange``; the joints are ``joint1`` .. ``jointN`` (or the ``joint_names``).
Lengths in metres; angles in the model file in degrees.

Built from a model file (``kind = "dh"``, keys in ``OPTIONAL``) or from ``DEFAULT``: the
UR5's standard DH table, the built-in ``ur5dh``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from redcal.estimation.config import check_keys
from redcal.estimation.errors import InputError
from redcal.estimation.rotations import rpy_of
from redcal.estimation.simulate import random_settings
from redcal.estimation.urdf import Joint, SerialChain, build_chain
from redcal.estimation.urdf.modelfile import chain_options, sensor_options

# The UR5 (Universal Robots' published DH parameters): a [m], alpha [deg], d [m], theta
# offset [deg], joint type; tracked at a point 10 cm beyond the flange by a laser tracker
# whose frame is the estimated base.
DEFAULT = {
    "kind": "dh",
    "name": "ur5dh",
    "convention": "standard",
    "table": [
        [0.0, 90.0, 0.089159, 0.0, "revolute"],
        [-0.425, 0.0, 0.0, 0.0, "revolute"],
        [-0.39225, 0.0, 0.0, 0.0, "revolute"],
        [0.0, 90.0, 0.10915, 0.0, "revolute"],
        [0.0, -90.0, 0.09465, 0.0, "revolute"],
        [0.0, 0.0, 0.0823, 0.0, "revolute"],
    ],
    "base": True,
    "tool": [0.0, 0.0, 0.1],
    "sigma_a": 2e-5,
    "sigma_s": 2e-5,
}
CONVENTIONS = ("standard", "modified")
TYPES = ("revolute", "prismatic")
OPTIONAL = (
    "name",
    "convention",
    "table",
    "joint_names",
    "limits",
    "level",
    "base",
    "base_guess",
    "tool",
    "measure",
    "sensors",
    "sigma_a",
    "sigma_s",
    "tolerances",
)
LIMITS = {"revolute": (-180.0, 180.0), "prismatic": (-0.1, 0.1)}  # deg, m


def _rx(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rz(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _shift(x: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3], T[2, 3] = x, z
    return T


def row_parts(convention: str, a, alpha, d, theta, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """A row's transforms before and after its joint's motion (4 x 4), angles in rad: the
    row is ``before Rz(q)`` / ``before Tz(q)`` ``after`` at joint variable q."""
    if convention == "standard":  # Rz(theta) Tz(d) Tx(a) Rx(alpha)
        if kind == "revolute":
            return _rz(theta), _shift(a, d) @ _rx(alpha)
        return _rz(theta) @ _shift(0.0, d), _shift(a, 0.0) @ _rx(alpha)
    # modified: Rx(alpha) Tx(a) Rz(theta) Tz(d)
    if kind == "revolute":
        return _rx(alpha) @ _shift(a, 0.0) @ _rz(theta), _shift(0.0, d)
    return _rx(alpha) @ _shift(a, 0.0) @ _rz(theta) @ _shift(0.0, d), np.eye(4)


def dh_transforms(convention: str, table: np.ndarray, kinds, q: np.ndarray) -> np.ndarray:
    """The flange in the base frame (K, 4, 4) at joint variables q (K, n): the product of the
    rows' A_i, written out directly from the table (a, alpha, d, theta offset in m and rad):
    the independent formulation the chain is checked against."""
    out = []
    for row in np.atleast_2d(q):
        T = np.eye(4)
        for (a, alpha, d, theta), kind, qi in zip(table, kinds, row, strict=True):
            th, dd = (theta + qi, d) if kind == "revolute" else (theta, d + qi)
            if convention == "standard":
                T = T @ _rz(th) @ _shift(0.0, dd) @ _shift(a, 0.0) @ _rx(alpha)
            else:
                T = T @ _rx(alpha) @ _shift(a, 0.0) @ _rz(th) @ _shift(0.0, dd)
        out.append(T)
    return np.array(out)


def joints_of_table(
    convention: str, table: np.ndarray, kinds, names, limits: np.ndarray
) -> tuple[Joint, ...]:
    """The URDF joints (``urdf.Joint``) of a DH table (a, alpha, d, theta offset in m and
    rad; limits in rad or m): joint i's origin is the after part of row i - 1 times the
    before part of row i, its axis z; a fixed ``flange_joint`` carries the last after part."""
    joints, after = [], np.eye(4)
    links = ["base_link", *(f"link{i}" for i in range(1, len(table) + 1)), "flange"]
    for i, ((a, alpha, d, theta), kind, name) in enumerate(zip(table, kinds, names, strict=True)):
        before, nxt = row_parts(convention, a, alpha, d, theta, kind)
        T = after @ before
        lo, hi = limits[i]
        joints.append(
            Joint(
                name,
                kind,
                links[i],
                links[i + 1],
                tuple(T[:3, 3].tolist()),
                tuple(rpy_of(T[:3, :3]).tolist()),
                (0.0, 0.0, 1.0),
                float(lo),
                float(hi),
            )
        )
        after = nxt
    joints.append(
        Joint(
            "flange_joint",
            "fixed",
            links[-2],
            "flange",
            tuple(after[:3, 3].tolist()),
            tuple(rpy_of(after[:3, :3]).tolist()),
            (1.0, 0.0, 0.0),
        )
    )
    return tuple(joints)


def parse_table(config: dict, source) -> tuple[np.ndarray, list[str]]:
    """The ``table`` key: rows [a, alpha, d, theta offset, type] -> (n, 4) in m and rad."""
    rows = config["table"]
    if not isinstance(rows, list) or not rows:
        raise InputError(f"{source}: key 'table' must be a list of rows [a, alpha, d, theta, type]")
    values, kinds = [], []
    for i, row in enumerate(rows, 1):
        ok = (
            isinstance(row, list)
            and len(row) == 5
            and all(
                isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v)
                for v in row[:4]
            )
            and row[4] in TYPES
        )
        if not ok:
            raise InputError(
                f"{source}: key 'table', row {i}: expected [a, alpha, d, theta offset, type] "
                f"with four numbers and a type ({', '.join(TYPES)}), got {row!r}"
            )
        a, alpha, d, theta = (float(v) for v in row[:4])
        values.append([a, np.radians(alpha), d, np.radians(theta)])
        kinds.append(row[4])
    return np.array(values), kinds


def _limits(config: dict, kinds: list[str], source) -> np.ndarray:
    """``limits``: [low, high] per joint (deg, or m for a prismatic joint) -> rad or m."""
    if "limits" not in config:
        rows = [LIMITS[k] for k in kinds]
    else:
        rows = config["limits"]
        if not isinstance(rows, list) or len(rows) != len(kinds):
            raise InputError(
                f"{source}: key 'limits' must list [low, high] for {len(kinds)} joints"
            )
    out = []
    for i, (row, kind) in enumerate(zip(rows, kinds, strict=True), 1):
        ok = (
            isinstance(row, list | tuple)
            and len(row) == 2
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in row)
            and np.all(np.isfinite(row))
            and row[0] < row[1]
        )
        if not ok:
            raise InputError(
                f"{source}: key 'limits', joint {i}: expected [low, high], got {row!r}"
            )
        out.append(np.radians(row) if kind == "revolute" else np.asarray(row, float))
    return np.array(out)


def from_config(config: dict, source: Path) -> SerialChain:
    """The serial arm a ``kind = "dh"`` model file describes; keys not given take the values
    of ``DEFAULT``. ``source`` is the file, named in errors."""
    source = Path(source)
    check_keys(config, (), OPTIONAL, source)
    cfg = {**DEFAULT, **{k: v for k, v in config.items() if k != "kind"}}
    if "table" in config and "name" not in config:
        cfg["name"] = source.stem
    convention = cfg["convention"]
    if convention not in CONVENTIONS:
        raise InputError(
            f"{source}: key 'convention' must be one of {', '.join(CONVENTIONS)}, "
            f"got {convention!r}"
        )
    table, kinds = parse_table(cfg, source)
    names = cfg.get("joint_names", [f"joint{i}" for i in range(1, len(table) + 1)])
    if not (
        isinstance(names, list)
        and len(names) == len(table)
        and all(isinstance(n, str) and n for n in names)
        and len(set(names)) == len(names)
        and "flange_joint" not in names
    ):
        raise InputError(f"{source}: key 'joint_names' must list {len(table)} distinct names")
    joints = joints_of_table(convention, table, kinds, names, _limits(cfg, kinds, source))
    options = chain_options(cfg, source)
    return build_chain(
        joints,
        **options,
        **sensor_options(cfg, source, options, names),
        name=str(cfg["name"]),
        base_link="base_link",
        tip_link="flange",
        source=source,
    )


def workspace_settings(model: SerialChain, K: int, seed: int | None = 0) -> np.ndarray:
    """K joint settings (K, n) drawn uniformly over the reference ranges (the inner 80% of
    the limits): every setting of a serial arm is reachable."""
    return random_settings(model, K, seed)
