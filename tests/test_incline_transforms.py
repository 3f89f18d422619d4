"""granjax.incline under grad (at its singular points), jit, vmap and in float32.

Gradients are compared with mpmath derivatives (``mp.diff``, one-sided where the function jumps)
of the closed forms written out in tests/test_incline.py, or with numpy finite differences of
a function that is constant on the branch the point belongs to.
"""

import math

import jax
import jax.numpy as jnp
import mpmath as mp
import numpy as np
import pytest
import granjax  # noqa: F401  (x64)
from granjax import incline as inc

from .test_incline import (  # the hand-written references
    BETA_FP, FAMILIES, PARAMS, RATIONAL_FP, THRESHOLD, mp_h_stop, mp_velocity, theta_at,
)

PROFILE = dict(h=2.0, theta=0.5, xi=0.4, amplitude=1.3, g=9.81)


def mp_grad(f, args, directions=None):
    """d f / d args[i] for each i, by mpmath numerical differentiation of an mpmath f.

    ``directions[i]``: 0 central, +1 forward, -1 backward (one-sided at a jump).
    """
    out = []
    for i, direction in enumerate(directions or [0] * len(args)):
        def partial(x, i=i):
            return f(*(x if j == i else a for j, a in enumerate(args)))
        out.append(float(mp.diff(partial, mp.mpf(args[i]), direction=direction)))
    return np.array(out)


def jax_grad(f, args):
    return np.array(jax.grad(f, argnums=tuple(range(len(args))))(*args))


def assert_all_finite(tree):
    for leaf in jax.tree_util.tree_leaves(tree):
        assert np.all(np.isfinite(np.asarray(leaf)))


# ------------------------------------------------------------------------------------------
# gradients at the singular points
# ------------------------------------------------------------------------------------------


def _froude_args(family, h, theta):
    return (h, theta, BETA_FP, *PARAMS[family].values())


def _froude(family):
    names = tuple(PARAMS[family])

    def f(h, theta, beta, *p):
        return inc.froude(h, theta, beta=beta, family=family, **dict(zip(names, p)))

    def mp_f(h, theta, beta, *p):  # the flowing branch of the flow rule, by hand
        return beta * h / mp_h_stop(family, theta, dict(zip(names, p)))

    return f, mp_f


@pytest.mark.parametrize("family", FAMILIES)
def test_grad_at_h_equal_h_stop(family):
    f, mp_f = _froude(family)
    theta = theta_at(family, 0.1)
    at = float(inc.h_stop(theta, family=family, **PARAMS[family]))
    args = _froude_args(family, at, theta)
    assert float(f(*args)) == 0.0  # h <= h_stop: not flowing (the rule jumps 0 -> beta here)
    g = jax_grad(f, args)
    # non-flowing branch: constant 0, so its one-sided (backward) difference is exactly 0
    backward = (float(f(*args)) - float(f(at * (1 - 1e-9), *args[1:]))) / (at * 1e-9)
    np.testing.assert_array_equal(g, 0.0)
    assert backward == 0.0
    # just above, on the flowing branch: all derivatives equal mpmath's
    above = _froude_args(family, at * (1 + 1e-9), theta)
    np.testing.assert_allclose(jax_grad(f, above), mp_grad(mp_f, above), rtol=1e-10)


@pytest.mark.parametrize("family", FAMILIES)
def test_grad_at_tan_theta_just_above_threshold(family):
    p = PARAMS[family]
    theta = theta_at(family, 1e-12)
    names = tuple(p)

    def hs(theta, *q):
        return inc.h_stop(theta, family=family, **dict(zip(names, q)))

    args = (theta, *p.values())
    g = jax_grad(hs, args)
    assert_all_finite(g)
    # one ulp of tan(theta) is ~5e-5 of tan(theta) - mu_1 = 1e-12: that is the conditioning
    ref = mp_grad(lambda th, *q: mp_h_stop(family, th, dict(zip(names, q))), args)
    np.testing.assert_allclose(g, ref, rtol=1e-3)
    # a layer twice as thick as this (huge) h_stop flows; the flow-rule gradients match too
    f, mp_f = _froude(family)
    fargs = _froude_args(family, 2 * float(mp_h_stop(family, theta, p)), theta)
    np.testing.assert_allclose(jax_grad(f, fargs), mp_grad(mp_f, fargs), rtol=1e-3)


