"""The 3-PRS tripod: three actuated sliders on rails, a revolute joint at each slider, a leg
of fixed length from it to a spherical joint on the platform. Three platform DoF (z and two
tilts); the other three (x, y and the rotation about z) are parasitic motions that the
legs' planes impose: the mixed type of the paper (closed-form inverse of the sliders from a
pose, numerical forward).

Pose p = (x, y, z, rx, ry, rz): the platform frame's origin t in the base frame (mm) and
R = Rz(rz) Ry(ry) Rx(rx) (rad), the full 6-D pose. Leg i: rail foot r_i = (r_i_x, r_i_y, 0)
(where the rail crosses the base plane), rail direction u_i = (u_i_x, u_i_y, sqrt(1 - u_i_x^2
- u_i_y^2)), slider s_i = r_i + (q_i + q0_i) u_i at reading q_i, revolute axis w_i = (cos az
cos el, sin az cos el, sin el), leg length L_i, spherical joint a_i (platform frame). With
d_i = t + R a_i - s_i, two loop closures per leg (six rows for six pose unknowns plus three
actuators: 3 DoF; the revolute's angle is eliminated, no reading sees it):

    f_c,2i   = |d_i| - L_i = 0           (the leg's length)
    f_c,2i+1 = w_i . d_i = 0             (the spherical joint in the leg's plane)

Sensors (key ``measure``):

    "points"  f_s = t + R c_j                          (tracked points c_j, platform frame)
    "pose"    f_s = (t + R c, rx, ry, rz)
    "probes"  f_s,j = n . (t - m_j) / n_z - o_j        (the paper's style: distance probes
                                                        at m_j = (m_j_x, m_j_y, 0) reading
                                                        along z to the platform's face,
                                                        n = R e_z, zero offsets o_j)

For probes the platform frame is chosen so that the probed face is its z = 0 plane.

Parameters (mm; rail directions as direction cosines and revolute axes in rad): ``r1_x``,
``r1_y``, ``u1_x``, ``u1_y``, ``q0_1``, ``w1_az``, ``w1_el``, ``L_1`` (per leg, 8),
``a1_x .. a3_z``, then the sensors' ``c_x, c_y, c_z`` (``c1_x``, ... for several points) or
``m1_x, m1_y, o_1`` per probe: 36 with one tracked point, 42 with three probes. The rail feet,
leg lengths and axis azimuths are optional (``extra``, see ``WEAK``): the default set is 24
with one tracked point.

Gauge: the sensors see the platform, never its frame. A rigid motion of everything on the
platform (δa = ω × a + v, δc = ω × c + v) compensated by the pose leaves every reading
unchanged: the gauge ``platform frame``, 6 directions for points, 3 for a pose (v), 3 for
probes (the face fixes z and the tilts: v_x, v_y, ω_z). Probes read distances only, so for
them the base frame is one too (``base frame``: x, y, height and rotation about z of rails,
axes and probes together; 4 directions with the rail feet free, the height alone in the
default set). Minimal fixes: ``GAUGE_FIX``.

Built from a model file (``kind = "tripod"``, keys in ``OPTIONAL``) or from ``DEFAULT``, the
default geometry of the built-in ``tripod``. Angles in model files are in degrees.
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

# The default tripod: three vertical rails on a 150 mm circle at 90, 210, 330 deg, the
# revolute axes tangential (each leg swings in its rail's radial plane), 200 mm legs to
# spherical joints on an 80 mm circle of the platform at the same angles, platform 300 mm
# above the base at home (legs about 20 deg from vertical). Workspace (about home): ±20 mm in
# z, ±8 deg about x and y; slider travel ±60 mm about home (readings 0 there). Sensors: one
# tracked reflector 50 mm above the platform centre (``measure = "probes"``: three probes
# on a 50 mm circle at 30, 150, 270 deg, between the legs). Coordinates rounded to the
# micrometre (mm).
DEFAULT = {
    "kind": "tripod",
    "name": "tripod",
    "rails": [[0.0, 150.0], [-129.904, -75.0], [129.904, -75.0]],
    "rail_directions": [[0.0, 0.0, 1.0]] * 3,
    "axes": [[-1.0, 0.0, 0.0], [0.5, -0.8660254037844386, 0.0], [0.5, 0.8660254037844386, 0.0]],
    "legs": [200.0, 200.0, 200.0],
    "platform": [[0.0, 80.0, 0.0], [-69.282, -40.0, 0.0], [69.282, -40.0, 0.0]],
    "home": [300.0, 0.0, 0.0],
    "points": [[0.0, 0.0, 50.0]],
    "probes": [[43.301, 25.0], [-43.301, 25.0], [0.0, -50.0]],
    "measure": "points",
    "workspace": [[-20.0, 20.0], [-8.0, 8.0], [-8.0, 8.0]],
    "travel": [-60.0, 60.0],
    "tolerance": {
        "rails": 0.05,
        "rail_directions": 2e-4,
        "slider_zero": 0.05,
        "axes": 1e-3,
        "legs": 0.02,
        "platform": 0.05,
        "points": 0.1,
        "probes": 0.1,
    },
    "sigma_sliders": 1e-3,
    "sigma_sensors": 1e-3,
    "deviation_seed": 3,
}
OPTIONAL = (
    *(k for k in DEFAULT if k != "kind"),
    "slider_zero",
    "probe_zero",
    "sensors",
    "description",
)
TOLERANCE_KEYS = tuple(DEFAULT["tolerance"])
# minimal gauge fixes, by measure: a1 fixes the platform frame's translations, a2_z and
# a3_z its tilts, a2_x its rotation about z (a2 - a1 is not along x); for probes r1 fixes
# the base frame's x and y, r2_x its rotation about z (with the optional rail feet free)
# and q0_1 its height
GAUGE_FIX = {
    "points": ("a1_x", "a1_y", "a1_z", "a2_x", "a2_z", "a3_z"),
    "pose": ("a1_x", "a1_y", "a1_z"),
    "probes": ("a1_x", "a1_y", "a2_x", "r1_x", "r1_y", "r2_x", "q0_1"),
}
# Optional parameters (not in the default set): the leg lengths, the revolute axes'
# azimuths and the rail feet. The joints move nearly along the rails (radially 0.8 mm over
# ±8 deg of tilt), so these are nearly indistinguishable from the slider zeros and the
# platform joints (with all of them free, six singular values are 1e-7 of the largest,
# growing with the fourth power of the tilt range; the rail feet's std is then still ten
# times their tolerance). Measured before assembly, they are held; ``--extra-params`` frees
# them, best with the tolerance prior.
WEAK = ("L_{i}", "w{i}_az", "r{i}_x", "r{i}_y")
LEG = ("r{i}_x", "r{i}_y", "u{i}_x", "u{i}_y", "q0_{i}", "w{i}_az", "w{i}_el", "L_{i}")


def _unit_rows(a: np.ndarray, key: str, source) -> np.ndarray:
    norm = np.linalg.norm(a, axis=1, keepdims=True)
    if np.any(norm < 1e-9):
        raise InputError(f"{source}: key {key!r} has a zero direction")
    return a / norm


# closed form, numpy -------------------------------------------------------------------
class Geometry:
    """The tripod's geometry g as arrays (numpy), for the closed-form inverse."""

    def __init__(self, g: np.ndarray) -> None:
        legs = np.asarray(g[:24], float).reshape(3, 8)
        self.r = np.column_stack([legs[:, :2], np.zeros(3)])
        self.u = np.column_stack([legs[:, 2:4], np.sqrt(1 - (legs[:, 2:4] ** 2).sum(1))])
        self.q0 = legs[:, 4]
        az, el = legs[:, 5], legs[:, 6]
        self.w = np.column_stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        self.L = legs[:, 7]
        self.a = np.asarray(g[24:33], float).reshape(3, 3)

    def joints(self, poses: np.ndarray) -> np.ndarray:
        """Spherical joint centres t + R a_i (K, 3, 3) in the base frame."""
        R = rpy_matrix(poses[:, 3:])
        return poses[:, None, :3] + np.einsum("kij,nj->kni", R, self.a)

    def sliders(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The closed-form inverse: slider readings q_i (K, 3) at which leg i reaches its
        joint (|P - r - λ u| = L, the lower root: the slider below the joint), and the plane
        residuals w_i . d_i (K, 3), zero where the pose is reachable."""
        P = self.joints(np.atleast_2d(np.asarray(poses, float)))
        e = P - self.r
        ue = np.einsum("kni,ni->kn", e, self.u)
        lam = ue - np.sqrt(ue**2 - (e**2).sum(2) + self.L**2)
        d = e - lam[..., None] * self.u
        return lam - self.q0, np.einsum("kni,ni->kn", d, self.w)

    def reach(self, task: np.ndarray, iterations: int = 30) -> tuple[np.ndarray, np.ndarray]:
        """Sliders q (K, 3) and full poses p (K, 6) of platform states (z, rx, ry) (K, 3):
        the parasitic motions (x, y, rz) that put every spherical joint in its leg's plane,
        by Newton on the plane residuals of ``sliders`` (a 3 x 3 Jacobian by central
        differences), from no parasitic motion. ValueError where it does not converge."""
        task = np.atleast_2d(np.asarray(task, float))
        p = np.zeros((len(task), 6))
        p[:, [2, 3, 4]] = task
        free, h = [0, 1, 5], 1e-6
        for _ in range(iterations):
            r = self.sliders(p)[1]
            J = np.empty((len(p), 3, 3))
            for j, k in enumerate(free):
                dp = np.zeros(6)
                dp[k] = h
                J[:, :, j] = (self.sliders(p + dp)[1] - self.sliders(p - dp)[1]) / (2 * h)
            with np.errstate(invalid="ignore"):
                step = np.linalg.solve(J, -r[..., None])[..., 0]
            p[:, free] += step
            if not np.any(np.abs(step) > 1e-13):  # nan steps (out of reach) do not count
                break
        q, r = self.sliders(p)
        bad = ~(np.abs(r).max(axis=1) < 1e-9) | ~np.isfinite(q).all(axis=1)
        if bad.any():
            raise ValueError(f"{int(bad.sum())} platform state(s) out of the legs' reach")
        return q, p


# the model ----------------------------------------------------------------------------
def from_config(config: dict, source: Path) -> Mechanism:
    """The tripod a model file describes (``kind = "tripod"``); keys not given take the
    values of ``DEFAULT``. ``source`` is the file, named in errors."""
    cfg = family_config(config, DEFAULT, OPTIONAL, TOLERANCE_KEYS, source)
    measure = cfg["measure"]
    if measure not in GAUGE_FIX:
        raise InputError(
            f"{source}: key 'measure' must be 'points', 'pose' or 'probes', got {measure!r}"
        )
    rails = array_key(cfg, "rails", (3, 2), source)
    rail_dirs = _unit_rows(
        array_key(cfg, "rail_directions", (3, 3), source), "rail_directions", source
    )
    if np.any(rail_dirs[:, 2] <= 0.1):
        raise InputError(f"{source}: key 'rail_directions' must point upwards (z > 0)")
    axes = _unit_rows(array_key(cfg, "axes", (3, 3), source), "axes", source)
    if np.any(np.abs(np.einsum("ij,ij->i", axes, rail_dirs)) > 0.5):
        raise InputError(f"{source}: key 'axes': a revolute axis must be across its rail")
    legs = array_key(cfg, "legs", (3,), source)
    if np.any(legs <= 0):
        raise InputError(f"{source}: key 'legs' must hold positive lengths")
    platform = array_key(cfg, "platform", (3, 3), source)
    home = array_key(cfg, "home", (3,), source)
    box = array_key(cfg, "workspace", (3, 2), source)
    travel = array_key(cfg, "travel", (2,), source)
    check_ranges(box, travel, source)
    points = array_key(cfg, "points", (-1, 3), source)
    probes = array_key(cfg, "probes", (-1, 2), source)
    check_points(points, measure, source)
    if measure == "probes" and len(probes) < 1:
        raise InputError(f"{source}: key 'probes' needs at least one probe")
    tol = tolerance_keys(cfg, TOLERANCE_KEYS, source)
    sigma_sliders, sigma_sensors = (
        number_key(cfg, k, source) for k in ("sigma_sliders", "sigma_sensors")
    )
    home = np.array([0.0, 0.0, home[0], *np.radians(home[1:]), 0.0])
    box = home[[2, 3, 4], None] + np.concatenate([box[:1], np.radians(box[1:])])

    # parameters: 8 per leg, the platform joints, the sensors'
    az = np.arctan2(axes[:, 1], axes[:, 0])
    el = np.arcsin(np.clip(axes[:, 2], -1, 1))
    leg_values = np.column_stack([rails, rail_dirs[:, :2], np.zeros(3), az, el, legs])
    units = ("mm", "mm", "rad", "rad", "mm", "rad", "rad", "mm")
    tols = (tol["rails"],) * 2 + (tol["rail_directions"],) * 2 + (tol["slider_zero"],)
    tols += (tol["axes"],) * 2 + (tol["legs"],)
    what = (
        "rail foot x",
        "rail foot y",
        "rail direction x (direction cosine)",
        "rail direction y (direction cosine)",
        "slider position on the rail at reading 0",
        "revolute axis azimuth",
        "revolute axis elevation",
        "leg length",
    )
    pars = []
    for i, row in enumerate(leg_values, 1):
        for name, v, unit, t, descr in zip(LEG, row, units, tols, what, strict=True):
            extra = name in WEAK
            pars.append(Parameter(name.format(i=i), float(v), unit, t, f"{descr}, leg {i}", extra))
    for i, row in enumerate(platform, 1):
        for axis, v in zip("xyz", row, strict=True):
            pars.append(
                Parameter(
                    f"a{i}_{axis}", float(v), "mm", tol["platform"], f"spherical joint {i}, {axis}"
                )
            )
    n_legpars = len(pars)
    # zero offsets: the slider positions at home (readings 0 there) unless given
    try:
        q_home, home = Geometry(np.array([p.nominal for p in pars])).reach(home[[2, 3, 4]])
    except ValueError:
        raise InputError(
            f"{source}: the legs do not reach the home pose (check 'home', 'legs', 'platform')"
        ) from None
    home = home[0]
    q0 = array_key(cfg, "slider_zero", (3,), source) if "slider_zero" in config else q_home[0]
    for i in range(3):
        pars[8 * i + 4] = Parameter(
            f"q0_{i + 1}", float(q0[i]), "mm", tol["slider_zero"], pars[8 * i + 4].description
        )
    if measure == "probes":
        zero = home[2]  # readings 0 at home, a level platform
        o = array_key(cfg, "probe_zero", (len(probes),), source) if "probe_zero" in config else None
        for j, (mx, my) in enumerate(probes, 1):
            pars += [
                Parameter(f"m{j}_x", float(mx), "mm", tol["probes"], f"probe {j} x (base frame)"),
                Parameter(f"m{j}_y", float(my), "mm", tol["probes"], f"probe {j} y (base frame)"),
                Parameter(
                    f"o_{j}",
                    float(zero if o is None else o[j - 1]),
                    "mm",
                    tol["slider_zero"],
                    f"probe {j} zero offset (distance at reading 0)",
                ),
            ]
    else:
        pars += point_parameters(points, tol["points"])
    pars = tuple(pars)

    pose = sp.symbols("x y z rx ry rz")
    q = sp.symbols("q1:4")
    g = sp.symbols([p.name for p in pars])
    t = sp.Matrix(pose[:3])
    R = rpy_matrix_symbolic(*pose[3:])
    f_c = []
    for i in range(3):
        rx_, ry_, ux, uy, q0_i, az_i, el_i, L_i = g[8 * i : 8 * i + 8]
        u = sp.Matrix([ux, uy, sp.sqrt(1 - ux**2 - uy**2)])
        w = sp.Matrix([sp.cos(az_i) * sp.cos(el_i), sp.sin(az_i) * sp.cos(el_i), sp.sin(el_i)])
        a = sp.Matrix(g[24 + 3 * i : 27 + 3 * i])
        d = t + R * a - sp.Matrix([rx_, ry_, 0]) - (q[i] + q0_i) * u
        f_c += [sp.sqrt(d.dot(d)) - L_i, w.dot(d)]
    f_c = sp.Matrix(f_c)
    sensor_g = g[n_legpars:]
    if measure == "probes":
        n = R[:, 2]
        f_s = sp.Matrix(
            [
                n.dot(t - sp.Matrix([mx, my, 0])) / n[2] - o
                for mx, my, o in (sensor_g[3 * j : 3 * j + 3] for j in range(len(probes)))
            ]
        )
        tool = t
        default_sensors = tuple(f"probe{j}" for j in range(1, len(probes) + 1))
    else:
        tracked = [t + R * sp.Matrix(sensor_g[3 * j : 3 * j + 3]) for j in range(len(points))]
        tool = tracked[0]
        f_s, default_sensors = tracker_model(tracked, pose, measure)
    sensors = sensor_names_key(config, default_sensors, source)
    actuators = ("slider1", "slider2", "slider3")

    # The workspace box must stay inside the slider travel (checked at its 8 corners, at the
    # nominal geometry). The reference slider ranges (grids, random settings) are the
    # sliders over the inner half of the box: a box in slider space reaches tilts far
    # outside the state box at its corners (43 deg for the default's full box, 21 deg for
    # the half box). Realistic pose sets come from workspace_settings.
    nominal = Geometry(np.array([p.nominal for p in pars]))
    half = (box + home[[2, 3, 4], None]) / 2
    try:
        reach = nominal.reach(box_corners(box))[0]
        inner = nominal.reach(box_corners(half))[0]
    except ValueError:
        raise InputError(f"{source}: the legs do not reach the workspace's corners") from None
    if np.any(reach < travel[0]) or np.any(reach > travel[1]):
        raise InputError(
            f"{source}: the workspace needs slider readings outside the 'travel' {travel.tolist()}"
        )
    deviation = deviation_key(cfg, pars)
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
        actuator_ranges=np.column_stack([inner.min(0), inner.max(0)]),
        actuator_limits=np.column_stack([np.full(3, travel[0]), np.full(3, travel[1])]),
        p0=home,
        q_c0=[],
        description=str(cfg.get("description", "3-PRS tripod (z and two tilts), mixed type")),
        tool=tool,
        scenario=dict(
            deviation=deviation,
            sigma_a=sigma_sliders,
            sigma_s=sigma_sensors,
            grid=4,
            workspace=box,
            seed=int(cfg["deviation_seed"]),
        ),
        reading_units=("mm",) * 6 + ("rad",) * 3
        if measure == "pose"
        else ("mm",) * (3 + len(sensors)),
        groups={"sliders": actuators, "sensors": sensors},
        tracked_points=None  # dial probes read one coordinate each: no point
        if measure == "probes"
        else consecutive(
            sensors, [f"c{t}" for t in point_tags(len(points))[: 1 if measure == "pose" else None]]
        ),
        gauges={"platform frame": _platform_frame(measure, n_legpars, len(pars))}
        | ({"base frame": _base_frame(n_legpars)} if measure == "probes" else {}),
        parameter_sets={
            "gauge fixed": tuple(
                p.name for p in pars if not p.extra and p.name not in GAUGE_FIX[measure]
            ),
            "all, gauge fixed": tuple(p.name for p in pars if p.name not in GAUGE_FIX[measure]),
        },
    )


def _platform_frame(measure: str, start: int, n_g: int):
    """The platform-frame gauge at g: (n_g, k) columns of δa_i = ω × a_i + v (and δc_j =
    ω × c_j + v), v_x, v_y, v_z, ω_x, ω_y, ω_z for points; v for a pose; v_x, v_y, ω_z for
    probes (the probed face is the frame's z = 0 plane)."""
    keep = {"points": [0, 1, 2, 3, 4, 5], "pose": [0, 1, 2], "probes": [0, 1, 5]}[measure]

    rows = np.arange(24, 24 + 9)
    if measure != "probes":
        rows = np.concatenate([rows, np.arange(start, n_g)])

    return Gauge("rigid", {"rows": rows, "keep": keep})


def _base_frame(start: int):
    """The base-frame gauge of probes (``gauges._probed_base``): rails, axes and probes
    moved rigidly, v_x, v_y, v_z, ω_z, probes from entry ``start`` on."""
    return Gauge("probed base", {"start": start})


# kinematics and workspace -------------------------------------------------------------
def settings(
    model: Mechanism, task: np.ndarray, g: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Slider settings q (K, 3) and full poses p (K, 6) that reach the platform states task
    = (z, rx, ry) (K, 3) (mm, rad) at geometry g (default nominal), from the closed form
    (``Geometry.reach``), independently of the model's loop closure. ValueError where the
    legs cannot reach a state."""
    return Geometry(model.nominal if g is None else np.asarray(g, float)).reach(task)


def workspace_states(model: Mechanism, K: int, seed: int | None = 0) -> np.ndarray:
    """K platform states (z, rx, ry) (K, 3) drawn uniformly over the workspace box
    (``scenario["workspace"]``, absolute, mm and rad)."""
    return box_samples(model.scenario["workspace"], K, seed)


def workspace_settings(
    model: Mechanism, K: int, seed: int | None = 0, g: np.ndarray | None = None
) -> np.ndarray:
    """Slider settings (K, 3) of K random platform states in the workspace box at g (default
    nominal): reachable settings for grids, designs and tests."""
    return settings(model, workspace_states(model, K, seed), g)[0]


def slider_readings(model: Mechanism, poses: np.ndarray, g: np.ndarray | None = None) -> np.ndarray:
    """The closed-form inverse: slider readings (K, 3) of full poses (K, 6) at g (default
    nominal); the poses must be reachable (``plane_residuals`` zero)."""
    return Geometry(model.nominal if g is None else np.asarray(g, float)).sliders(poses)[0]


def plane_residuals(model: Mechanism, poses: np.ndarray, g: np.ndarray | None = None) -> np.ndarray:
    """w_i . d_i (K, 3) of full poses at g: how far each spherical joint is from its leg's
    plane (mm), with the sliders in closed form; zero for reachable poses."""
    return Geometry(model.nominal if g is None else np.asarray(g, float)).sliders(poses)[1]
