"""The compiled per-pose kernel against the numpy path (the oracle): the same iterations and
convergence flags, Delta_q within 1e-9 of max |Delta_q| and H within 1e-12 relative per pose,
for every built-in family, both forms, finite M_c, warm starts, per-pose g and weights; its
loops specialised to the built-ins' sizes against its generic loop; and the switch
(REDCAL_KERNEL, kernel=)."""

import ctypes
import dataclasses
import os
from dataclasses import dataclass

import numpy as np
import pytest
import sympy as sp
from redcal.estimation import _kernel, kernel
from redcal.estimation.errors import CalibrationError, InputError
from redcal.estimation.factors import PoseEvaluator
from redcal.estimation.identifiability import sensor_subset, subset_covariance
from redcal.estimation.linalg import whitener
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.mechanisms import BUILTIN, get
from redcal.estimation.online import OnlineCalibrator
from redcal.estimation.redundancy import redundancy
from redcal.estimation.simulate import random_settings, simulate, true_readings
from redcal.estimation.transforms import reading_covariance
from redcal.estimation.urdf import build_chain, read_chain

from tests.robots import ROBOTS, robot_urdf

FAMILIES = BUILTIN


def _problem(name, K=60, seed=0):
    """Noisy readings of K random settings at a true geometry, evaluated at nominal."""
    m = get(name)
    sc = m.scenario
    S = reading_covariance(m, sc["sigma_a"], sc["sigma_s"])
    q = true_readings(m, random_settings(m, K, seed=seed), m.true_geometry())
    q = q + np.random.default_rng(seed + 1).standard_normal(q.shape) * np.sqrt(np.diag(S))
    return m, q, S


def assert_same(a, b, jacobians=True):
    """b (compiled) agrees with a (numpy) to the kernel's tolerances."""
    np.testing.assert_array_equal(a.fwd.iterations, b.fwd.iterations)
    np.testing.assert_array_equal(a.fwd.converged, b.fwd.converged)
    np.testing.assert_array_equal(a.converged, b.converged)
    ok = a.converged
    assert ok.sum() >= len(ok) // 2  # the comparison covers most poses
    scale = np.abs(a.delta_q[ok]).max()
    assert scale > 0
    assert np.abs(a.delta_q[ok] - b.delta_q[ok]).max() <= 1e-9 * scale
    assert np.abs(a.fwd.x[ok] - b.fwd.x[ok]).max() <= 1e-9 * np.abs(a.fwd.x[ok]).max()
    if not jacobians:
        assert a.H is None and b.H is None
        return
    per_pose = np.abs(a.H - b.H).max(axis=(1, 2)) / np.abs(a.H).max(axis=(1, 2))
    assert per_pose[ok].max() <= 1e-12
    dx = np.abs(a.fwd.dx_dg - b.fwd.dx_dg)[ok].max()  # the warm start's sensitivity
    assert dx <= 1e-11 * np.abs(a.fwd.dx_dg[ok]).max()  # (zero for a chain's paper form)


def test_the_compiled_kernel_is_built_here():
    """CI must run the compiled path, not fall back silently (unless asked for numpy)."""
    if os.environ.get("REDCAL_KERNEL") == "numpy":
        assert not kernel.use_compiled(get("tetra2dof"))
    else:
        assert kernel._library().reason == ""
        assert kernel.use_compiled(get("tetra2dof"))


@pytest.mark.parametrize("name", FAMILIES)
@pytest.mark.parametrize("form", ["ml", "paper"])
@pytest.mark.parametrize("jacobians", [True, False])
def test_compiled_equals_numpy(name, form, jacobians):
    m, q, S = _problem(name)
    g = m.nominal
    a = redundancy(m, q, g, S, form, jacobians=jacobians, kernel="numpy")
    b = redundancy(m, q, g, S, form, jacobians=jacobians, kernel="compiled")
    assert_same(a, b, jacobians)


