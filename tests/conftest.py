"""Shared fixtures: models compile once per test session (the registry caches them)."""

import numpy as np
import pytest
from redcal.estimation.mechanisms import get
from redcal.estimation.simulate import grid, true_readings
from redcal.estimation.transforms import reading_covariance


@pytest.fixture(scope="session")
def tetra():
    return get("tetra2dof")


@pytest.fixture(scope="session")
def planar():
    return get("planar2r")


def scenario(model):
    """(true g, Sigma_as, grid settings, noise-free readings) of a model's reference scenario."""
    sc = model.scenario
    g = model.true_geometry()
    S = reading_covariance(model, sc["sigma_a"], sc["sigma_s"])
    q_a = grid(model, sc["grid"])
    return g, S, q_a, true_readings(model, q_a, g)


FIX = {"tetra2dof": ["l_post"], "planar2r": []}
FREE_TETRA = [n for n in get("tetra2dof").default_names if n not in FIX["tetra2dof"]]


@pytest.fixture(params=["tetra2dof", "planar2r"], scope="session")
def model(request):
    return get(request.param)


def rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1.0))


def central_differences(fun, x, h):
    """Central differences of fun along each entry of x's last axis, stacked last."""
    cols = []
    for j in range(x.shape[-1]):
        e = np.zeros(x.shape[-1])
        e[j] = h
        cols.append((fun(x + e) - fun(x - e)) / (2 * h))
    return np.stack(cols, axis=-1)