@pytest.mark.parametrize("family", FAMILIES)
def test_grad_below_threshold(family):
    p = PARAMS[family]
    f, _ = _froude(family)
    for excess in (0.0, -0.05):
        theta = theta_at(family, excess)
        args = _froude_args(family, 5.0, theta)
        g = jax_grad(f, args)
        step = 1e-7
        fd = [(float(f(*[a + step * (j == i) for j, a in enumerate(args)]))
               - float(f(*[a - step * (j == i) for j, a in enumerate(args)]))) / (2 * step)
              for i in range(len(args))]
        np.testing.assert_array_equal(g, 0.0)
        np.testing.assert_array_equal(fd, 0.0)
        # velocity with xi = h_stop(theta) = inf, and h_stop itself
        vel = jax.grad(lambda th, h: inc.velocity(
            0.5 * h, h=h, theta=th, xi=inc.h_stop(th, family=family, **p)), argnums=(0, 1))
        np.testing.assert_array_equal(np.array(vel(theta, 5.0)), 0.0)
        np.testing.assert_array_equal(
            float(jax.grad(lambda th: inc.h_stop(th, family=family, **p))(theta)), 0.0)
    # theta_stop at h <= 0 is constant
    gt = jax.grad(lambda h: inc.theta_stop(h, family=family, **p))
    np.testing.assert_array_equal([float(gt(0.0)), float(gt(-1.0))], 0.0)


def _velocity_args(z):
    return (z, PROFILE["h"], PROFILE["theta"], PROFILE["xi"], PROFILE["amplitude"], PROFILE["g"])


def _velocity(z, h, theta, xi, amplitude, g):
    return inc.velocity(z, h=h, theta=theta, xi=xi, amplitude=amplitude, g=g)


def test_grad_at_free_surface():
    args = _velocity_args(PROFILE["h"])
    g = jax_grad(_velocity, args)
    assert_all_finite(g)
    # z = h is inside the layer: d/dz from below (z < h), d/dh from above (h > z), rest central
    ref = mp_grad(mp_velocity, args, directions=(-1, +1, 0, 0, 0, 0))
    np.testing.assert_allclose(g, ref, rtol=1e-12, atol=1e-12)
    assert g[0] == 0.0  # 1.5 sqrt(h - z) / ... vanishes at the surface


def test_grad_profile_interior_and_above_surface():
    args = _velocity_args(0.7)
    np.testing.assert_allclose(jax_grad(_velocity, args), mp_grad(mp_velocity, args),
                               rtol=1e-12)
    np.testing.assert_array_equal(jax_grad(_velocity, _velocity_args(2.5)), 0.0)


def test_grad_mean_velocity():
    def mean(h, theta, xi, amplitude, g):
        return inc.mean_velocity(h=h, theta=theta, xi=xi, amplitude=amplitude, g=g)

    args = _velocity_args(0.0)[1:]
    ref = mp_grad(lambda h, *rest: 0.6 * mp_velocity(h, h, *rest), args)
    np.testing.assert_allclose(jax_grad(mean, args), ref, rtol=1e-12)


def test_grad_theta_stop():
    for family in FAMILIES:
        p = PARAMS[family]
        names = tuple(p)
        args = (0.7, *p.values())

        def mp_theta_stop(h, *q):  # invert the closed form h_stop numerically (bracketed)
            q = dict(zip(names, q))
            lo = mp.atan(q[THRESHOLD[family]] + mp.mpf(10) ** -30)
            hi = mp.atan(q["mu_2"]) if "mu_2" in q else mp.mpf(1.5)
            return mp.findroot(lambda th: mp_h_stop(family, th, q) - h, (lo, hi),
                               solver="anderson")

        g = jax_grad(lambda h, *q: inc.theta_stop(h, family=family, **dict(zip(names, q))), args)
        np.testing.assert_allclose(g, mp_grad(mp_theta_stop, args), rtol=1e-10)


