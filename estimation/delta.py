"""The Clavel delta robot: three rotary actuators on the base, each turning an arm whose
elbow carries a parallelogram forearm down to the platform; the parallelograms keep the
platform parallel to the base, so it only translates. The paper's inverse type: a closed
form of each actuator angle from the platform position (``motor_angles``), a numerical
forward transform.

Pose p = (x, y, z): the platform frame's origin t in the base frame (mm); the nominal
parallelograms keep its orientation fixed (the identity). Arm i turns about an axis through
its base joint b_i; the axis is set by the azimuth az_i of the arm's zero direction
h_i = (cos az_i, sin az_i, 0) and its tilt el_i. The arm's angle below h_i is
theta_i = q_i + theta0_i (reading q_i, zero offset theta0_i), with
v_i = (sin az_i sin el_i, -cos az_i sin el_i, cos el_i) completing the arm's plane:

    e_i   = b_i + L_arm,i (cos theta_i h_i - sin theta_i v_i)   (the elbow)
    f_c,i = |t + p_i - e_i| - L_forearm,i = 0                    (loop closure, one per arm)
    f_s   = t + c                                                (the tracked point c)

The closure is written as the elbow-to-platform-joint distance, so the forearm's passive
joints do not appear. Deviations of a parallelogram from one (unequal rods, skewed
joints) tilt the platform slightly; they are not modelled: the pose has no rotation.

Parameters (mm and rad): ``b1_x .. b3_z`` (base joints, base frame), ``az_1``, ``el_1``
(actuator axes), ``theta0_1`` (zero offsets), ``arm_1``, ``forearm_1`` (lengths),
``p1_x .. p3_z`` (platform joints, platform frame), ``c_x, c_y, c_z`` (the tracked point,
platform frame): 36.

Gauges (12 directions no reading sees): the platform only translates, so each platform
joint is seen only relative to its base joint, through p_i - b_i (``platform joints``:
δb_i = δp_i = v_i, 9 directions), and the platform frame's origin is a choice
(``platform frame``: δp_i = δc = v, 3). A minimal fix (``GAUGE_FIX``): the platform joints
and the tracked point at nominal (their deviations then show in the base joints).

Built from a model file (``kind = "delta"``, keys in ``OPTIONAL``) or from ``DEFAULT``, the
default geometry of the built-in ``delta``. Angles in model files are in degrees.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import sympy as sp
from redcal.estimation.boxes import box_corners, box_samples
from redcal.estimation.config import (
    array_key,
    check_ranges,
    deviation_key,
    family_config,
    number_key,
    sensor_names_key,
    tolerance_keys,
)
from redcal.estimation.errors import InputError
from redcal.estimation.gauges import Gauge
from redcal.estimation.mechanism import Mechanism, Parameter

# The default delta: base joints on a 100 mm circle at 0, 120, 240 deg (actuator axes
# tangential, horizontal), 250 mm arms, 600 mm forearms, platform joints on a 40 mm circle
# at the same angles, platform 600 mm below the base at home, one tracked reflector 30 mm
# below the platform centre. Workspace (about home): ±150 mm in x and y, ±100 mm in z;
# actuator travel -40 .. 90 deg below the horizontal. Coordinates rounded to the micrometre.
DEFAULT = {
    "kind": "delta",
    "name": "delta",
    "base": [[100.0, 0.0, 0.0], [-50.0, 86.603, 0.0], [-50.0, -86.603, 0.0]],
    "axes": [[0.0, 0.0], [120.0, 0.0], [240.0, 0.0]],
    "zero": [0.0, 0.0, 0.0],
    "arms": [250.0, 250.0, 250.0],
    "forearms": [600.0, 600.0, 600.0],
    "platform": [[40.0, 0.0, 0.0], [-20.0, 34.641, 0.0], [-20.0, -34.641, 0.0]],
    "point": [0.0, 0.0, -30.0],
    "home": [0.0, 0.0, -600.0],
    "workspace": [[-150.0, 150.0], [-150.0, 150.0], [-100.0, 100.0]],
    "travel": [-40.0, 90.0],
    "tolerance": {
        "base": 0.05,
        "axes": 5e-4,
        "zero": 1e-3,
        "arms": 0.05,
        "forearms": 0.05,
        "platform": 0.05,
        "point": 0.1,
    },
    "sigma_motors": 2e-5,
    "sigma_tracker": 1e-3,
    "deviation_seed": 11,
}
OPTIONAL = (*(k for k in DEFAULT if k != "kind"), "sensors", "description")
TOLERANCE_KEYS = tuple(DEFAULT["tolerance"])
GAUGE_FIX = (*(f"p{i}_{a}" for i in (1, 2, 3) for a in "xyz"), "c_x", "c_y", "c_z")
ARM = ("b{i}_x", "b{i}_y", "b{i}_z", "az_{i}", "el_{i}", "theta0_{i}", "arm_{i}", "forearm_{i}")


def _split(g: np.ndarray) -> dict[str, np.ndarray]:
    """The geometry g (n_g,) as arrays: b (3, 3), az, el, theta0, arm, forearm (3,),
    p (3, 3), c (3,)."""
    arms = g[:24].reshape(3, 8)
    return dict(
        b=arms[:, :3],
        az=arms[:, 3],
        el=arms[:, 4],
        theta0=arms[:, 5],
        arm=arms[:, 6],
        forearm=arms[:, 7],
        p=g[24:33].reshape(3, 3),
        c=g[33:36],
    )


def _angles(g: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Arm angles theta_i (K, 3) below h_i that put each elbow at its forearm's length from
    the platform joint t + p_i: with d = t + p_i - b_i, |d - L (cos theta h - sin theta v)|
    = L_f is A cos theta + B sin theta = C, A = 2 L d.h, B = -2 L d.v,
    C = |d|^2 + L^2 - L_f^2; the branch with the elbow outwards. NaN where unreachable."""
    s = _split(g)
    h = np.stack([np.cos(s["az"]), np.sin(s["az"]), np.zeros(3)], -1)
    v = np.stack(
        [np.sin(s["az"]) * np.sin(s["el"]), -np.cos(s["az"]) * np.sin(s["el"]), np.cos(s["el"])],
        -1,
    )
    d = positions[:, None, :] + s["p"][None] - s["b"][None]
    L, Lf = s["arm"], s["forearm"]
    A = 2 * L * np.einsum("kij,ij->ki", d, h)
    B = -2 * L * np.einsum("kij,ij->ki", d, v)
    C = np.einsum("kij,kij->ki", d, d) + L**2 - Lf**2
    with np.errstate(invalid="ignore"):
        return np.arctan2(B, A) - np.arccos(C / np.hypot(A, B))


