"""Checks every mechanism family's tests share (hexapod, tripod, five-bar, delta, DH): the
scenario's reading covariance, the whitened identification Jacobian, the Monte Carlo NEES
against the linear covariance, and a bad model file through the CLI. Each family's test
keeps its own assertions and tolerances; these compute what they assert on."""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest
from redcal.estimation.errors import InputError
from redcal.estimation.linalg import left, whitener
from redcal.estimation.models import load_model
from redcal.estimation.redundancy import redundancy
from redcal.estimation.simulate import true_readings
from redcal.studies.families import scenario_Sigma

from .conftest import central_differences


def whitened_H(model, q_a, g, Sigma=None):
    """H at noise-free readings of settings q_a, whitened by Sigma (default the scenario's)
    and scaled by the tolerances: (K n_r, n_g). Asserts that every pose converged."""
    Sigma = scenario_Sigma(model) if Sigma is None else Sigma
    red = redundancy(model, true_readings(model, q_a, g), g, Sigma)
    assert red.converged.all()
    return left(whitener(Sigma, "Sigma"), red.H).reshape(-1, len(g)) * model.tolerances


def scaled_gauges(model, g, names=None):
    """The model's gauge directions at g (all, or those ``names``) side by side, scaled like
    ``whitened_H``'s columns."""
    names = list(model.gauges) if names is None else names
    return np.hstack([model.gauges[k](g) for k in names]) / model.tolerances[:, None]


def monte_carlo_nees(model, names, q_a, trials, seed, prior=None):
    """NEES and std ratios of the parameters ``names`` (the others held at the truth) over
    ``trials`` noisy copies of the readings at settings q_a (the scenario's noise), against
    the linear covariance (with the tolerance prior's information when ``prior``): the
    families study's computation (``redcal.studies.families``), one chunk from seed + 1. Returns
    NEES, its 95% chi-square band per trial, the ratios of spread to predicted std."""
    from redcal.studies import families

    with_prior = prior is not None
    out = families.chunk(model, names, q_a, trials, seed + 1, with_prior)
    s = families.summarise(model, names, q_a, [out], with_prior)
    assert s["failed"] == 0, s["failed"]
    return s["nees_mean"], s["nees_band"], np.asarray(s["std_ratio"])


def check_bad_model_file(path, text, expect, monkeypatch, capsys):
    """The model file ``text`` at ``path``: ``identify`` exits 2 naming the file with an
    error matching ``expect``, without a traceback; loading it raises InputError."""
    from redcal.cli import main

    path.write_text(text)
    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)
    code = main(["identify", "--model", str(path)])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and str(path) in err and re.search(expect, err), err
    with pytest.raises(InputError):
        load_model(str(path))


def truth_with_nominal(model, names):
    """The model's true geometry with the parameters ``names`` (a gauge fix) at nominal."""
    g = model.true_geometry()
    idx = model.index(list(names))
    g[idx] = model.nominal[idx]
    return g


def noise_free_fit(model, q_a, g, fix, Sigma=None):
    """The Calibrator's fit, the parameters ``fix`` held, of the noise-free readings of
    settings q_a at geometry g (Sigma default the scenario's)."""
    from redcal.estimation.calibrate import Calibrator

    Sigma = scenario_Sigma(model) if Sigma is None else Sigma
    return Calibrator(model, fix=list(fix), Sigma_as=Sigma).fit(true_readings(model, q_a, g))


def jacobian_and_differences(model, args, block, value, arg, h):
    """The Jacobian ``block`` of f_c or f_s (``value``) at args = (p, q_a, q_c, g) and its
    central differences in argument ``arg`` with step h."""
    args = list(args)
    b = model.evaluate(*args)
    b.update(model.evaluate_param(*args))

    def fun(x):
        a = list(args)
        a[arg] = x
        return model.evaluate(*a)[value]

    return b[block], central_differences(fun, np.asarray(args[arg], float), h)


def H_and_differences(model, q, g, Sigma, h):
    """H at readings q and geometry g and the central differences (step h) of Delta_q(g)."""
    H = redundancy(model, q, g, Sigma).H

    def dq(gv):
        return redundancy(model, q, gv, Sigma, jacobians=False).delta_q

    return H, central_differences(dq, g, h)