def test_grad_collapse_residuals():
    theta, h, u = math.radians(28.0), 3.0, 150.0
    values = {"beta": 0.14, **RATIONAL_FP}
    jac = jax.grad(lambda v: inc.collapse_residuals(v, theta, h, u, 5.0, family="rational",
                                                     g=9810.0, convention="gh_cos"))(values)

    def mp_res(beta, mu_1, mu_2, ell):
        fr = u / mp.sqrt(9810 * h * mp.cos(theta))
        sig = 5 / mp.sqrt(9810 * h * mp.cos(theta))
        hs = mp_h_stop("rational", theta, dict(mu_1=mu_1, mu_2=mu_2, L=ell))
        return (fr - beta * h / hs) / sig

    ref = mp_grad(mp_res, tuple(values.values()))
    np.testing.assert_allclose([jac[k] for k in values], ref, rtol=1e-10)
    below = jax.grad(lambda v: inc.collapse_residuals(v, 0.2, h, u, 5.0, family="rational",
                                                       g=9810.0, convention="gh"))(values)
    assert_all_finite(below)


# ------------------------------------------------------------------------------------------
# jit and vmap
# ------------------------------------------------------------------------------------------


def test_jit_matches_eager():
    theta = np.radians(np.array([19.0, 25.0, 29.0, 31.0, 35.0]))
    h = np.array([1.0, 2.0, 3.0, 0.2, 1.0])
    for family in FAMILIES:
        p = PARAMS[family]
        for fn in (inc.h_stop, inc.h_start):
            got = jax.jit(fn, static_argnames="family")(theta, family=family, **p)
            eager = fn(theta, family=family, **p)
            np.testing.assert_array_equal(np.asarray(got), np.asarray(eager))
        jt = jax.jit(inc.theta_stop, static_argnames="family")(h, family=family, **p)
        eager = inc.theta_stop(h, family=family, **p)
        np.testing.assert_array_equal(np.asarray(jt), np.asarray(eager))
        jf = jax.jit(inc.froude, static_argnames="family")(h, theta, beta=0.1, family=family, **p)
        np.testing.assert_array_equal(np.asarray(jf), np.asarray(
            inc.froude(h, theta, beta=0.1, family=family, **p)))
    jv = jax.jit(inc.velocity, static_argnames="angle_factor")
    z = np.linspace(-0.5, 2.5, 13)
    np.testing.assert_allclose(np.asarray(jv(z, angle_factor="sin", **PROFILE)),
                               [float(mp_velocity(zi, 2.0, 0.5, 0.4, 1.3, 9.81, "sin"))
                                if 0 <= zi <= 2 else 0.0 for zi in z], rtol=1e-14)
    jm = jax.jit(inc.mean_velocity, static_argnames="angle_factor")(**PROFILE)
    assert float(jm) == pytest.approx(0.6 * float(mp_velocity(2.0, 2.0, 0.5, 0.4, 1.3, g=9.81)),
                                      rel=1e-14)
    jr = jax.jit(inc.collapse_residuals, static_argnames=("family", "convention"))
    vals = {"beta": BETA_FP, **RATIONAL_FP}
    args = (vals, theta, h, np.ones(5), np.full(5, 0.1))
    np.testing.assert_allclose(
        np.asarray(jr(*args, family="rational", g=9.81, convention="gh")),
        np.asarray(inc.collapse_residuals(*args, family="rational", g=9.81, convention="gh")),
        rtol=1e-15)


def test_flows_under_jit_and_vmap():
    stop = {"family": "rational", **RATIONAL_FP}
    start = {"family": "rational", **RATIONAL_FP, "mu_1": math.tan(math.radians(22.0))}
    fl = jax.jit(lambda th, h, w: inc.flows(th, h, was_flowing=w, stop=stop, start=start))
    theta = np.radians(np.array([25.0, 25.0, 20.0]))
    hs = float(mp_h_stop("rational", theta[0], RATIONAL_FP))
    hst = float(mp_h_stop("rational", theta[0], {**RATIONAL_FP, "mu_1": start["mu_1"]}))
    h = np.array([0.5 * (hs + hst), 0.5 * (hs + hst), 100.0])  # between the two branches
    was = np.array([True, False, True])
    np.testing.assert_array_equal(np.asarray(fl(theta, h, was)), [True, False, False])
    np.testing.assert_array_equal(np.asarray(jax.vmap(fl)(theta, h, was)), [True, False, False])


