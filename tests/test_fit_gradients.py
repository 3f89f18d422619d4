"""Exact derivatives through ``least_squares`` (implicit differentiation at the optimum).

References independent of the engine's derivative code: central finite differences of refits
(the fit run again at ``args +- h d``), closed forms for weighted linear least squares, and the
exact scaling ``beta ~ L`` of the incline collapse. Split by transformation: reverse mode
(``jax.grad``/``jacrev``) against forward mode (``jacfwd``), under ``jit``, under ``vmap``
(``fit_batch``), and in float32.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax  # noqa: F401  (x64)
from benchmarks import _fit_problems as P
from granjax.fit import Param, fit_batch, least_squares

# Central differences of refits, Richardson-extrapolated from steps h and h/2 with h = 1e-3 of
# the direction's scale: the truncation error is O(h^4) ~ 1e-12 relative, and the refits' own
# end-point scatter (about 3e-10 relative on the ill-conditioned NIST Misra1a, where LM stops at
# the rounding floor) enters divided by h, ~3e-7. A plain central difference cannot reach 1e-6
# there: with h = 1e-4 that scatter gives 3e-6, with h = 1e-3 its O(h^2) truncation on the
# error bars 1e-4.
FD_STEP = 1e-3
FD_RTOL = 1e-6


def _outputs(result, names):
    """The fitted values and error bars of ``names`` as one vector."""
    return jnp.concatenate([jnp.stack([result.values[n] for n in names]),
                            jnp.stack([result.stderr[n] for n in names])])


def _assert_matches_differences(exact, fn, a, direction):
    """``exact`` (a directional derivative) against differences of ``fn`` along ``direction``."""

    def central(h):
        return (fn(a + h * direction) - fn(a - h * direction)) / (2 * h)

    fd = (4 * central(FD_STEP / 2) - central(FD_STEP)) / 3
    np.testing.assert_allclose(np.asarray(exact), np.asarray(fd), rtol=FD_RTOL,
                               atol=FD_RTOL * float(jnp.max(jnp.abs(fd))))


def _check_against_refits(fit_of, a, direction):
    """``jacrev(fit_of)(a) @ direction`` against finite differences of refits."""
    _assert_matches_differences(jax.jacrev(fit_of)(a) @ direction, fit_of, a, direction)


@pytest.mark.slow
def test_couette_matches_refits():
    """Symmetric Couette model (its closure has a while_loop in the parameters, which reverse
    mode must not differentiate): values and error bars of log_v0 and lam with respect to the
    data, the error bars and lam_star, a fixed parameter passed as a tracer."""
    prob = P.couette3()
    n, v, sv = prob.gj_args
    m = v.size

    def fit_of(a):
        params = {**prob.params, "lam_star": Param(a[-1], vary=False)}
        res = least_squares(prob.gj_residuals, params, args=(n, a[:m], a[m:2 * m]))
        return _outputs(res, ("log_v0", "lam"))

    rng = np.random.default_rng(3)
    a = jnp.concatenate([v, sv, jnp.asarray([P.COUETTE_TRUTH["lam_star"]])])
    direction = jnp.asarray(np.concatenate([sv * rng.normal(size=m),
                                            0.1 * sv * rng.normal(size=m), [0.1]]))
    _check_against_refits(fit_of, a, direction)


@pytest.mark.slow
def test_incline_matches_refits_and_the_exact_scaling():
    """Rational h_stop collapse: data and the fixed L. beta and L enter only as beta / L, so
    d beta / d L = beta / L and mu_1, mu_2 do not depend on L (exactly)."""
    prob = P.incline3()
    theta, h, u, u_err = prob.gj_args
    names = prob.names

    def fit_of(a):
        params = {**prob.params, "L": Param(a[-1], vary=False)}
        return _outputs(least_squares(prob.gj_residuals, params,
                                      args=(theta, h, a[:-1], u_err)), names)

    rng = np.random.default_rng(4)
    a = jnp.concatenate([u, jnp.asarray([P.INCLINE_TRUTH["L"]])])
    direction = jnp.asarray(np.concatenate([u_err * rng.normal(size=u.size), [0.05]]))
    jac = jax.jacrev(fit_of)(a)
    _assert_matches_differences(jac @ direction, fit_of, a, direction)
    res = least_squares(prob.gj_residuals, prob.params, args=prob.gj_args)
    beta, L = float(res.values["beta"]), P.INCLINE_TRUTH["L"]
    np.testing.assert_allclose(float(jac[0, -1]), beta / L, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(jac[1:3, -1]), 0.0, atol=1e-9)


def _polished_nist(prob, params, y):
    """Reference values and error bars at data ``y``: a refit, then two Newton steps on the cost
    (``jax.hessian`` in forward mode, equilibrated solve) and the curve_fit covariance
    ``chi2 / dof (J^T J)^-1`` in NumPy. LM stops up to ~4e-9 relative short of the minimum of
    these ill-conditioned problems (Thurber, from a start off the optimum), which a difference
    quotient divides by h; two Newton steps bring that to rounding level."""
    x, _, model, k = prob.gj_args

    def resid(b):
        return prob.gj_residuals(dict(zip(prob.names, b)), x, y, model, k)

    res = least_squares(prob.gj_residuals, params, args=(x, y, model, k), absolute_sigma=False,
                        max_steps=3000)
    b = jnp.stack([res.values[n] for n in prob.names])
    cost = lambda b: 0.5 * jnp.sum(jnp.square(resid(b)))  # noqa: E731
    for _ in range(2):
        g, hess = jax.jacfwd(cost)(b), jax.jacfwd(jax.jacfwd(cost))(b)
        d = jnp.sqrt(jnp.diag(hess))
        b = b - jnp.linalg.solve(hess / jnp.outer(d, d), g / d) / d
    jac = np.asarray(jax.jacfwd(resid)(b))
    r = np.asarray(resid(b))
    cov = np.linalg.inv(jac.T @ jac) * (r @ r) / (r.size - b.size)
    return jnp.concatenate([b, jnp.asarray(np.sqrt(np.diag(cov)))])


@pytest.mark.parametrize("name", ["Misra1a", "BoxBOD", "Thurber"])
@pytest.mark.slow
def test_nist_values_and_stderr_match_refits(name):
    """NIST problems (absolute_sigma=False: the error bars scale with the reduced chi2, which
    depends on the data too), from the certified values, derivative with respect to y."""
    prob = P.nist(name)
    x, y, model, k = prob.gj_args
    params = {n: Param(float(c)) for n, c in zip(prob.names, prob.truth)}

    def fit_of(y_):
        return _outputs(least_squares(prob.gj_residuals, params, args=(x, y_, model, k),
                                      absolute_sigma=False, max_steps=3000), prob.names)

    # the options of the refits (max_steps=3000): the program _polished_nist runs, not one more
    res = least_squares(prob.gj_residuals, params, args=prob.gj_args, absolute_sigma=False,
                        max_steps=3000)
    direction = jnp.asarray(float(jnp.sqrt(res.redchi))
                            * np.random.default_rng(5).normal(size=y.size))
    exact = jax.jacrev(fit_of)(y) @ direction
    _assert_matches_differences(exact, lambda y_: _polished_nist(prob, params, y_), y,
                                direction)


# ------------------------------------------------------------------- closed forms (linear)

T = np.linspace(0.0, 2.0, 15)
DESIGN = np.stack([np.ones_like(T), T, T**2], axis=1)
SIGMA = 0.2 + 0.1 * T
Y = DESIGN @ np.array([1.0, 0.5, -0.3]) + SIGMA * np.random.default_rng(6).normal(size=T.size)


def _poly(values, t, y, sigma):
    return (values["a"] + values["b"] * t + values["c"] * t**2 - y) / sigma


POLY = {"a": 0.0, "b": 0.0, "c": 0.0}


@pytest.mark.slow
def test_linear_closed_form_and_forward_equals_reverse():
    """x = C A^T W y, C = (A^T W A)^-1 with W = diag(1/sigma^2): dx/dy = C A^T W,
    dC/dsigma_i = 2 C a_i a_i^T C / sigma_i^3, d chi2/dy = -2 r / sigma (envelope theorem);
    jacrev and jacfwd agree."""
    t = jnp.asarray(T)

    def f(y_, sigma_):
        res = least_squares(_poly, POLY, args=(t, y_, sigma_))
        return jnp.stack([res.values[n] for n in "abc"]), res.covariance, res.chi2

    args = (jnp.asarray(Y), jnp.asarray(SIGMA))
    rev = jax.jacrev(f, argnums=(0, 1))(*args)
    fwd = jax.jacfwd(f, argnums=(0, 1))(*args)
    for a, b in zip(jax.tree.leaves(rev), jax.tree.leaves(fwd)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-14)
    (dx_dy, _), (_, dcov_ds), (dchi2_dy, _) = rev
    w = 1 / SIGMA**2
    cov = np.linalg.inv(DESIGN.T @ (w[:, None] * DESIGN))
    np.testing.assert_allclose(np.asarray(dx_dy), cov @ DESIGN.T * w, rtol=1e-9, atol=1e-12)
    ref = 2 * np.einsum("ij,nj,nk,kl->iln", cov, DESIGN, DESIGN, cov) / SIGMA**3
    np.testing.assert_allclose(np.asarray(dcov_ds), ref, rtol=1e-9, atol=1e-14)
    x = cov @ DESIGN.T @ (w * Y)
    r = (DESIGN @ x - Y) / SIGMA
    np.testing.assert_allclose(np.asarray(dchi2_dy), -2 * r / SIGMA, rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_parameter_at_bound_has_zero_derivative():
    """A slope held at its bound 0 (the data fall): d b / d y = 0, and the intercept is the
    weighted mean with b fixed, d a / d y_i = w_i / sum(w)."""
    t = jnp.asarray(T)
    y = jnp.asarray(2.0 - 0.5 * T + SIGMA * np.random.default_rng(7).normal(size=T.size))
    sigma = jnp.asarray(SIGMA)
    params = {"a": 0.0, "b": Param(0.3, min=0.0)}

    def line(values, t, y, sigma):
        return (values["a"] + values["b"] * t - y) / sigma

    res = least_squares(line, params, args=(t, y, sigma))
    assert res.stderr_reason["b"] == "at bound"
    grad = jax.jacrev(lambda y_: jnp.stack(
        [least_squares(line, params, args=(t, y_, sigma)).values[n] for n in "ab"]))(y)
    w = 1 / SIGMA**2
    np.testing.assert_array_equal(np.asarray(grad[1]), 0.0)
    np.testing.assert_allclose(np.asarray(grad[0]), w / w.sum(), rtol=1e-9)


@pytest.mark.slow
def test_grad_under_jit_equals_eager():
    t, y, sigma = (jnp.asarray(a) for a in (T, Y, SIGMA))

    def f(y_, sigma_):
        res = least_squares(_poly, POLY, args=(t, y_, sigma_))
        return res.values["c"] + res.stderr["b"] + res.chi2

    eager = jax.grad(f, argnums=(0, 1))(y, sigma)
    jitted = jax.jit(jax.grad(f, argnums=(0, 1)))(y, sigma)
    for a, b in zip(eager, jitted):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-15)


@pytest.mark.slow
def test_grad_under_vmap_fit_batch():
    """``fit_batch`` in chunks of 2 (a vmap inside lax.map): each member's gradient is that of
    its own fit."""
    rng = np.random.default_rng(8)
    ys = jnp.asarray(Y + SIGMA * rng.normal(size=(3, T.size)))
    t, sigma = jnp.asarray(T), jnp.asarray(SIGMA)

    def total(ys_):
        res = fit_batch(_poly, POLY, (t, ys_, sigma), in_axes=(None, 0, None),
                        chunk_size=2)
        return jnp.sum(res.values["b"] + res.stderr["a"])

    def single(y_):
        res = least_squares(_poly, POLY, args=(t, y_, sigma))
        return res.values["b"] + res.stderr["a"]

    batched = jax.grad(total)(ys)
    for k in range(3):
        np.testing.assert_allclose(np.asarray(batched[k]), np.asarray(jax.grad(single)(ys[k])),
                                   rtol=1e-10, atol=1e-13)


@pytest.mark.slow
def test_grad_float32():
    """float32 data: the gradient is float32 and agrees with the float64 one to float32
    accuracy (the fit itself stops at float32 tolerances)."""
    t, sigma = jnp.asarray(T), jnp.asarray(SIGMA)

    def f(y_):
        return least_squares(_poly, POLY, args=(t.astype(y_.dtype), y_,
                                                sigma.astype(y_.dtype))).values["c"]

    g32 = jax.grad(f)(jnp.asarray(Y, jnp.float32))
    g64 = jax.grad(f)(jnp.asarray(Y))
    assert g32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(g32), np.asarray(g64), rtol=1e-3,
                               atol=1e-4 * float(jnp.max(jnp.abs(g64))))
