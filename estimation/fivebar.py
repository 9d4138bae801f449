"""The planar 5R five-bar: two actuated revolute joints at the base A_1, A_2, a proximal link
from each to a passive elbow B_i, a distal link from each elbow to the common end joint P.

Pose p = (x, y): the end joint P in the base frame (mm). Actuated angles θ_i = q_i + off_i
(rad, from the base frame's x axis), passive joints q_c = (φ_1, φ_2): the distal links'
absolute angles. Two loop closures per arm (four rows for six unknowns: 2 DoF):

    f_c,i = A_i + l_pi (cos θ_i, sin θ_i) + l_di (cos φ_i, sin φ_i) - P = 0

Metrology: a camera (or tracker) reads P in the plane, ``u, v``. By default its frame is the
base frame; with ``camera = true`` its pose in the base frame (``cam_x, cam_y, cam_rz``) is
estimated too, f_s = R(cam_rz)^T (P - cam), and the base frame becomes a gauge: a rigid
motion of the base joints and the camera together, with the zero offsets turning along
(δA = v + ω e_z × A, δcam = v + ω e_z × cam, δcam_rz = δoff_i = ω), leaves every reading
unchanged: 3 directions, fixed by the camera's pose (``GAUGE_FIX``) or a prior.
The camera's pose is then the ``registration`` parameter set: validate's and compare's
baseline is the camera registered to the readings, the mechanism nominal (without the camera
the baseline is the nominal geometry).

Parameters: ``A1_x, A1_y, A2_x, A2_y`` (base joints, mm), ``off_1, off_2`` (zero offsets,
rad), ``l_p1, l_p2`` (proximal links), ``l_d1, l_d2`` (distal links, mm): 10, and 13 with the
camera. The closed forms (inverse: each arm's elbow; forward: two circles' intersection) are
in ``inverse_angles`` and ``forward_points``; the working modes (elbows out) and the
assembly mode (P away from the base) are the default's.

Built from a model file (``kind = "fivebar"``, keys in ``OPTIONAL``) or from ``DEFAULT``, the
default geometry of the built-in ``fivebar``. Angles in model files are in degrees.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import sympy as sp
from redcal.estimation.boxes import box_samples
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

# The default five-bar: base joints 100 mm apart on the x axis, proximal links 150 mm,
# distal links 200 mm, elbows out (arm 1's to the left, arm 2's to the right), the end joint
# 250 mm in front of the base at home, readings 0 with the proximal links at 0 deg from x
# plus their home angles (zero offsets = the home angles). Workspace: ±60 mm in x and
# -50 .. +50 mm in y about home; encoders 2e-5 rad (19 bit), camera 5 um.
DEFAULT = {
    "kind": "fivebar",
    "name": "fivebar",
    "base": [[-50.0, 0.0], [50.0, 0.0]],
    "proximal": [150.0, 150.0],
    "distal": [200.0, 200.0],
    "home": [0.0, 250.0],
    "workspace": [[-60.0, 60.0], [-50.0, 50.0]],
    "travel": [-90.0, 90.0],
    "camera": False,
    "camera_pose": [0.0, 0.0, 0.0],
    "tolerance": {"base": 0.1, "links": 0.05, "zero": 1e-3, "camera_xy": 1.0, "camera_rz": 0.01},
    "sigma_encoders": 2e-5,
    "sigma_camera": 5e-3,
    "deviation_seed": 5,
}
OPTIONAL = (*(k for k in DEFAULT if k != "kind"), "zero", "sensors", "description")
TOLERANCE_KEYS = tuple(DEFAULT["tolerance"])
MODES = (1.0, -1.0)  # elbow of arm 1 counter-clockwise of A_1 -> P, arm 2's clockwise
GAUGE_FIX = ("cam_x", "cam_y", "cam_rz")  # with camera = true


# closed forms, numpy ------------------------------------------------------------------
def _split(g: np.ndarray):
    g = np.asarray(g, float)
    return g[:4].reshape(2, 2), g[4:6], g[6:8], g[8:10]


def inverse_angles(model: Mechanism, P: np.ndarray, g: np.ndarray | None = None) -> np.ndarray:
    """The closed-form inverse: encoder readings q (K, 2) that put the end joint at P (K, 2)
    (mm) at g (default nominal), elbows out; nan where an arm cannot reach."""
    return _inverse(model.nominal if g is None else g, P)


def _inverse(g: np.ndarray, P: np.ndarray) -> np.ndarray:
    A, off, l_p, l_d = _split(g)
    d = np.atleast_2d(np.asarray(P, float))[:, None, :] - A  # (K, 2 arms, 2)
    rho = np.linalg.norm(d, axis=2)
    psi = np.arctan2(d[..., 1], d[..., 0])
    with np.errstate(invalid="ignore"):
        gamma = np.arccos((l_p**2 + rho**2 - l_d**2) / (2 * l_p * rho))
    return psi + np.array(MODES) * gamma - off


def forward_points(model: Mechanism, q: np.ndarray, g: np.ndarray | None = None) -> np.ndarray:
    """The closed-form forward kinematics: the end joint P (K, 2) at encoder readings q (K, 2)
    at g (default nominal): the intersection of the distal links' circles about the elbows
    on the side away from the base (P left of B_1 -> B_2); nan where they do not meet."""
    A, off, l_p, l_d = _split(model.nominal if g is None else g)
    theta = np.atleast_2d(np.asarray(q, float)) + off
    B = A + l_p[:, None] * np.stack([np.cos(theta), np.sin(theta)], -1)  # (K, 2, 2)
    e = B[:, 1] - B[:, 0]
    c = np.linalg.norm(e, axis=1)
    a = (l_d[0] ** 2 - l_d[1] ** 2 + c**2) / (2 * c)
    with np.errstate(invalid="ignore"):
        h = np.sqrt(l_d[0] ** 2 - a**2)
    n = np.stack([-e[:, 1], e[:, 0]], -1) / c[:, None]  # e turned +90 deg
    return B[:, 0] + (a / c)[:, None] * e + h[:, None] * n


def workspace_points(model: Mechanism, K: int, seed: int | None = 0) -> np.ndarray:
    """K end-joint positions (K, 2) drawn uniformly over the workspace box (absolute, mm)."""
    return box_samples(model.scenario["workspace"], K, seed)


def workspace_settings(
    model: Mechanism, K: int, seed: int | None = 0, g: np.ndarray | None = None
) -> np.ndarray:
    """Encoder settings (K, 2) of K random end-joint positions in the workspace box (closed
    form at g, default nominal): reachable settings for grids, designs and tests."""
    return inverse_angles(model, workspace_points(model, K, seed), g)


# the model ----------------------------------------------------------------------------
def from_config(config: dict, source: Path) -> Mechanism:
    """The five-bar a model file describes (``kind = "fivebar"``); keys not given take the
    values of ``DEFAULT``. ``source`` is the file, named in errors."""
    cfg = family_config(config, DEFAULT, OPTIONAL, TOLERANCE_KEYS, source)
    base = array_key(cfg, "base", (2, 2), source)
    l_p = array_key(cfg, "proximal", (2,), source)
    l_d = array_key(cfg, "distal", (2,), source)
    if np.any(l_p <= 0) or np.any(l_d <= 0):
        raise InputError(f"{source}: keys 'proximal' and 'distal' must hold positive lengths")
    home = array_key(cfg, "home", (2,), source)
    box = array_key(cfg, "workspace", (2, 2), source)
    travel = np.radians(array_key(cfg, "travel", (2,), source))
    check_ranges(box, travel, source)
    camera = cfg["camera"]
    if not isinstance(camera, bool):
        raise InputError(f"{source}: key 'camera' must be true or false, got {camera!r}")
    cam = array_key(cfg, "camera_pose", (3,), source)
    tol = tolerance_keys(cfg, TOLERANCE_KEYS, source)
    sigma_encoders, sigma_camera = (
        number_key(cfg, k, source) for k in ("sigma_encoders", "sigma_camera")
    )
    box = home[:, None] + box

    # zero offsets: the home angles (readings 0 at home) unless given
    geometry = np.concatenate([base.ravel(), np.zeros(2), l_p, l_d])
    theta_home = _inverse(geometry, home[None])[0]
    if not np.all(np.isfinite(theta_home)):
        raise InputError(f"{source}: the arms do not reach the home point {home.tolist()}")
    off = np.radians(array_key(cfg, "zero", (2,), source)) if "zero" in config else theta_home
    values = np.concatenate([base.ravel(), off, l_p, l_d])
    names = ("A1_x", "A1_y", "A2_x", "A2_y", "off_1", "off_2", "l_p1", "l_p2", "l_d1", "l_d2")
    units = ("mm",) * 4 + ("rad",) * 2 + ("mm",) * 4
    tols = (tol["base"],) * 4 + (tol["zero"],) * 2 + (tol["links"],) * 4
    what = (
        "base joint 1, x",
        "base joint 1, y",
        "base joint 2, x",
        "base joint 2, y",
        "zero offset of encoder 1",
        "zero offset of encoder 2",
        "proximal link 1",
        "proximal link 2",
        "distal link 1",
        "distal link 2",
    )
    pars = [
        Parameter(n, float(v), u, t, d)
        for n, v, u, t, d in zip(names, values, units, tols, what, strict=True)
    ]
    if camera:
        pars += [
            Parameter("cam_x", float(cam[0]), "mm", tol["camera_xy"], "camera origin x (base)"),
            Parameter("cam_y", float(cam[1]), "mm", tol["camera_xy"], "camera origin y (base)"),
            Parameter(
                "cam_rz", float(np.radians(cam[2])), "rad", tol["camera_rz"], "camera rotation"
            ),
        ]
    pars = tuple(pars)

    x, y = sp.symbols("x y")
    q = sp.symbols("q1 q2")
    phi = sp.symbols("phi1 phi2")
    g = sp.symbols([p.name for p in pars])
    P = sp.Matrix([x, y])
    rows = []
    for i in range(2):
        A = sp.Matrix(g[2 * i : 2 * i + 2])
        theta = q[i] + g[4 + i]
        B = A + g[6 + i] * sp.Matrix([sp.cos(theta), sp.sin(theta)])
        rows += list(B + g[8 + i] * sp.Matrix([sp.cos(phi[i]), sp.sin(phi[i])]) - P)
    if camera:
        c, s = sp.cos(g[12]), sp.sin(g[12])
        f_s = sp.Matrix([[c, s], [-s, c]]) * (P - sp.Matrix(g[10:12]))
    else:
        f_s = P
    sensors = sensor_names_key(config, ("u", "v"), source)

    # the reference encoder ranges: the encoders over a 9 x 9 grid of the workspace box
    # (nominal geometry; the extremes may lie inside), within the travel; the distal links'
    # angles at home start Newton
    points = np.stack(np.meshgrid(*(np.linspace(lo, hi, 9) for lo, hi in box), indexing="ij"), -1)
    reach = _inverse(values, points.reshape(-1, 2))
    if not np.all(np.isfinite(reach)):
        raise InputError(f"{source}: the arms do not reach the whole workspace")
    if np.any(reach < travel[0]) or np.any(reach > travel[1]):
        raise InputError(
            f"{source}: the workspace needs encoder readings outside the 'travel' "
            f"{np.degrees(travel).round(6).tolist()} deg"
        )
    elbows = base + l_p[:, None] * np.column_stack([np.cos(off), np.sin(off)])  # at home
    phi0 = np.arctan2(home[1] - elbows[:, 1], home[0] - elbows[:, 0])
    deviation = deviation_key(cfg, pars)
    return Mechanism(
        name=str(cfg["name"]),
        p=(x, y),
        q_a=q,
        q_c=phi,
        parameters=pars,
        g=tuple(g),
        f_c=sp.Matrix(rows),
        f_s=f_s,
        actuator_names=("q1", "q2"),
        sensor_names=sensors,
        actuator_ranges=np.column_stack([reach.min(0), reach.max(0)]),
        actuator_limits=np.column_stack([np.full(2, travel[0]), np.full(2, travel[1])]),
        p0=home,
        q_c0=phi0,
        description=str(cfg.get("description", "planar 5R five-bar, tracked end joint")),
        tool=P,
        scenario=dict(
            deviation=deviation,
            sigma_a=sigma_encoders,
            sigma_s=sigma_camera,
            grid=5,
            workspace=box,
            seed=int(cfg["deviation_seed"]),
        ),
        reading_units=("rad", "rad", "mm", "mm"),
        groups={"encoders": ("q1", "q2"), "camera": sensors},
        tracked_points={"P": sensors},  # the end point P in the plane
        gauges={"base frame": _base_frame} if camera else None,
        parameter_sets={"gauge fixed": tuple(p.name for p in pars if p.name not in GAUGE_FIX)}
        # the camera's pose is the estimated measurement frame: registering it alone, the
        # mechanism left nominal, is validate's and compare's baseline
        | ({"registration": GAUGE_FIX} if camera else {}),
    )


# the base-frame gauge at g (camera estimated): (13, 3) columns v_x, v_y, ω of moving A1,
# A2 and the camera origin rigidly in the plane, the offsets and the camera turning along
_base_frame = Gauge("planar", {"points": [0, 2, 10], "turns": [4, 5, 12]})
