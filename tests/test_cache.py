"""The private cache: a URDF's parsed chain is read back on the second run (without
yourdfpy), keyed by the file's content, and never from a folder others can write; a
sympy-defined model is read back without sympy, giving the fresh model's numbers, missed
when its file changes, built again when its entry is damaged."""

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from redcal.estimation import cache
from redcal.estimation.urdf import read_chain

from tests.robots import ROBOTS, robot_urdf

_, BASE, TIP = ROBOTS["ur5"]


@pytest.fixture
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    return tmp_path / "xdg" / "redcal"


@pytest.fixture
def ur5(tmp_path):
    path = tmp_path / "ur5.urdf"
    path.write_bytes(robot_urdf("ur5").read_bytes())
    return path


def test_second_read_comes_from_the_cache_without_yourdfpy(home, ur5):
    joints = read_chain(ur5, BASE, TIP)
    (entry,) = (home / "urdf").iterdir()
    assert (home / "urdf").stat().st_mode & 0o777 == 0o700 and home.stat().st_mode & 0o077 == 0
    assert entry.stat().st_mode & 0o777 == 0o600
    code = (
        "import json, sys, dataclasses; from redcal.estimation.urdf import read_chain; "
        f"j = read_chain({str(ur5)!r}, {BASE!r}, {TIP!r}); "
        "print(json.dumps(['yourdfpy' in sys.modules, [dataclasses.asdict(x) for x in j]]))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=os.environ
    )
    imported, again = json.loads(out.stdout)
    assert not imported
    assert again == json.loads(json.dumps([dataclasses.asdict(j) for j in joints]))


def test_an_edited_urdf_is_parsed_again(home, ur5):
    before = read_chain(ur5, BASE, TIP)
    text = ur5.read_text()
    old = 'xyz="0.0 0.0 0.089159"'
    assert old in text
    ur5.write_text(text.replace(old, 'xyz="0.0 0.0 0.1"', 1))
    after = read_chain(ur5, BASE, TIP)
    assert before[0].xyz[2] == pytest.approx(0.089159) and after[0].xyz[2] == pytest.approx(0.1)
    assert len(list((home / "urdf").iterdir())) == 2


def tampered(home, ur5, mode: int):
    """Cache the chain, rewrite its entry with a wrong origin, set the folder's mode."""
    truth = read_chain(ur5, BASE, TIP)
    (entry,) = (home / "urdf").iterdir()
    data = json.loads(entry.read_text())
    data[0]["xyz"] = [9.0, 9.0, 9.0]
    entry.write_text(json.dumps(data))
    (home / "urdf").chmod(mode)
    return truth


def test_entry_is_data_read_back_as_written(home, ur5):
    tampered(home, ur5, 0o700)  # the user's own folder: what it holds is used
    assert read_chain(ur5, BASE, TIP)[0].xyz == (9.0, 9.0, 9.0)


def test_folder_others_can_write_is_not_used(home, ur5):
    truth = tampered(home, ur5, 0o777)
    assert cache.cache_dir("urdf") is None
    assert read_chain(ur5, BASE, TIP) == truth


@pytest.mark.parametrize("junk", [b"", b"not json", b'[{"name": 1}]', b'{"a": 2}', b"[[1, 2]]"])
def test_unreadable_entry_is_a_miss(home, ur5, junk):
    truth = read_chain(ur5, BASE, TIP)
    (entry,) = (home / "urdf").iterdir()
    entry.write_bytes(junk)
    assert read_chain(ur5, BASE, TIP) == truth
    assert json.loads(entry.read_text())[0]["name"] == truth[0].name  # rewritten


def test_unwritable_cache_home_still_reads(tmp_path, monkeypatch, ur5):
    (tmp_path / "file").write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "file"))  # not a folder
    assert cache.cache_dir("urdf") is None
    assert read_chain(ur5, BASE, TIP)[0].name == "shoulder_pan_joint"


# the compiled-model cache (sympy-defined models) -------------------------------------------
def _load(spec, path=None):
    """The model as ``load_model`` gives it in a new process (no per-process copy)."""
    from importlib import import_module

    from redcal.estimation import models

    if path is not None:
        return models._from_toml(path)
    build = import_module(f"redcal.estimation.mechanisms.{spec}").build
    return cache.cached_build(("builtin", spec), build)


