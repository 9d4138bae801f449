"""tetra2dof: the paper's example mechanism, as ../shared/design/mechanism-tetra2dof.md fixes it.

A tetrahedron on a post with a universal joint at the origin (q_c = alpha, beta), tilted
by two prismatic pushers (q_a = q_x, q_y) touching two of its faces, its apex measured by
three distance sensors against the planes X=0, Y=0, Z=0. Units: mm and rad.
"""

import sympy as sp
from redcal.estimation.mechanism import Mechanism, Parameter
from redcal.estimation.rotations import rot_x, rot_y, rot_z

# name, nominal, tolerance (1 sigma). Tolerances: the tetrahedron is one ground part
# (+-0.1 mm on its dimensions); the post and pusher mounts are assembled (+-0.3 mm on
# the pusher lines); encoder and probe zeros are set by homing (+-0.2 / +-0.1 mm).
PARAMETERS = (
    Parameter("l_post", 100.0, "mm", 0.1, "post length, origin to base centroid"),
    Parameter("a_base", 30.0, "mm", 0.1, "circumradius of the base triangle"),
    Parameter("h_apex", 40.0, "mm", 0.1, "apex height above the base plane"),
    Parameter("x_apex", 0.0, "mm", 0.1, "apex x offset in E"),
    Parameter("y_apex", 0.0, "mm", 0.1, "apex y offset in E"),
    Parameter("y_push_x", -4.0, "mm", 0.3, "y of pusher X's line"),
    Parameter("z_push_x", 113.0, "mm", 0.3, "z of pusher X's line"),
    Parameter("x_push_y", -4.0, "mm", 0.3, "x of pusher Y's line"),
    Parameter("z_push_y", 113.0, "mm", 0.3, "z of pusher Y's line"),
    Parameter("off_qx", 0.0, "mm", 0.2, "zero offset of actuator reading q_x"),
    Parameter("off_qy", 0.0, "mm", 0.2, "zero offset of actuator reading q_y"),
    Parameter("off_sx", 0.0, "mm", 0.1, "zero offset of sensor reading sx", extra=True),
    Parameter("off_sy", 0.0, "mm", 0.1, "zero offset of sensor reading sy", extra=True),
    Parameter("off_sz", 0.0, "mm", 0.1, "zero offset of sensor reading sz", extra=True),
)

# Candidate free sets for model selection (redcal compare): the default set less l_post (the
# paper's 25 poses cannot tell it from h_apex and a_base), with and without the probe zeros.
BASE = tuple(p.name for p in PARAMETERS if not p.extra and p.name != "l_post")
PARAMETER_SETS = {
    "base": BASE,
    "base+sensor_offsets": BASE + ("off_sx", "off_sy", "off_sz"),
}

# The spec's true geometry for the demo dataset: nominal plus these deviations (mm).
DEVIATION = (0.0, -0.10, 0.15, 0.05, -0.08, 0.30, -0.20, 0.10, 0.25, 0.12, -0.07)


def _unit(v):
    return v / sp.sqrt(v.dot(v))


def build() -> Mechanism:
    # p: position of E's origin in W and XYZ Euler angles of its orientation.
    x, y, z, rx, ry, rz = sp.symbols("x y z rx ry rz")
    q_x, q_y = sp.symbols("q_x q_y")
    alpha, beta = sp.symbols("alpha beta")
    g = sp.symbols([par.name for par in PARAMETERS])
    (
        l_post,
        a_base,
        h_apex,
        x_apex,
        y_apex,
        y_push_x,
        z_push_x,
        x_push_y,
        z_push_y,
        off_qx,
        off_qy,
        off_sx,
        off_sy,
        off_sz,
    ) = g

    R = rot_x(rx) * rot_y(ry) * rot_z(rz)
    R_c = rot_x(alpha) * rot_y(beta)
    origin = sp.Matrix([x, y, z])

    def vertex(deg):
        t = sp.rad(deg)
        return a_base * sp.Matrix([sp.cos(t), sp.sin(t), 0])

    B0, B1, B2 = vertex(45), vertex(165), vertex(285)
    T = sp.Matrix([x_apex, y_apex, h_apex])
    n_X = _unit((B0 - B2).cross(T - B2))  # face X through B2, B0, T
    n_Y = _unit((B1 - B0).cross(T - B0))  # face Y through B0, B1, T
    P_x = sp.Matrix([q_x + off_qx, y_push_x, z_push_x])
    P_y = sp.Matrix([x_push_y, q_y + off_qy, z_push_y])

    # Orientation of E against R_c: the skew part of R_c^T R, zero when they agree.
    D = R_c.T * R
    f_c = sp.Matrix.vstack(
        origin - R_c * sp.Matrix([0, 0, l_post]),
        sp.Matrix([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]]) / 2,
        sp.Matrix([(R * n_X).dot(P_x - origin - R * B2)]),
        sp.Matrix([(R * n_Y).dot(P_y - origin - R * B0)]),
    )
    apex = origin + R * T
    f_s = apex + sp.Matrix([off_sx, off_sy, off_sz])
    return Mechanism(
        name="tetra2dof",
        p=(x, y, z, rx, ry, rz),
        q_a=(q_x, q_y),
        q_c=(alpha, beta),
        parameters=PARAMETERS,
        g=tuple(g),
        f_c=f_c,
        f_s=f_s,
        actuator_names=("qx", "qy"),
        sensor_names=("sx", "sy", "sz"),
        groups={"actuators": ("qx", "qy"), "probes": ("sx", "sy", "sz")},
        actuator_ranges=[[1.5, 17.5], [1.5, 17.5]],
        actuator_limits=[[0.0, 19.0], [0.0, 19.0]],
        p0=[0.0, 0.0, 100.0, 0.0, 0.0, 0.0],
        q_c0=[0.0, 0.0],
        tool=apex,
        parameter_sets=PARAMETER_SETS,
        scenario=dict(
            deviation=dict(
                zip([p.name for p in PARAMETERS if not p.extra], DEVIATION, strict=True)
            ),
            sigma_a=5e-5,
            sigma_s=2e-5,
            grid=5,
            seed=2007,
        ),
        description="tetrahedron on a universal-joint post, two pushers, three apex probes",
        reading_units=("mm",) * 5,
    )