@pytest.mark.parametrize("name", FAMILIES)
@pytest.mark.parametrize("form", ["ml", "paper"])
def test_compiled_equals_numpy_with_finite_M_c(name, form):
    m, q, S = _problem(name, seed=3)
    # the closure weighted above the readings: a much weaker one leaves a fit so
    # ill-conditioned that the numpy path's own one-pose and batched code differ by 1e-11
    M_c = np.diag(np.linspace(1.0, 100.0, m.n_fc)) / np.diag(S).min()
    a = redundancy(m, q, m.nominal, S, form, M_c=M_c, kernel="numpy")
    b = redundancy(m, q, m.nominal, S, form, M_c=M_c, kernel="compiled")
    assert_same(a, b)


@pytest.mark.parametrize("name", [n for n in FAMILIES if n != "ur5dh"])  # a serial arm: below
def test_warm_starts_and_per_pose_geometry(name):
    """The calibration loop's warm start (prediction along dx/dg) and one g per pose."""
    m, q, S = _problem(name, K=40, seed=5)
    g0 = m.nominal
    rng = np.random.default_rng(7)
    G = g0 + 1e-4 * rng.standard_normal((len(q), len(g0))) * m.tolerances
    prev = {k: redundancy(m, q, g0, S, kernel=k) for k in ("numpy", "compiled")}
    a = redundancy(m, q, G, S, warm=prev["numpy"], kernel="numpy")
    b = redundancy(m, q, G, S, warm=prev["compiled"], kernel="compiled")
    assert_same(a, b)
    assert a.fwd.iterations.max() <= 2  # really warm


def _arm(name, level, tool, measure="point"):
    _, base_link, tip_link = ROBOTS[name]
    path = robot_urdf(name)
    return build_chain(
        read_chain(path, base_link, tip_link),
        level=level,
        base=level == "full",
        tool=np.array(tool, float),
        measure=measure,
        sensors=["x", "y", "z", "rx", "ry", "rz"]
        if measure == "pose"
        else [f"{a}{i + 1}" for i in range(len(tool)) for a in "xyz"],
        urdf=path,
        base_link=base_link,
        tip_link=tip_link,
    )


@pytest.mark.parametrize(
    "name, level, tool",
    [
        ("panda", "full", [[0.0, 0.0, 0.05]]),  # the scaling study's 58 parameters
        ("ur5", "joint_offset", [[0.01, 0.02, 0.08], [-0.05, 0.0, 0.1]]),  # two points
    ],
)
@pytest.mark.parametrize("form", ["ml", "paper"])
def test_urdf_chains_compiled_equal_numpy(name, level, tool, form):
    """The compiled chain evaluator (a URDF arm's blocks are numerical, not sympy)."""
    m = _arm(name, level, tool)
    S = reading_covariance(m, 1e-4, 1e-4)
    rng = np.random.default_rng(11)
    g = m.nominal + 0.5 * m.tolerances * rng.standard_normal(len(m.g))
    q = simulate(m, random_settings(m, 40, seed=3), g, S, seed=4)
    a = redundancy(m, q, m.nominal, S, form, kernel="numpy")
    b = redundancy(m, q, m.nominal, S, form, kernel="compiled")
    assert_same(a, b)


@pytest.mark.parametrize("form", ["ml", "paper"])
def test_urdf_tip_pose_compiled_equals_numpy(form):
    """A tip pose measured: the point and the rotation vector (scipy's) with its J_l^-1."""
    m = _arm("ur5", "full", [[0.01, 0.02, 0.08]], measure="pose")
    assert kernel.unsupported(m) == ""
    S = reading_covariance(m, 1e-4, 1e-4)
    rng = np.random.default_rng(12)
    g = m.nominal + 0.5 * m.tolerances * rng.standard_normal(len(m.g))
    q = simulate(m, random_settings(m, 40, seed=5), g, S, seed=6)
    a = redundancy(m, q, m.nominal, S, form, kernel="numpy")
    b = redundancy(m, q, m.nominal, S, form, kernel="compiled")
    assert_same(a, b)