def from_config(config: dict, source: Path) -> Mechanism:
    """The delta robot a model file describes (``kind = "delta"``); keys not given take the
    values of ``DEFAULT``. ``source`` is the file, named in errors."""
    cfg = family_config(config, DEFAULT, OPTIONAL, TOLERANCE_KEYS, source)
    base = array_key(cfg, "base", (3, 3), source)
    axes = np.radians(array_key(cfg, "axes", (3, 2), source))
    zero = np.radians(array_key(cfg, "zero", (3,), source))
    arms = array_key(cfg, "arms", (3,), source)
    forearms = array_key(cfg, "forearms", (3,), source)
    platform = array_key(cfg, "platform", (3, 3), source)
    point = array_key(cfg, "point", (3,), source)
    home = array_key(cfg, "home", (3,), source)
    box = array_key(cfg, "workspace", (3, 2), source)
    travel = np.radians(array_key(cfg, "travel", (2,), source))
    check_ranges(box, travel, source)
    if np.any(arms <= 0) or np.any(forearms <= 0):
        raise InputError(f"{source}: keys 'arms' and 'forearms' must be positive lengths")
    tol = tolerance_keys(cfg, TOLERANCE_KEYS, source)
    sigma_motors, sigma_tracker = (
        number_key(cfg, k, source) for k in ("sigma_motors", "sigma_tracker")
    )

    pars = []
    for i in range(3):
        n = i + 1
        values = (*base[i], *axes[i], zero[i], arms[i], forearms[i])
        units = ("mm",) * 3 + ("rad",) * 3 + ("mm",) * 2
        tols = (tol["base"],) * 3 + (tol["axes"],) * 2 + (tol["zero"], tol["arms"], tol["forearms"])
        descr = (
            *(f"base joint {n}, {a}" for a in "xyz"),
            f"actuator axis {n}: azimuth of the arm's zero direction",
            f"actuator axis {n}: tilt",
            f"zero offset of actuator {n}",
            f"arm {n} length (axis to elbow)",
            f"forearm {n} length (elbow to platform joint)",
        )
        for name, value, unit, t, text in zip(ARM, values, units, tols, descr, strict=True):
            pars.append(Parameter(name.format(i=n), float(value), unit, t, text))
    for i, row in enumerate(platform, 1):
        for a, value in zip("xyz", row, strict=True):
            pars.append(
                Parameter(
                    f"p{i}_{a}", float(value), "mm", tol["platform"], f"platform joint {i}, {a}"
                )
            )
    for a, value in zip("xyz", point, strict=True):
        pars.append(
            Parameter(f"c_{a}", float(value), "mm", tol["point"], f"tracked point, {a} (platform)")
        )
    pars = tuple(pars)
    nominal = np.array([p.nominal for p in pars])

    pose = sp.symbols("x y z")
    q = sp.symbols("q1:4")
    g = sp.symbols([p.name for p in pars])
    t = sp.Matrix(pose)
    f_c = []
    for i in range(3):
        bx, by, bz, az, el, theta0, L, Lf = g[8 * i : 8 * i + 8]
        theta = q[i] + theta0
        h = sp.Matrix([sp.cos(az), sp.sin(az), 0])
        v = sp.Matrix([sp.sin(az) * sp.sin(el), -sp.cos(az) * sp.sin(el), sp.cos(el)])
        elbow = sp.Matrix([bx, by, bz]) + L * (sp.cos(theta) * h - sp.sin(theta) * v)
        forearm = t + sp.Matrix(g[24 + 3 * i : 27 + 3 * i]) - elbow
        f_c.append(sp.sqrt(forearm.dot(forearm)) - Lf)
    tracked = t + sp.Matrix(g[33:36])
    sensors = sensor_names_key(config, ("x", "y", "z"), source)
    actuators = ("motor1", "motor2", "motor3")

    # the workspace box must be reachable within the travel (checked on a 5^3 grid of it at
    # the nominal geometry: the angles are not monotonic in x and y); the reference ranges
    # (grids, random settings) are the angles over the inner half of the box, whose corners
    # in angle space stay inside the reachable region.
    workspace = home[:, None] + box
    axes5 = [np.linspace(lo, hi, 5) for lo, hi in workspace]
    dense = np.stack(np.meshgrid(*axes5, indexing="ij"), -1).reshape(-1, 3)
    reach = _angles(nominal, dense) - zero
    if not np.all(np.isfinite(reach)):
        raise InputError(f"{source}: the forearms cannot reach all of the 'workspace'")
    if np.any(reach < travel[0]) or np.any(reach > travel[1]):
        raise InputError(
            f"{source}: the workspace needs actuator angles outside the 'travel' "
            f"{np.degrees(travel).round(6).tolist()} deg"
        )
    inner = _angles(nominal, box_corners((workspace + home[:, None]) / 2)) - zero
    ranges = np.column_stack([inner.min(0), inner.max(0)])
    limits = np.tile(travel, (3, 1))
    deviation = deviation_key(cfg, pars)

    # (n_g, 9): δb_i = δp_i = e_k for each arm i and axis k
    platform_joints = Gauge(
        "units", {"columns": [[8 * i + k, 24 + 3 * i + k] for i in range(3) for k in range(3)]}
    )
    # (n_g, 3): δp_i = δc = e_k (base, axes and lengths unchanged)
    platform_frame = Gauge("rigid", {"rows": range(24, 36), "keep": range(3)})

    return Mechanism(
        name=str(cfg["name"]),
        p=pose,
        q_a=q,
        q_c=(),
        parameters=pars,
        g=tuple(g),
        f_c=sp.Matrix(f_c),
        f_s=tracked,
        actuator_names=actuators,
        sensor_names=sensors,
        actuator_ranges=ranges,
        actuator_limits=limits,
        p0=home,
        q_c0=[],
        description=str(cfg.get("description", "Clavel delta robot, inverse type")),
        tool=tracked,
        scenario=dict(
            deviation=deviation,
            sigma_a=sigma_motors,
            sigma_s=sigma_tracker,
            grid=5,
            workspace=workspace,
            seed=int(cfg["deviation_seed"]),
        ),
        reading_units=("rad",) * 3 + ("mm",) * 3,
        groups={"motors": actuators, "tracker": sensors},
        gauges={"platform joints": platform_joints, "platform frame": platform_frame},
        parameter_sets={
            "gauge fixed": tuple(n for n in (p.name for p in pars) if n not in GAUGE_FIX)
        },
    )


def motor_angles(
    model: Mechanism, positions: np.ndarray, g: np.ndarray | None = None
) -> np.ndarray:
    """The closed-form inverse: actuator readings q_i = theta_i - theta0_i (K, 3, rad) of
    platform positions (K, 3) (mm) at geometry g (default nominal); NaN where a forearm
    cannot reach."""
    g = model.nominal if g is None else np.asarray(g, float)
    positions = np.atleast_2d(np.asarray(positions, float))
    return _angles(g, positions) - _split(g)["theta0"]


def workspace_poses(
    model: Mechanism, K: int, seed: int | None = 0, corners: bool = False
) -> np.ndarray:
    """K platform positions (K, 3) drawn uniformly over the model's workspace box (``scenario
    ["workspace"]``, absolute, mm); ``corners=True`` puts its 8 corners first."""
    return box_samples(model.scenario["workspace"], K, seed, corners)


def workspace_settings(
    model: Mechanism, K: int, seed: int | None = 0, g: np.ndarray | None = None
) -> np.ndarray:
    """Actuator settings (K, 3) of K random positions in the workspace box (closed-form
    inverse at g, default nominal): reachable settings for grids, designs and tests."""
    return motor_angles(model, workspace_poses(model, K, seed), g)
