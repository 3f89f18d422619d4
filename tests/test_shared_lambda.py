"""The test of the paper's shared-lambda prediction (issue 20) against its reference distribution.

Joint velocity + density profiles are drawn from the model (velocity: the one-sided layer
solution (velsol); density: rho_cp (1 - a exp(-n/lam_rho)), (delta) with (phisol)) with known
Gaussian errors, so the likelihood-ratio statistic is chi-square with one degree of freedom under
the shared hypothesis (Wilks): the reference is scipy's chi2(1), not granjax's own output.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats

import granjax
from granjax import couette

N = np.arange(0, 24)
SCENE = {"scene": "couette", "fidelity": "one_sided", "data": {"velocity": {}, "density": {}}}


def joint(lam_v, lam_rho, seed, *, lam_star=1.2, a=0.3, rho_cp=0.6, rho_sigma=0.004):
    rng = np.random.default_rng(seed)
    v = np.exp(np.asarray(couette.profile(N, lam=lam_v, lam_star=lam_star, fidelity="one_sided").log_v))
    v_err = 0.03 * v + 1e-5
    rho = rho_cp * (1 - a * np.exp(-N / lam_rho))
    rho_err = np.full(N.size, rho_sigma)
    return {"velocity": pd.DataFrame({"n": N, "v": v + v_err * rng.normal(size=N.size), "v_err": v_err}),
            "density": pd.DataFrame({"n": N, "rho": rho + rho_err * rng.normal(size=N.size), "rho_err": rho_err})}


def _fit(data, **scene):
    return granjax.fit_scene({**SCENE, **scene}, data=data, progress=False)


@pytest.mark.slow
def test_different_lambdas_are_rejected_and_recovered():
    """lam_v = 3, lam_rho = 8: rejected with p < 1e-3; the separate link recovers both."""
    data = joint(3.0, 8.0, seed=1)
    test = _fit(data).tests["shared_lambda"]
    assert test["method"] == "chi2" and test["testable"]
    assert test["p_value"] < 1e-3 and test["statistic"] > stats.chi2.ppf(1 - 1e-3, 1)
    assert "reject" in test["verdict"] and "do not reject" not in test["verdict"]
    sep = _fit(data, lam_link="separate")
    # the test's separate fit is the separate scene's fit
    assert test["lam_v"]["value"] == pytest.approx(sep.parameters["lam_v"].value, rel=1e-6)
    assert test["lam_rho"]["value"] == pytest.approx(sep.parameters["lam_rho"].value, rel=1e-6)
    # recovery within the errors, over four draws: every pull (estimate - truth) / stderr below
    # 4 in size and their root mean square about 1 (one 3-sigma pull in 8 happens: seed 1's
    # lam_rho is 6.95 +/- 0.32)
    pulls = []
    for seed in (1, 2, 3, 4):
        fit = sep if seed == 1 else _fit(joint(3.0, 8.0, seed=seed), lam_link="separate")
        assert fit.statistics.status == "converged"
        for name, truth in (("lam_v", 3.0), ("lam_rho", 8.0)):
            est = fit.parameters[name]
            pulls.append((est.value - truth) / est.stderr)
    pulls = np.asarray(pulls)
    assert np.all(np.abs(pulls) < 4) and np.sqrt(np.mean(pulls ** 2)) < 2.0, pulls


@pytest.mark.slow
def test_shared_data_bootstrap_matches_chi2_and_the_size_is_nominal():
    """Data from the shared model (lam = 4 for both): not rejected at 1 %; the parametric
    bootstrap's p-value agrees with the chi-square one (both apply here: no parameter near a
    bound), and over 400 draws from the shared model the chi-square test rejects at the rate of
    its level, within binomial error; the bootstrap statistic's quantiles are chi2(1)'s."""
    from granjax.scene import _api
    from granjax.scene.kinds.couette import _model as _couette
    from granjax.scene._load import load_scene
    from granjax.scene._shared_lambda import shared_lambda_test

    sc = load_scene(dict(SCENE), joint(4.0, 4.0, seed=7))
    opts = _api._options(sc)
    p = _couette.plan(sc, None)
    fits, choices = _couette.fit(sc, p, opts)
    fid = choices[0][0]
    n_boot = 400
    test, _ = shared_lambda_test(sc, p, fits, fid, opts, n_bootstrap=n_boot, method="bootstrap")
    assert test["method"] == "bootstrap" and test["n_bootstrap"] >= 0.98 * n_boot
    assert test["parameters_at_bounds"] == []
    assert test["p_value"] > 0.01 and test["p_value_chi2"] > 0.01
    assert abs(test["p_value"] - test["p_value_chi2"]) < 4 * test["mc_error"] + 0.02
    b = test["n_bootstrap"]
    for level, size in test["chi2_size"].items():
        assert abs(size - level) <= 3 * np.sqrt(level * (1 - level) / b) + 1.0 / b, (level, size)
    q = test["bootstrap_statistic_quantiles"]
    # sampling error of the q-quantile of b draws: sqrt(q(1-q)/b) / f(x_q), f the chi2(1) density
    for level, got in q.items():
        x = stats.chi2.ppf(level, 1)
        se = np.sqrt(level * (1 - level) / b) / stats.chi2.pdf(x, 1)
        assert abs(got - x) < 4 * se, (level, got, x, se)


@pytest.mark.slow
def test_flat_density_is_not_testable():
    """A density table without a free-volume profile (a = 0) cannot test the link: the verdict
    says so instead of "do not reject"."""
    data = joint(4.0, 4.0, seed=3, a=0.0)
    test = _fit(data).tests["shared_lambda"]
    assert not test["testable"] and test["verdict"].startswith("not testable")


@pytest.mark.slow
def test_bootstrap_draws_option():
    """``[options] shared_lambda_bootstrap``: 0 gives the chi-square p-value even where a parameter
    is on a bound (and the verdict says the chi-square law need not hold there); a negative count
    is bad input."""
    data = joint(4.0, 4.0, seed=3, a=0.0)  # a = 0 is on its bound: the bootstrap would be used
    test = _fit(data, options={"shared_lambda_bootstrap": 0}).tests["shared_lambda"]
    assert test["parameters_at_bounds"]
    assert test["method"] == "chi2" and test["n_bootstrap"] == 0
    assert test["p_value"] == test["p_value_chi2"]
    assert "need not hold" in test["verdict"]
    with pytest.raises(granjax.DataError, match="shared_lambda_bootstrap"):
        _fit(data, options={"shared_lambda_bootstrap": -1})
    with pytest.raises(granjax.DataError, match="shared_lambda_bootstrap"):
        granjax.fit_scene({"scene": "incline", "options": {"shared_lambda_bootstrap": 10},
                           "data": {"flow": {}}},
                          data={"flow": pd.DataFrame({"theta_deg": [25.0, 26.0], "h": [10.0, 12.0],
                                                      "u": [1.0, 1.5]})})


def test_a_draw_is_settled_when_its_likelihood_no_longer_moves():
    """The bootstrap stops a draw whose -2 ln L moved by at most 1e-9 (relative, at least
    absolute) over a pass (_shared_lambda._settled): its T* is then known to that accuracy."""
    from granjax.scene._shared_lambda import _SETTLED, _settled

    assert _SETTLED == 1e-9
    assert _settled(45.0, 45.0 + 4e-8) and not _settled(45.0, 45.0 + 5e-8)
    assert _settled(0.0, 1e-9) and not _settled(0.0, 2e-9)  # absolute near 0
    assert _settled(-45.0, -45.0 - 4e-8)
    assert not _settled(float("nan"), 1.0) and not _settled(1.0, float("inf"))


def test_the_bootstrap_verdict_has_its_exact_size():
    """The Monte-Carlo test's rule p <= alpha with p = (1 + #{T* >= T}) / (B + 1): under a true
    null T and its B draws are exchangeable, so with B = 99 it rejects exactly 5 % of the time
    (at most 4 draws reach T) and with B = 200 10/201 of the time; p < alpha would give 4 %."""
    from granjax.scene._shared_lambda import rejects

    assert rejects(5 / 100) and not rejects(6 / 100) and rejects(10 / 201) and not rejects(11 / 201)
    rng = np.random.default_rng(5)
    n = 40_000
    for b, size, strict in ((99, 0.05, 0.04), (200, 10 / 201, 10 / 201)):
        t = rng.standard_normal((n, b + 1))  # column 0: the data's statistic, the rest: its draws
        p = (1 + np.sum(t[:, 1:] >= t[:, :1], axis=1)) / (b + 1)
        rate = np.mean([rejects(x) for x in p])
        assert abs(rate - size) < 4 * np.sqrt(size * (1 - size) / n), (b, rate)
        assert abs(np.mean(p < 0.05) - strict) < 4 * np.sqrt(strict * (1 - strict) / n), (b, np.mean(p < 0.05))