def _generic(monkeypatch, model):
    """Run the kernel's generic loop (run-time sizes) whatever the sizes: the entry point
    swapped, and the model's plans (which hold it) made afresh."""
    lib = kernel._library()
    generic = ctypes.CDLL(_kernel.__file__).rc_redundancy_generic
    generic.restype, generic.argtypes = lib.fn.restype, lib.fn.argtypes
    monkeypatch.setattr(kernel, "_LIB", [dataclasses.replace(lib, fn=generic)])
    monkeypatch.setitem(model._kernel, "plans", {})
    return generic


def _specialised(m, S, form, M_c) -> bool:
    fn = ctypes.CDLL(_kernel.__file__).rc_specialised
    return bool(fn(ctypes.byref(kernel.plan(m, S, form, M_c, True).spec)))


@pytest.mark.parametrize("form", ["ml", "paper"])
@pytest.mark.parametrize(
    "case", [*BUILTIN, "panda point", "ur5 pose", "tetra2dof subset", "tetra2dof M_c"]
)
def test_specialised_loops_equal_the_generic_loop(case, form, monkeypatch):
    """The built-ins and 6-7 joint arms run a loop with their sizes as constants: the same
    iterations, flags and (to rounding) outputs as the generic loop, which every other size
    (here a sensor subset, and a finite M_c) runs."""
    name, _, variant = case.partition(" ")
    M_c = None
    if name in BUILTIN:
        m, q, S = _problem(name, K=40, seed=8)
    else:
        m = _arm(name, "full", [[0.01, 0.02, 0.08]], measure=variant)
        S = reading_covariance(m, 1e-4, 1e-4)
        q = simulate(m, random_settings(m, 40, seed=3), m.nominal, S, seed=4)
    if variant == "subset":
        sub = sensor_subset(m, list(m.sensor_names[:2]))
        keep = [*range(m.n_a), *(m.n_a + r for r in sub.rows)]
        m, q, S = sub, q[:, keep], subset_covariance(m, S, sub)
    if variant == "M_c":
        M_c = np.diag(np.linspace(1.0, 100.0, m.n_fc)) / np.diag(S).min()
    assert _specialised(m, S, form, M_c) == (variant in ("", "point", "pose") and M_c is None)
    a = redundancy(m, q, m.nominal, S, form, M_c=M_c, kernel="compiled")
    with monkeypatch.context() as mp:
        generic = _generic(mp, m)
        b = redundancy(m, q, m.nominal, S, form, M_c=M_c, kernel="compiled")
        assert [p.fn for p in m._kernel["plans"].values()] == [generic]  # b ran it
    np.testing.assert_array_equal(a.fwd.iterations, b.fwd.iterations)
    np.testing.assert_array_equal(a.converged, b.converged)
    assert a.converged.mean() > 0.5
    np.testing.assert_allclose(a.delta_q, b.delta_q, rtol=0, atol=1e-12 * np.abs(a.delta_q).max())
    np.testing.assert_allclose(a.H, b.H, rtol=0, atol=1e-13 * np.abs(a.H).max())


def test_failure_masks_agree():
    """Unreachable and non-finite readings fail on both paths, at the same poses."""
    m, q, S = _problem("tetra2dof", K=30, seed=9)
    q[3] = np.nan
    q[7, 0] = 1e6  # far outside the workspace
    q[11, 2] = np.inf
    a = redundancy(m, q, m.nominal, S, kernel="numpy")
    b = redundancy(m, q, m.nominal, S, kernel="compiled")
    assert not a.converged[[3, 7, 11]].any()
    assert_same(a, b)


def test_one_pose_equals_numpy():
    """The online path: one pose per call."""
    m, q, S = _problem("hexapod", K=3, seed=2)
    for k in range(len(q)):
        a = redundancy(m, q[k : k + 1], m.nominal, S, kernel="numpy")
        b = redundancy(m, q[k : k + 1], m.nominal, S, kernel="compiled")
        assert_same(a, b)


