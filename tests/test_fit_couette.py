"""granjax.fit on Couette velocity profiles: agreement with curve_fit; coverage and Cramér-Rao.

The model is ``granjax.couette.profile(..., fidelity="one_sided")``,
``ln v_n = log_v0 - n/lam_star - n(n+1)/(2 lam)``, fitted in ``v`` with Gaussian noise.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import optimize

import granjax  # noqa: F401  (x64)
from granjax.couette import profile
from granjax.fit import Param, fit_batch, least_squares

N = np.arange(10)
TRUTH = {"lam": 3.0, "lam_star": 5.0, "log_v0": 0.0}
SIGMA = 0.001
PARAMS = {"lam": Param(2.0, min=0.1), "lam_star": Param(3.0, min=0.1), "log_v0": Param(0.1)}


def velocity(n, lam, lam_star, log_v0):
    return jnp.exp(profile(n, lam=lam, lam_star=lam_star, log_v0=log_v0,
                           fidelity="one_sided", n_layers=int(N.size)).log_v)


def residuals(v, n, data):
    return (data - velocity(n, v["lam"], v["lam_star"], v["log_v0"])) / SIGMA


def test_model_is_the_closed_form():
    ln_v = -N / TRUTH["lam_star"] - N * (N + 1) / (2 * TRUTH["lam"])
    np.testing.assert_allclose(np.log(velocity(N, **TRUTH)), ln_v, rtol=1e-12, atol=1e-12)


def test_matches_curve_fit():
    data = np.asarray(velocity(N, **TRUTH)) + SIGMA * np.random.default_rng(0).normal(size=N.size)
    fit = least_squares(residuals, PARAMS, args=(N, data))

    def f(n, lam, lam_star, log_v0):
        return np.exp(log_v0 - n / lam_star - n * (n + 1) / (2 * lam))

    def jac(n, lam, lam_star, log_v0):  # exact, so that scipy's covariance is exact too
        v = f(n, lam, lam_star, log_v0)
        return np.stack([v * n * (n + 1) / (2 * lam**2), v * n / lam_star**2, v], axis=1)

    popt, pcov = optimize.curve_fit(f, N, data, p0=(2.0, 3.0, 0.1), sigma=np.full(N.size, SIGMA),
                                    absolute_sigma=True, jac=jac, xtol=1e-15, ftol=1e-15,
                                    gtol=1e-15)
    names = ("lam", "lam_star", "log_v0")
    np.testing.assert_allclose([fit.values[n] for n in names], popt, rtol=1e-6)
    np.testing.assert_allclose([fit.stderr[n] for n in names], np.sqrt(np.diag(pcov)), rtol=1e-6)


@pytest.mark.slow
def test_coverage_and_cramer_rao():
    count = 2000
    truth = np.asarray(velocity(N, **TRUTH))
    data = truth + SIGMA * np.random.default_rng(42).normal(size=(count, N.size))
    fits = fit_batch(residuals, PARAMS, (np.tile(N, (count, 1)), data))  # one vmapped batch
    assert bool(np.all(fits.converged))
    # inverse Fisher information at the truth
    jac = jax.jacfwd(lambda p: velocity(N, *p) / SIGMA)(jnp.asarray([3.0, 5.0, 0.0]))
    cramer_rao = np.sqrt(np.diag(np.linalg.inv(np.asarray(jac.T @ jac))))
    for i, name in enumerate(("lam", "lam_star")):
        est, err = np.asarray(fits.values[name]), np.asarray(fits.stderr[name])
        covered = np.mean(np.abs(est - TRUTH[name]) <= err)
        assert covered == pytest.approx(0.683, abs=0.03), (name, covered)
        assert np.std(est) == pytest.approx(cramer_rao[i], rel=0.10), (name, np.std(est))
