"""Active bounds, not nearby ones (issue 37, item 3).

A parameter is held at a bound only when the bound is active (its Karush-Kuhn-Tucker multiplier
is positive: the unconstrained optimum lies beyond it). At an interior optimum a hundredth of an
error bar from a bound it keeps its error bar, and derivatives through the fit are those of the
unconstrained fit. References: the same fit without the bound (error bars), and central
differences of refits (derivatives).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax  # noqa: F401  (x64)
from granjax.fit import Param, least_squares

SIGMA = 0.02
X = jnp.linspace(0.0, 5.0, 25)
DATA = jnp.asarray(1.3 * np.exp(-np.asarray(X) / 1.7)
                   + SIGMA * np.random.default_rng(1).standard_normal(25))
DIRECTION = jnp.asarray(np.random.default_rng(2).standard_normal(25))


def _residuals(p, x, y):
    return (y - p["A"] * jnp.exp(-x / p["L"])) / SIGMA


def _fit(y, start=1.0, **bounds):
    return least_squares(_residuals, {"A": Param(1.0), "L": Param(start, **bounds)}, args=(X, y))


def _values(result):
    return jnp.stack([result.values["A"], result.values["L"]])


def _refit_differences(fit_of, h=1e-4):
    """Central differences of refits along DIRECTION (Richardson from h and h/2)."""
    def central(step):
        return (fit_of(DATA + step * DIRECTION) - fit_of(DATA - step * DIRECTION)) / (2 * step)
    return (4 * central(h / 2) - central(h)) / 3


FREE = _fit(DATA, min=0.1)
L_HAT, L_ERR = float(FREE.values["L"]), float(FREE.stderr["L"])


@pytest.mark.parametrize("side", ["max", "min"])
@pytest.mark.slow
def test_interior_optimum_next_to_a_bound_keeps_its_error_bar_and_gradient(side):
    """The bound a hundredth of an error bar beyond the optimum (the old distance rule held the
    parameter there: within 1 % of its error bar)."""
    edge = L_HAT + 0.009 * L_ERR if side == "max" else L_HAT - 0.009 * L_ERR
    other = {"min": 0.1, "start": 1.0} if side == "max" else {"max": 10.0, "start": 3.0}
    bounds = {side: edge, **other}
    fit = _fit(DATA, **bounds)
    assert fit.stderr_reason["L"] == ""
    np.testing.assert_allclose(float(fit.values["L"]), L_HAT, rtol=1e-9)
    np.testing.assert_allclose(float(fit.stderr["L"]), L_ERR, rtol=1e-6)
    np.testing.assert_allclose(float(fit.stderr["A"]), float(FREE.stderr["A"]), rtol=1e-6)

    def fit_of(y):
        return _values(_fit(y, **bounds))

    exact = jax.jacrev(fit_of)(DATA) @ DIRECTION
    assert float(jnp.abs(exact[1])) > 0.1  # L moves with the data: not frozen
    np.testing.assert_allclose(np.asarray(exact), np.asarray(_refit_differences(fit_of)), rtol=1e-5)


@pytest.mark.slow
def test_active_bound_holds_the_parameter_and_its_gradient_is_zero():
    """The bound two error bars inside the unconstrained optimum: L is held (no error bar, the
    flag says why), its derivative is 0 and A's is that of the fit with L fixed at the bound."""
    edge = L_HAT - 2 * L_ERR
    fit = _fit(DATA, min=0.1, max=edge)
    assert fit.stderr_reason["L"] == "at bound"
    assert np.isnan(float(fit.stderr["L"]))
    np.testing.assert_allclose(float(fit.values["L"]), edge, rtol=1e-9)

    def fit_of(y):
        return _values(_fit(y, min=0.1, max=edge))

    exact = jax.jacrev(fit_of)(DATA) @ DIRECTION
    fd = _refit_differences(fit_of)
    assert float(exact[1]) == 0.0 and abs(float(fd[1])) < 1e-12
    np.testing.assert_allclose(float(exact[0]), float(fd[0]), rtol=1e-5)
    held = least_squares(_residuals, {"A": Param(1.0), "L": Param(edge, vary=False)}, args=(X, DATA))
    np.testing.assert_allclose(float(fit.stderr["A"]), float(held.stderr["A"]), rtol=1e-6)