def _compare(fresh, cached, K=7):
    """Delta_q and H of the cached model equal the freshly built one's (one pose too: the
    scalar code) on random settings of the reference experiment, off the nominal geometry."""
    from redcal.estimation.redundancy import redundancy
    from redcal.estimation.simulate import random_settings, true_readings
    from redcal.estimation.transforms import reading_covariance

    g = fresh.true_geometry()
    q = true_readings(fresh, random_settings(fresh, K, seed=3), g)
    Sigma = reading_covariance(fresh, fresh.scenario["sigma_a"], fresh.scenario["sigma_s"])
    for rows in (slice(None), slice(0, 1)):
        a = redundancy(fresh, q[rows], fresh.nominal, Sigma, kernel="numpy")
        b = redundancy(cached, q[rows], fresh.nominal, Sigma, kernel="numpy")
        np.testing.assert_allclose(b.delta_q, a.delta_q, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(b.H, a.H, rtol=1e-13, atol=1e-13)
        assert np.abs(a.delta_q).max() > 1e-6  # the geometry's error is seen


def test_second_load_of_a_builtin_comes_from_the_cache(home):
    from redcal.estimation.mechanism import CachedMechanism

    fresh = _load("tetra2dof")
    (entry,) = (home / "models").iterdir()
    assert entry.stat().st_mode & 0o777 == 0o600 and entry.suffix == ".json"
    cached = _load("tetra2dof")
    assert type(fresh) is not CachedMechanism and isinstance(cached, CachedMechanism)
    assert not {"p", "g", "f_c", "f_s", "tool"} & set(vars(cached))  # no sympy made
    assert cached.fingerprint == fresh.fingerprint
    assert (cached.n_p, cached.n_a, cached.n_c, cached.n_s, cached.n_fc, cached.n_g) == (
        fresh.n_p, fresh.n_a, fresh.n_c, fresh.n_s, fresh.n_fc, fresh.n_g
    )  # fmt: skip
    assert cached.parameters == fresh.parameters and cached.groups == fresh.groups
    assert cached.parameter_sets == fresh.parameter_sets and cached.scenario == fresh.scenario
    np.testing.assert_array_equal(cached.actuator_limits, fresh.actuator_limits)
    _compare(fresh, cached)
    t = [
        fresh.evaluate_tool(fresh.p0[None], fresh.nominal),
        cached.evaluate_tool(fresh.p0[None], fresh.nominal),
    ]
    for a, b in zip(*t, strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-14)


@pytest.mark.parametrize("spec", ["tetra2dof", "hexapod"])
def test_cached_start_map_is_the_fresh_one(home, monkeypatch, spec):
    """The forward transform's start map (from a one-pose inverse transform at p0) comes
    with the entry, the fresh model's bit for bit: the cached model never computes it."""
    from redcal.estimation import transforms

    fresh = _load(spec)
    want = transforms._start_map(fresh)
    assert len(want) == 3

    def refuse(model):
        raise AssertionError("the cached model computed its start map")

    monkeypatch.setattr(transforms, "_start_map", refuse)
    cached = _load(spec)
    for a, b in zip(want, cached._start, strict=True):
        np.testing.assert_array_equal(b, a)
    q_a = fresh.actuator_ranges.mean(axis=1)[None]
    for a, b in zip(transforms.start(fresh, q_a), transforms.start(cached, q_a), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-14, atol=0)


def test_cached_calibration_gives_the_fresh_numbers(home, monkeypatch):
    from redcal.estimation.calibrate import Calibrator
    from redcal.estimation.io import read_measurements

    from tests.test_bad_input import DEMO

    monkeypatch.setenv("REDCAL_KERNEL", "numpy")
    fresh = _load("tetra2dof")
    cached = _load("tetra2dof")
    fits = []
    for model in (fresh, cached):
        q = read_measurements(DEMO, model).q
        fits.append(Calibrator(model, fix=["l_post"]).fit(q))
    a, b = fits
    np.testing.assert_allclose(b.g, a.g, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.covariance, a.covariance, rtol=1e-10)
    assert b.chi2 == pytest.approx(a.chi2, rel=1e-12) and b.iterations == a.iterations


def test_symbolic_fields_are_the_model_built_anew(home):
    fresh = _load("planar2r")
    cached = _load("planar2r")
    assert "f_s" not in vars(cached)
    assert cached.f_s == fresh.f_s and cached.f_c == fresh.f_c and cached.tool == fresh.tool
    assert cached.g == fresh.g and cached.block_definition() == fresh.block_definition()
    assert cached.undefined_functions() is False


def test_a_changed_model_file_misses_the_cache(home, tmp_path):
    from redcal.estimation.mechanism import CachedMechanism

    path = tmp_path / "five.toml"
    path.write_text('kind = "fivebar"\nproximal = [150.0, 150.0]\n')
    first = _load(None, path)
    assert isinstance(_load(None, path), CachedMechanism)
    path.write_text('kind = "fivebar"\nproximal = [150.0, 151.0]\n')
    changed = _load(None, path)
    assert not isinstance(changed, CachedMechanism)
    assert changed.fingerprint != first.fingerprint
    assert len(list((home / "models").iterdir())) == 2
    assert isinstance(_load(None, path), CachedMechanism)


@pytest.mark.parametrize(
    "text",
    [
        'kind = "hexapod"\n',
        'kind = "tripod"\nmeasure = "probes"\n',
        'kind = "delta"\n',
        'kind = "fivebar"\ncamera = true\n',
    ],
)
def test_family_gauges_are_cached_as_data(home, tmp_path, text):
    """The families' gauges are gauges.Gauge data: a second load comes from the cache, and
    its gauge bases at a perturbed g are the freshly built model's."""
    from redcal.estimation.mechanism import CachedMechanism

    path = tmp_path / "family.toml"
    path.write_text(text)
    fresh = _load(None, path)
    cached = _load(None, path)
    assert isinstance(cached, CachedMechanism) and fresh.gauges
    gv = fresh.nominal + 1e-3 * np.random.default_rng(0).standard_normal(len(fresh.nominal))
    assert set(cached.gauges) == set(fresh.gauges)
    for name, gauge in fresh.gauges.items():
        np.testing.assert_allclose(cached.gauges[name](gv), gauge(gv), rtol=0, atol=1e-15)


def test_a_model_with_a_function_as_gauge_is_not_cached():
    from redcal.estimation.mechanism import cache_entry
    from redcal.estimation.mechanisms.tetra2dof import build

    model = build()
    closure = dataclasses.replace(model, gauges={"x": lambda g: np.eye(len(g))[:, :1]})
    assert cache_entry(model) is not None and cache_entry(closure) is None


def test_model_cache_folder_others_can_write_is_not_used(home):
    _load("tetra2dof")
    (entry,) = (home / "models").iterdir()
    data = json.loads(entry.read_text())
    data["parameters"][0]["nominal"] = 1e6  # a wrong geometry planted
    entry.write_text(json.dumps(data))
    assert _load("tetra2dof").parameters[0].nominal == 1e6  # the user's own folder: used
    (home / "models").chmod(0o777)
    model = _load("tetra2dof")
    assert type(model).__name__ == "Mechanism" and model.parameters[0].nominal != 1e6


@pytest.mark.parametrize("junk", [b"", b"not json", b"null", "bad code", "cut"])
def test_damaged_model_entry_is_built_again(home, junk):
    fresh = _load("tetra2dof")
    (entry,) = (home / "models").iterdir()
    text = entry.read_bytes()
    if junk == "cut":
        junk = text[: len(text) // 2]
    elif junk == "bad code":
        junk = text.replace(b'"source": "def', b'"source": "dfe', 1)  # code that cannot run
    entry.write_bytes(junk)
    again = _load("tetra2dof")
    assert type(again).__name__ == "Mechanism" and again.fingerprint == fresh.fingerprint
    assert json.loads(entry.read_text())["fingerprint"] == fresh.fingerprint  # rewritten
    assert type(_load("tetra2dof")).__name__ == "CachedMechanism"


def test_a_changed_copy_of_a_cached_model_is_the_changed_model(home):
    """dataclasses.replace with new equations gives a model of those equations, not the
    cache entry's (a sensor subset compiled anew, as test_identifiability builds one)."""
    fresh = _load("tetra2dof")
    cached = _load("tetra2dof")
    kw = dict(f_s=fresh.f_s.extract([0, 2], [0]), sensor_names=("sx", "sz"), _compiled=None)
    kw.update(groups={"actuators": ("qx", "qy"), "probes": ("sx", "sz")}, reading_units=None)
    a, b = dataclasses.replace(fresh, **kw), dataclasses.replace(cached, **kw)
    args = (fresh.p0[None], [[3.0, 4.0]], fresh.q_c0[None], fresh.true_geometry())
    ea, eb = a.evaluate(*args), b.evaluate(*args)
    assert eb["f_s"].shape == (1, 2) and b.n_s == 2
    for k in ea:
        np.testing.assert_allclose(eb[k], ea[k], rtol=1e-14, atol=0)


def test_scenario_data_comes_back_as_it_was_or_is_refused():
    from redcal.estimation.mechanism import _data, _value

    scenario = {"workspace": np.array([[-1.0, 1.0], [0.0, 2.0]]), "seed": 3, "d": {"a": [1.5]}}
    back = _value(json.loads(json.dumps(_data(scenario))))
    np.testing.assert_array_equal(back["workspace"], scenario["workspace"])
    assert back["workspace"].dtype == float and back["seed"] == 3 and back["d"] == {"a": [1.5]}
    for bad in ({"grid": (3, 3)}, {1: 2.0}, {"a": [(1, 2)]}):
        with pytest.raises(TypeError):
            _data(bad)