def test_per_pose_weights_through_the_pose_evaluator(monkeypatch):
    """The factors' whitened rows with known per-pose weights, chosen by REDCAL_KERNEL."""
    m, q, S = _problem("tetra2dof", K=20, seed=4)
    free = m.index(m.default_names[:6])
    w = np.linspace(0.5, 2.0, len(q))
    rows = np.arange(len(q))
    out = {}
    for k in ("numpy", "compiled"):
        monkeypatch.setenv("REDCAL_KERNEL", k)
        ev = PoseEvaluator(m, q, S, free, m.nominal, weights=w)
        out[k] = ev.whitened(m.nominal[free], rows)
    e, J = out["numpy"]
    assert np.abs(out["compiled"][0] - e).max() <= 1e-9 * np.abs(e).max()
    assert np.abs(out["compiled"][1] - J).max() <= 1e-12 * np.abs(J).max()


def test_the_switch_names_bad_values(monkeypatch):
    m, q, S = _problem("planar2r", K=2)
    monkeypatch.setenv("REDCAL_KERNEL", "fast")
    with pytest.raises(InputError, match="REDCAL_KERNEL='fast'"):
        redundancy(m, q, m.nominal, S)
    with pytest.raises(InputError, match="kernel='gpu'"):
        redundancy(m, q, m.nominal, S, kernel="gpu")


@dataclass
class _Numerical(Mechanism):
    """A model that evaluates its blocks itself, its f_s undefined functions (as a URDF
    chain's are): here planar2r's own evaluators."""

    base: Mechanism | None = None

    def evaluate(self, p, q_a, q_c, g):
        return self.base.evaluate(p, q_a, q_c, g)

    def evaluate_param(self, p, q_a, q_c, g):
        return self.base.evaluate_param(p, q_a, q_c, g)


def test_compiled_names_why_it_cannot_be_had(monkeypatch):
    base = get("planar2r")
    kw = {f: getattr(base, f) for f in Mechanism.__dataclass_fields__ if f[0] != "_"}
    kw["f_s"] = sp.Matrix([sp.Function(f"fk_{s}")(*base.p, *base.g) for s in base.sensor_names])
    m = _Numerical(**kw, base=base)
    q = true_readings(base, random_settings(base, 3), base.nominal)
    S = reading_covariance(base, 1e-3, 1e-3)
    with pytest.raises(InputError, match="compiled kernel cannot be had: .*numerically"):
        redundancy(m, q, m.nominal, S, kernel="compiled")
    monkeypatch.setenv("REDCAL_KERNEL", "auto")  # auto falls back to numpy, same answer
    a, b = redundancy(m, q, m.nominal, S), redundancy(base, q, base.nominal, S, kernel="numpy")
    np.testing.assert_allclose(a.delta_q, b.delta_q, rtol=0, atol=1e-12)


def test_a_sensor_subset_runs_compiled_from_its_own_f_s():
    """A sensor subset slices its parent's evaluation; its sympy f_s is the kept rows, which
    the kernel compiles: the same answers."""
    m, q, S = _problem("tetra2dof", K=30, seed=6)
    sub = sensor_subset(m, list(m.sensor_names[:2]))
    keep = [*range(m.n_a), *(m.n_a + r for r in sub.rows)]
    q_sub, S_sub = q[:, keep], subset_covariance(m, S, sub)
    assert kernel.unsupported(sub) == ""
    a = redundancy(sub, q_sub, m.nominal, S_sub, kernel="numpy")
    b = redundancy(sub, q_sub, m.nominal, S_sub, kernel="compiled")
    assert_same(a, b)


