"""granjax.couette under JAX transformations: plain, jit, vmap, grad/jvp, float32."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax import couette

N = np.arange(25)
PARAMS = dict(lam=2.0, lam_star=1.2, log_v0=-0.3)


def log_v(fidelity, lam, lam_star, log_v0, n=N):
    return couette.profile(n, lam=lam, lam_star=lam_star, log_v0=log_v0, fidelity=fidelity).log_v


@pytest.mark.parametrize("fidelity", couette.FIDELITIES)
@pytest.mark.slow
def test_jit_equals_plain(fidelity):
    plain = log_v(fidelity, **PARAMS)
    jitted = jax.jit(lambda a, b, c: log_v(fidelity, a, b, c))(*PARAMS.values())
    np.testing.assert_array_equal(plain, jitted)


@pytest.mark.parametrize("fidelity", couette.FIDELITIES)
@pytest.mark.slow
def test_vmap_over_parameters(fidelity):
    lams = jnp.array([1.0, 2.0, 5.0])
    stars = jnp.array([0.5, 1.2, 0.8])
    batched = jax.vmap(lambda a, b: log_v(fidelity, a, b, 0.0))(lams, stars)
    for i in range(3):
        np.testing.assert_allclose(batched[i], log_v(fidelity, lams[i], stars[i], 0.0), rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("fidelity", couette.FIDELITIES)
@pytest.mark.slow
def test_vmap_over_profiles(fidelity):
    """Many profiles with traced layer indices: one compile with a static n_layers."""
    ns = jnp.stack([jnp.arange(10), jnp.arange(10) * 2, jnp.arange(10)[::-1]])
    f = jax.vmap(
        lambda n: couette.profile(n, lam=2.0, lam_star=1.0, fidelity=fidelity, n_layers=19).log_v
    )
    out = f(ns)
    for i in range(3):
        np.testing.assert_allclose(out[i], log_v(fidelity, 2.0, 1.0, 0.0, n=np.asarray(ns[i])), rtol=1e-13, atol=1e-13)


def central_difference(fn, x, h):
    return (fn(x + h) - fn(x - h)) / (2 * h)


@pytest.mark.parametrize("fidelity", couette.FIDELITIES)
@pytest.mark.parametrize("argnum", [0, 1, 2])
@pytest.mark.slow
def test_grad_matches_finite_differences(fidelity, argnum):
    """d(sum of ln v weighted)/d(lam, lam_star, log_v0): exact (implicit for coupled) vs FD."""
    w = jnp.linspace(0.1, 1.0, N.size)

    def scalar(*p):
        return jnp.sum(w * log_v(fidelity, *p))

    p0 = list(PARAMS.values())
    g = jax.grad(scalar, argnums=argnum)(*p0)
    assert np.isfinite(g)

    def along(x):
        p = list(p0)
        p[argnum] = x
        return scalar(*p)

    fd = central_difference(along, p0[argnum], 1e-5)
    np.testing.assert_allclose(g, fd, rtol=1e-6)


# the coupled case compiles the closure's nested solve twice (10 s): slow tier
@pytest.mark.parametrize("fidelity", [pytest.param(f, marks=pytest.mark.slow) if f == "coupled" else f
                                      for f in couette.FIDELITIES])
def test_jvp_matches_grad(fidelity):
    def f(lam):
        return log_v(fidelity, lam, 1.2, 0.0)

    primal, tangent = jax.jvp(f, (2.0,), (1.0,))
    jac = jax.jacrev(f)(2.0)
    np.testing.assert_allclose(tangent, jac, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(primal, f(2.0))


def test_coupled_gradient_is_implicit_not_unrolled():
    """The coupled solve's derivative comes from lax.custom_root (no while_loop is differentiated:
    reverse mode through a while_loop would raise)."""
    jaxpr = jax.make_jaxpr(jax.grad(lambda lam: log_v("coupled", lam, 1.0, 0.0)[5]))(2.0)
    assert "while" in str(jaxpr)  # the forward Newton solve
    g = jax.grad(lambda lam: log_v("coupled", lam, 1.0, 0.0)[5])(2.0)
    assert np.isfinite(g)


def test_density_gradients():
    phi = jnp.exp(-jnp.arange(6) / 2.0)
    g = jax.grad(lambda r, a: jnp.sum(couette.density(phi, rho_cp=r, a=a)), argnums=(0, 1))(0.64, 0.3)
    np.testing.assert_allclose(g[0], np.sum(1 - 0.3 * phi))
    np.testing.assert_allclose(g[1], -0.64 * np.sum(phi))


@pytest.mark.parametrize("fidelity", couette.FIDELITIES)
@pytest.mark.slow
def test_float32(fidelity):
    f32 = couette.profile(N, lam=jnp.float32(2.0), lam_star=jnp.float32(1.2), fidelity=fidelity)
    f64 = couette.profile(N, lam=2.0, lam_star=1.2, fidelity=fidelity)
    assert f32.log_v.dtype == jnp.float32 and f32.phi.dtype == jnp.float32
    assert bool(f32.exists)
    rel = np.abs(np.asarray(f32.log_v, float) - f64.log_v) / np.maximum(np.abs(f64.log_v), 1)
    assert rel.max() < 1e-5
    g = jax.grad(lambda lam: jnp.sum(couette.profile(N, lam=lam, lam_star=jnp.float32(1.2), fidelity=fidelity).log_v))(jnp.float32(2.0))
    assert g.dtype == jnp.float32 and np.isfinite(g)


def test_float32_deep_log_v():
    """ln v = -1e5 is representable in float32 even though v is not."""
    n = np.arange(633)
    p = couette.profile(n, lam=jnp.float32(2.0), lam_star=jnp.float32(1.0), fidelity="symmetric")
    ref = couette.profile(n, lam=2.0, lam_star=1.0, fidelity="symmetric").log_v
    assert np.all(np.isfinite(p.log_v))
    np.testing.assert_allclose(np.asarray(p.log_v, float), ref, rtol=1e-6, atol=1e-4)


def test_flag_instead_of_raise_under_jit():
    f = jax.jit(jax.vmap(lambda ls: couette.profile(N, lam=2.0, lam_star=ls, fidelity="coupled")))
    out = f(jnp.array([1.0, 4.5]))
    np.testing.assert_array_equal(out.exists, [True, False])
    assert int(out.status[1]) == 3
    assert np.all(np.isfinite(out.log_v))
