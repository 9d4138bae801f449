"""The 6-6 Gough-Stewart platform (hexapod): six prismatic legs between base joints b_i and
platform joints a_i, the paper's inverse type (closed-form inverse, numerical forward).

Pose p = (x, y, z, rx, ry, rz): the platform frame's origin t in the base frame (mm) and
its orientation R = Rz(rz) Ry(ry) Rx(rx) (rad). Leg i reads q_i, with its zero length l0_i:

    f_c,i = |t + R a_i - b_i| - (q_i + l0_i) = 0        (loop closure, one per leg)
    f_s   = t + R c_j                                     (tracked points c_j, platform frame)
    f_s   = (t + R c, rx, ry, rz)                         (measure = "pose")

Parameters (mm): ``b1_x .. b6_z`` (base joints, base frame), ``a1_x .. a6_z`` (platform
joints, platform frame), ``l0_1 .. l0_6`` (leg zero lengths) and the tracked point(s)
``c_x, c_y, c_z`` (several: ``c1_x``, ...): 45 with one tracked point.

Gauge: with sensors on the platform only, the platform frame is a choice no reading can
see. A rigid motion of all a_i and c_j (δa = ω × a + v) compensated by the pose leaves
every reading unchanged: 6 null directions, declared as the gauge ``platform frame``
(``measure = "pose"`` reads the platform's orientation, leaving the 3 translations). A
minimal fix (``GAUGE_FIX``): three coordinates of a1, two of a2, one of a3; or a prior.

Built from a model file (``kind = "hexapod"``, keys in ``KEYS``) or from ``DEFAULT``, the
documented default geometry that the built-in model ``hexapod`` uses. Angles in model files
are in degrees.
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
from redcal.estimation.pointerror import consecutive
from redcal.estimation.rotations import rpy_matrix, rpy_matrix_symbolic
from redcal.estimation.tracked import check_points, point_parameters, point_tags, tracker_model

# The default hexapod: base joints in three pairs on a 150 mm circle (120 k ± 12 deg),
# platform joints in three pairs on a 100 mm circle (120 k ± 48 deg), leg i from base
# joint i to platform joint i (each base pair feeds two platform pairs: the usual crossed
# legs), platform 250 mm above the base at home, one tracked reflector 60 mm above the
# platform centre. Workspace (about home): ±25 mm in x and y, ±20 mm in z, ±12 deg about x
# and y, ±15 deg about z; leg travel ±75 mm about the home leg lengths (the zero lengths).
# Coordinates rounded to the micrometre (mm): base at -12, 12, 108, 132, 228, 252 deg,
# platform at -48, 48, 72, 168, 192, 288 deg.
DEFAULT = {
    "kind": "hexapod",
    "name": "hexapod",
    "base": [
        [146.722, -31.187, 0.0],
        [146.722, 31.187, 0.0],
        [-46.353, 142.658, 0.0],
        [-100.369, 111.472, 0.0],
        [-100.369, -111.472, 0.0],
        [-46.353, -142.658, 0.0],
    ],
    "platform": [
        [66.913, -74.314, 0.0],
        [66.913, 74.314, 0.0],
        [30.902, 95.106, 0.0],
        [-97.815, 20.791, 0.0],
        [-97.815, -20.791, 0.0],
        [30.902, -95.106, 0.0],
    ],
    "home": [0.0, 0.0, 250.0, 0.0, 0.0, 0.0],
    "points": [[0.0, 0.0, 60.0]],
    "measure": "points",
    "workspace": [
        [-25.0, 25.0],
        [-25.0, 25.0],
        [-20.0, 20.0],
        [-12.0, 12.0],
        [-12.0, 12.0],
        [-15.0, 15.0],
    ],
    "travel": [-75.0, 75.0],
    "tolerance": {"base": 0.05, "platform": 0.05, "leg_zero": 0.05, "points": 0.1},
    "sigma_legs": 1e-3,
    "sigma_tracker": 1e-3,
    "deviation_seed": 8,
}
OPTIONAL = (
    "name",
    "base",
    "platform",
    "leg_zero",
    "home",
    "points",
    "measure",
    "sensors",
    "workspace",
    "travel",
    "tolerance",
    "sigma_legs",
    "sigma_tracker",
    "deviation_seed",
    "description",
)
TOLERANCE_KEYS = ("base", "platform", "leg_zero", "points")
GAUGE_FIX = ("a1_x", "a1_y", "a1_z", "a2_x", "a2_z", "a3_z")  # a minimal platform-frame fix


def _leg_lengths(base, platform, poses) -> np.ndarray:
    """|t + R a_i - b_i| for poses (K, 6) with angles in rad: (K, 6)."""
    R = rpy_matrix(poses[:, 3:])
    legs = poses[:, None, :3] + np.einsum("kij,nj->kni", R, platform) - base[None]
    return np.linalg.norm(legs, axis=2)


def from_config(config: dict, source: Path) -> Mechanism:
    """The hexapod a model file describes (``kind = "hexapod"``); keys not given take the
    values of ``DEFAULT``. ``source`` is the file, named in errors."""
    cfg = family_config(config, DEFAULT, OPTIONAL, TOLERANCE_KEYS, source)
    base = array_key(cfg, "base", (6, 3), source)
    platform = array_key(cfg, "platform", (6, 3), source)
    home = array_key(cfg, "home", (6,), source)
    home = np.concatenate([home[:3], np.radians(home[3:])])
    points = array_key(cfg, "points", (-1, 3), source)
    box = array_key(cfg, "workspace", (6, 2), source)
    travel = array_key(cfg, "travel", (2,), source)
    check_ranges(box, travel, source)
    l_home = _leg_lengths(base, platform, home[None])[0]
    l0 = array_key(cfg, "leg_zero", (6,), source) if "leg_zero" in config else l_home
    measure = cfg["measure"]
    if measure not in ("points", "pose"):
        raise InputError(f"{source}: key 'measure' must be 'points' or 'pose', got {measure!r}")
    check_points(points, measure, source)
    tol = tolerance_keys(cfg, TOLERANCE_KEYS, source)
    sigma_legs, sigma_tracker = (
        number_key(cfg, k, source) for k in ("sigma_legs", "sigma_tracker")
    )

    # parameters: b (18), a (18), l0 (6), c (3 per tracked point)
    pars = []
    for what, xyz, t, descr in (
        ("b", base, tol["base"], "base"),
        ("a", platform, tol["platform"], "platform"),
    ):
        for i, row in enumerate(xyz, 1):
            for axis, v in zip("xyz", row, strict=True):
                pars.append(
                    Parameter(f"{what}{i}_{axis}", float(v), "mm", t, f"{descr} joint {i}, {axis}")
                )
    for i, v in enumerate(l0, 1):
        pars.append(
            Parameter(f"l0_{i}", float(v), "mm", tol["leg_zero"], f"zero length of leg {i}")
        )
    pars = tuple(pars + point_parameters(points, tol["points"]))

    pose = sp.symbols("x y z rx ry rz")
    q = sp.symbols("q1:7")
    g = sp.symbols([p.name for p in pars])
    t = sp.Matrix(pose[:3])
    R = rpy_matrix_symbolic(*pose[3:])
    b = [sp.Matrix(g[3 * i : 3 * i + 3]) for i in range(6)]
    a = [sp.Matrix(g[18 + 3 * i : 18 + 3 * i + 3]) for i in range(6)]
    l0s = g[36:42]
    cs = [sp.Matrix(g[42 + 3 * j : 45 + 3 * j]) for j in range(len(points))]
    legs = [t + R * a[i] - b[i] for i in range(6)]
    f_c = sp.Matrix([sp.sqrt(leg.dot(leg)) - (q[i] + l0s[i]) for i, leg in enumerate(legs)])
    tracked = [t + R * c for c in cs]
    f_s, sensors = tracker_model(tracked, pose, measure)
    sensors = sensor_names_key(config, sensors, source)
    actuators = tuple(f"leg{i}" for i in range(1, 7))

    # the workspace box must stay inside the leg travel (checked at its 64 corners, at the
    # nominal geometry). The reference leg ranges (grids, random settings) are the legs over
    # the inner half of the box: a box in leg space reaches poses far outside the pose box
    # at its corners (tens of degrees), and beyond the half box the forward kinematics
    # fail there. Realistic pose sets come from workspace_settings.
    workspace = home[:, None] + np.concatenate([box[:3], np.radians(box[3:])])
    limits = np.column_stack([np.full(6, travel[0]), np.full(6, travel[1])])
    reach = _leg_lengths(base, platform, box_corners(workspace)) - l0
    inner = _leg_lengths(base, platform, box_corners((workspace + home[:, None]) / 2)) - l0
    ranges = np.column_stack([inner.min(0), inner.max(0)])
    if np.any(reach.min(0) < limits[:, 0]) or np.any(reach.max(0) > limits[:, 1]):
        raise InputError(
            f"{source}: the workspace needs leg readings outside the 'travel' {travel.tolist()}"
        )
    deviation = deviation_key(cfg, pars)
    n_points = len(points)
    rotations = measure != "pose"

    moved = np.concatenate([np.arange(18, 36), np.arange(42, 42 + 3 * n_points)])

    # the platform-frame gauge at g: columns v_x, v_y, v_z, w_x, w_y, w_z of δa_i = ω × a_i
    # + v and δc_j = ω × c_j + v (b and l0 unchanged); only the three translations when the
    # platform's orientation is read
    platform_frame = Gauge("rigid", {"rows": moved, "keep": range(6 if rotations else 3)})

    return Mechanism(
        name=str(cfg["name"]),
        p=pose,
        q_a=q,
        q_c=(),
        parameters=pars,
        g=tuple(g),
        f_c=f_c,
        f_s=f_s,
        actuator_names=actuators,
        sensor_names=sensors,
        actuator_ranges=ranges,
        actuator_limits=limits,
        p0=home,
        q_c0=[],
        description=str(
            cfg.get("description", "6-6 Gough-Stewart platform (hexapod), inverse type")
        ),
        tool=tracked[0],
        scenario=dict(
            deviation=deviation,
            sigma_a=sigma_legs,
            sigma_s=sigma_tracker,
            grid=2,
            workspace=workspace,
            seed=int(cfg["deviation_seed"]),
        ),
        groups={"legs": actuators, "tracker": sensors},
        tracked_points=consecutive(
            sensors, [f"c{t}" for t in point_tags(len(points))[: 1 if measure == "pose" else None]]
        ),
        gauges={"platform frame": platform_frame},
        parameter_sets={
            "gauge fixed": tuple(n for n in (p.name for p in pars) if n not in GAUGE_FIX)
        },
    )


def leg_readings(model: Mechanism, poses: np.ndarray, g: np.ndarray | None = None) -> np.ndarray:
    """The closed-form inverse: leg readings q_i = |t + R a_i - b_i| - l0_i (K, 6) of poses
    (K, 6) (mm, rad) at geometry g (default nominal)."""
    g = model.nominal if g is None else np.asarray(g, float)
    poses = np.atleast_2d(np.asarray(poses, float))
    return _leg_lengths(g[:18].reshape(6, 3), g[18:36].reshape(6, 3), poses) - g[36:42]


def workspace_poses(
    model: Mechanism, K: int, seed: int | None = 0, corners: bool = False
) -> np.ndarray:
    """K poses (K, 6) drawn uniformly over the model's workspace box (``scenario
    ["workspace"]``, absolute, mm and rad); ``corners=True`` puts its 64 corners first
    (then at least 64 poses)."""
    return box_samples(model.scenario["workspace"], K, seed, corners)


def workspace_settings(
    model: Mechanism, K: int, seed: int | None = 0, g: np.ndarray | None = None
) -> np.ndarray:
    """Leg settings (K, 6) of K random poses in the workspace box (closed-form inverse at g,
    default nominal): reachable settings for grids, designs and tests."""
    return leg_readings(model, workspace_poses(model, K, seed), g)