def test_compiled_blocks_are_cached_privately_and_atomically(tmp_path, monkeypatch):
    """First use compiles and writes one 0600 file into a 0700 folder; the next process (the
    in-process table emptied) loads it; a folder others can write is never used."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    m = get("planar2r")
    m._kernel.clear()  # as a new process: nothing compiled yet
    kernel.blocks(m)
    folder = tmp_path / "redcal" / "kernel"
    files = list(folder.iterdir())
    assert len(files) == 1 and files[0].suffix == ".pickle"  # no temporary left behind
    assert folder.stat().st_mode & 0o777 == 0o700 and files[0].stat().st_mode & 0o077 == 0
    m._kernel.clear()
    monkeypatch.setattr(kernel, "_compile", lambda model: pytest.fail("compiled again"))
    b = kernel.blocks(m)  # from the cache
    _, q, S = _problem("planar2r", K=5)
    np.testing.assert_allclose(
        redundancy(m, q, m.nominal, S, kernel="compiled").H,
        redundancy(m, q, m.nominal, S, kernel="numpy").H,
        rtol=1e-12,
        atol=1e-12,
    )
    assert b.pointers[0]
    folder.chmod(0o777)
    assert kernel.cache_dir() is None


def test_the_command_line_names_a_bad_kernel(tmp_path):
    """REDCAL_KERNEL=fast: exit 2, one message naming it, no traceback."""
    import subprocess
    import sys

    env = dict(os.environ, REDCAL_KERNEL="fast")
    out = tmp_path / "meas.csv"
    sim = [sys.executable, "-m", "redcal.cli", "simulate", "--model", "tetra2dof", "--out", out]
    assert subprocess.run(sim, capture_output=True, timeout=600).returncode == 0
    cmd = [sys.executable, "-m", "redcal.cli", "calibrate", out, "--fix", "l_post"]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 2
    assert "REDCAL_KERNEL='fast'" in r.stderr and "Traceback" not in r.stderr


def test_auto_falls_back_to_numpy_with_one_warning(monkeypatch, caplog):
    """Where the extension was not built: numpy, one WARNING naming why; compiled refuses."""
    monkeypatch.setattr(kernel, "_LIB", [kernel._Library(None, "not built (no compiler)")])
    monkeypatch.setattr(kernel, "_SAID", set())
    m, q, S = _problem("planar2r", K=4)
    with caplog.at_level("INFO", logger="redcal.kernel"):
        a = redundancy(m, q, m.nominal, S, kernel="auto")
        redundancy(m, q, m.nominal, S, kernel="auto")
    said = [r for r in caplog.records if r.name == "redcal.kernel"]
    assert len(said) == 1 and said[0].levelname == "WARNING"
    assert "kernel numpy (not built (no compiler))" in said[0].getMessage()
    b = redundancy(m, q, m.nominal, S, kernel="numpy")
    np.testing.assert_array_equal(a.delta_q, b.delta_q)
    with pytest.raises(InputError, match="cannot be had: not built"):
        redundancy(m, q, m.nominal, S, kernel="compiled")


def test_a_replaced_model_is_compiled_afresh():
    """dataclasses.replace carries the cached fingerprint over; the kernel's blocks are keyed
    by the definition itself, so the changed metrology is what runs."""
    m, q, S = _problem("tetra2dof", K=20, seed=8)
    redundancy(m, q, m.nominal, S, kernel="compiled")  # m's blocks compiled and kept
    fresh = dataclasses.replace(
        m,
        name="fresh",
        f_s=m.f_s.extract([0, 2], [0]),
        sensor_names=(m.sensor_names[0], m.sensor_names[2]),
        groups=None,
        reading_units=None,
    )
    fresh._compiled = None
    q2, S2 = q[:, [0, 1, 2, 4]], S[np.ix_([0, 1, 2, 4], [0, 1, 2, 4])]
    a = redundancy(fresh, q2, m.nominal, S2, kernel="numpy")
    b = redundancy(fresh, q2, m.nominal, S2, kernel="compiled")
    assert_same(a, b)


def test_a_model_symengine_cannot_compile_falls_back(monkeypatch):
    def refuse(model):
        raise NotImplementedError("no LLVM code for besselj")

    m = dataclasses.replace(get("planar2r"), name="planar2r-copy")
    monkeypatch.setattr(kernel, "_compile", refuse)
    monkeypatch.setenv("XDG_CACHE_HOME", "/nonexistent/none")  # nothing cached either
    assert not kernel.use_compiled(m, "auto")
    with pytest.raises(InputError, match="symengine could not compile .*besselj"):
        kernel.use_compiled(m, "compiled")


@pytest.mark.parametrize("kind", ["batch", "online"])
def test_kernel_option_of_the_calibrators(monkeypatch, kind):
    """``kernel=`` overrides REDCAL_KERNEL in every evaluation a calibrator makes; a bad
    value or ``compiled`` where it cannot be had is an InputError at construction."""
    from redcal.estimation import redundancy as redundancy_module
    from redcal.estimation.calibrate import Calibrator
    from redcal.estimation.online import OnlineCalibrator

    make = Calibrator if kind == "batch" else OnlineCalibrator
    m, q, S = _problem("tetra2dof", K=40, seed=11)
    options = dict(fix=["l_post"], Sigma_as=S)
    with pytest.raises(InputError, match="kernel='fast': choose one of"):
        make(m, kernel="fast", **options)
    asked = []
    real = redundancy_module.redundancy

    def spy(*args, **kw):
        asked.append(kw.get("kernel"))
        return real(*args, **kw)

    monkeypatch.setattr(redundancy_module.compiled_kernel, "solve", None)  # numpy must run
    monkeypatch.setenv("REDCAL_KERNEL", "compiled")
    target = "redcal.estimation." + ("factors" if kind == "batch" else "online")
    monkeypatch.setattr(f"{target}.redundancy", spy)
    cal = make(m, kernel="numpy", **options)
    if kind == "batch":
        fit = cal.fit(q)
        assert fit.converged and fit.settings["kernel"] == "numpy"
    else:
        cal.update(q)
    assert asked and set(asked) == {"numpy"}
    monkeypatch.setattr(kernel, "_LIB", [kernel._Library(None, "not built (no compiler)")])
    with pytest.raises(InputError, match="compiled kernel cannot be had: not built"):
        make(m, kernel="compiled", **options)


def test_threads_share_the_poses_and_change_no_result(monkeypatch):
    """Many poses are shared among threads, each pose computed as in one thread: the same
    outputs with 1 and 3 threads (and with the count the CPUs give), warm starts included;
    a bad REDCAL_THREADS is named."""
    m, q, S = _problem("tetra2dof", K=3 * kernel.POSES_PER_THREAD, seed=12)
    out = {}
    for n in ("1", "3", ""):
        monkeypatch.setenv("REDCAL_THREADS", n)
        cold = redundancy(m, q, m.nominal, S, kernel="compiled")
        out[n] = (cold, redundancy(m, q, m.true_geometry(), S, warm=cold, kernel="compiled"))
    assert kernel.threads(len(q)) == min(3, len(os.sched_getaffinity(0)))
    for n in ("3", ""):
        for a, b in zip(out["1"], out[n], strict=True):
            np.testing.assert_array_equal(a.fwd.iterations, b.fwd.iterations)
            np.testing.assert_array_equal(a.converged, b.converged)
            for u, v in ((a.delta_q, b.delta_q), (a.H, b.H), (a.fwd.dx_dg, b.fwd.dx_dg)):
                np.testing.assert_allclose(v, u, rtol=0, atol=1e-14 * np.abs(u).max())
    assert kernel.threads(kernel.POSES_PER_THREAD) == 1  # a few poses: no thread started
    monkeypatch.setenv("REDCAL_THREADS", "two")
    with pytest.raises(InputError, match="REDCAL_THREADS='two'"):
        redundancy(m, q, m.nominal, S, kernel="compiled")


def _gram_numpy(m, q, g, S, form, free, scale, shift):
    """G of the whitened rows s_k W [J_k | e_k + J_k d], from numpy's redundancy."""
    red = redundancy(m, q, g, S, form, kernel="numpy")
    W = whitener(S, "Sigma_as")
    J = red.H[:, :, free]
    e = red.delta_q + (0.0 if shift is None else J @ shift)
    B = np.concatenate((J, e[:, :, None]), axis=2)
    M = np.einsum("ij,kjl->kil", W, B)
    if scale is not None:
        M = M * scale[:, None, None]
    M = M.reshape(-1, len(free) + 1)
    return M.T @ M, red.converged