def test_vmap_over_angles_and_parameters():
    for family in FAMILIES:
        p = PARAMS[family]
        theta = np.array([theta_at(family, e) for e in (1e-6, 0.01, 0.1, 0.2)])
        got = jax.vmap(lambda th: inc.h_stop(th, family=family, **p))(theta)
        ref = [float(mp_h_stop(family, t, p)) for t in theta]
        np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-9)
    # a batch of rational parameter sets, and of profiles
    lengths = np.array([0.5, 0.825, 1.2])
    theta = math.radians(28.0)
    got = jax.vmap(lambda ell: inc.h_stop(theta, family="rational", **{**RATIONAL_FP, "L": ell}))(
        lengths)
    ref = [float(mp_h_stop("rational", theta, {**RATIONAL_FP, "L": ell})) for ell in lengths]
    np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-13)
    xis = np.array([0.3, 0.4, 5.0])
    v = jax.vmap(lambda xi: inc.velocity(1.0, **{**PROFILE, "xi": xi}))(xis)
    ref = [float(mp_velocity(1.0, 2.0, 0.5, xi, 1.3, g=9.81)) if xi < 2 else 0.0 for xi in xis]
    np.testing.assert_allclose(np.asarray(v), ref, rtol=1e-14)


# ------------------------------------------------------------------------------------------
# float32
# ------------------------------------------------------------------------------------------


def f32(x):
    return jnp.asarray(x, dtype=jnp.float32)


def test_float32_follows_inputs():
    z = f32(np.linspace(0.0, 2.0, 5))
    v = inc.velocity(z, h=f32(2.0), theta=f32(0.5), xi=f32(0.4), amplitude=1.3, g=9.81)
    assert v.dtype == jnp.float32
    ref = [float(mp_velocity(zi, 2.0, 0.5, 0.4, 1.3, g=9.81)) for zi in np.asarray(z)]
    np.testing.assert_allclose(np.asarray(v), ref, rtol=2e-6)
    m = inc.mean_velocity(h=f32(2.0), theta=f32(0.5), xi=f32(0.4))
    assert m.dtype == jnp.float32
    for family in FAMILIES:
        p = PARAMS[family]
        theta = f32(np.array([theta_at(family, e) for e in (-0.1, 0.05, 0.2)]))
        hs = inc.h_stop(theta, family=family, **p)
        assert hs.dtype == jnp.float32
        ref = [math.inf] + [float(mp_h_stop(family, t, p)) for t in np.asarray(theta)[1:]]
        np.testing.assert_allclose(np.asarray(hs), ref, rtol=2e-5)
        assert inc.theta_stop(f32(0.7), family=family, **p).dtype == jnp.float32
        fr = inc.froude(f32(3.0), theta, beta=0.1, family=family, **p)
        assert fr.dtype == jnp.float32
    fn = inc.froude_number(f32(0.16899), f32(3.19914e-3), f32(math.radians(29.0)), 9.81, "gh_cos")
    assert fn.dtype == jnp.float32 and float(fn) == pytest.approx(1.020, abs=1e-5)
    res = inc.collapse_residuals({"beta": 0.136, **RATIONAL_FP}, f32(0.5), f32(3.0), f32(160.0),
                                 f32(5.0), family="rational", g=9810.0, convention="gh_cos")
    assert res.dtype == jnp.float32


def test_float32_gradients_finite_at_singular_points():
    gz = jax.grad(lambda z, h: inc.velocity(z, h=h, theta=f32(0.5), xi=f32(0.4)),
                  argnums=(0, 1))(f32(2.0), f32(2.0))
    assert all(g.dtype == jnp.float32 for g in gz)
    assert_all_finite(gz)
    for family in FAMILIES:
        p = PARAMS[family]
        for excess in (-0.1, 0.0, 1e-6):
            g = jax.grad(lambda th: inc.froude(f32(3.0), th, beta=0.1, family=family, **p))(
                f32(theta_at(family, excess)))
            assert g.dtype == jnp.float32
            assert_all_finite(g)