@pytest.mark.parametrize("name", ["tetra2dof", "hexapod", "ur5dh", "panda"])
@pytest.mark.parametrize("form", ["ml", "paper"])
def test_the_kernels_normal_equations_equal_numpys(name, form):
    """kernel.Gram (the online update's J'J, J'e, e'e formed in C) against the same rows
    built from numpy's redundancy: one pose, a few, more than its kept buffers hold, with
    and without per-pose scales and a shift; a model whose start is its own pose_start
    (ur5dh) and a URDF arm (its chain evaluator) included. Calls of different sizes in turn
    on the same buffers (a call's flags are laid out for its own number of poses)."""
    if name == "panda":
        m = _arm("panda", "full", [[0.0, 0.0, 0.05]])
        S = reading_covariance(m, 1e-4, 1e-4)
        q = simulate(m, random_settings(m, 100, seed=3), m.nominal, S, seed=4)
    else:
        m, q, S = _problem(name, K=100, seed=5)
    rng = np.random.default_rng(6)
    free = np.sort(rng.choice(m.n_g, size=min(m.n_g - 1, 12), replace=False))
    pl = kernel.plan(m, S, form, None, True)
    g = m.nominal + 0.1 * m.tolerances * rng.standard_normal(m.n_g)
    gram = kernel.Gram(m, pl, form, whitener(S, "Sigma_as"), free, g)
    converged = redundancy(m, q, g, S, form, kernel="numpy").converged
    if not converged.all():  # G is of converged poses: None otherwise
        assert gram(q, g[free]) is None
    q = q[converged]
    assert len(q) >= kernel.Gram.SMALL + 8
    for K in (1, 3, kernel.Gram.SMALL + 8, 1, 2):
        rows = q[:K]
        shifted = (
            rng.uniform(0.5, 2.0, K),
            0.1 * m.tolerances[free] * rng.standard_normal(len(free)),
        )
        for scale, shift in ((None, None), shifted):
            G = gram(rows, g[free], scale, shift)
            G0, ok0 = _gram_numpy(m, rows, g, S, form, free, scale, shift)
            assert G is not None and ok0.all()
            np.testing.assert_allclose(G, G.T, rtol=1e-15, atol=0)  # mirrored in C
            d = np.sqrt(np.outer(np.diag(G0), np.diag(G0)))
            assert (np.abs(G - G0) / d).max() < 1e-10


def test_the_kernels_dense_solve_equals_lapacks():
    """kernel.Dense (an online update's estimate, covariance factor and std in
    preconditioned coordinates) against numpy and LAPACK on random summaries, with and
    without a prior, the workspace reused and the coordinates changed; a system that is
    not positive definite is refused and leaves the last results as they were."""
    rng = np.random.default_rng(7)
    n = 9
    dense = kernel.Dense(n)
    for trial in range(6):
        A = rng.standard_normal((3 * n, n)) * np.logspace(0, 4, n)
        Lam = A.T @ A
        eta, g_lin, c = (rng.standard_normal(n) for _ in range(3))
        lam, V = np.linalg.eigh(A[: 2 * n].T @ A[: 2 * n])  # chosen at fewer poses, as
        T = V / np.sqrt(lam)  # online calibration does: T' Lam T about I, not exactly
        prior = None
        if trial % 2:
            P = rng.standard_normal((n, n))
            prior = (P.T @ P * 1e-2, rng.standard_normal(n))
        assert dense(Lam, eta, g_lin, c, T, prior)
        A_y = T.T @ Lam @ T + (0 if prior is None else prior[0])
        b_y = T.T @ (Lam @ (g_lin - c) + eta) + (0 if prior is None else prior[1])
        x = c + T @ np.linalg.solve(A_y, b_y)
        C = T @ np.linalg.inv(A_y) @ T.T
        np.testing.assert_allclose(dense.x, x, rtol=1e-9, atol=1e-12 * np.abs(x).max())
        np.testing.assert_allclose(dense.F @ dense.F.T, C, rtol=1e-8, atol=1e-12 * abs(C).max())
        np.testing.assert_allclose(dense.std, np.sqrt(np.diag(C)), rtol=1e-9)
        u = dense.x - g_lin
        np.testing.assert_allclose(dense.quad, [u @ Lam @ u, u @ eta], rtol=1e-9)
    last = dense.x.copy(), dense.F.copy(), dense.quad.copy()
    bad = -np.eye(n)
    assert not dense(bad, eta, g_lin, c, T, None)
    for a, b in zip((dense.x, dense.F, dense.quad), last, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("name", ["hexapod", "ur5dh", "panda"])
def test_an_online_stream_is_the_same_on_both_kernels(name):
    """OnlineCalibrator one pose at a time (weights, a prior, re-linearisations) on the
    compiled kernel (kernel.Gram and kernel.Dense) and on numpy: the same updates report
    the same estimate, std and chi2, and finalize to the same result."""
    if name == "panda":
        m = _arm("panda", "joint_offset", [[0.01, 0.02, 0.08], [-0.05, 0.0, 0.1]])
        S = reading_covariance(m, 1e-4, 1e-4)
    else:
        m = get(name)
        S = reading_covariance(m, m.scenario["sigma_a"], m.scenario["sigma_s"])
    rng = np.random.default_rng(9)
    g = m.nominal + 0.3 * m.tolerances * rng.standard_normal(m.n_g)  # as the prior says
    q = simulate(m, random_settings(m, 120, seed=3), g, S, seed=4)
    w = rng.uniform(0.5, 2.0, len(q))
    runs = {}
    for k in ("numpy", "compiled"):
        oc = OnlineCalibrator(m, Sigma_as=S, prior="tolerances", kernel=k)
        for i in range(len(q)):
            try:
                oc.update(q[i], weights=[w[i]])
            except CalibrationError:  # a pose the transforms do not fit: refused on both
                pass
        runs[k] = oc, oc.finalize()
    (a, ra), (b, rb) = runs["numpy"], runs["compiled"]
    assert [h["n"] for h in a.history] == [h["n"] for h in b.history]
    assert a.relinearizations == b.relinearizations
    done = [i for i, h in enumerate(a.history) if h["std"] is not None]
    assert len(done) > len(a.history) // 2
    for i in done:
        ha, hb = a.history[i], b.history[i]
        std = np.array(ha["std"])
        # the first few poses move the estimate far from the prior's mean, in passes that stop
        # at the transforms' floor (measured: 2-5e-5 std apart at 3-4 poses of ur5dh, 1e-11
        # from the 11th on)
        tol = 1e-6 if ha["n"] >= 10 else 1e-3
        assert np.abs((np.array(hb["estimate"]) - ha["estimate"]) / std).max() < tol
        np.testing.assert_allclose(hb["std"], std, rtol=tol)
        assert abs(hb["chi2"] - ha["chi2"]) <= tol * max(1.0, ha["chi2"])
    bse = ra.bse.to_numpy()
    assert np.abs((rb.g - ra.g)[ra.free] / bse).max() < 1e-6
    np.testing.assert_allclose(rb.bse.to_numpy(), bse, rtol=1e-6)
