"""granjax.fit on small problems: scipy agreement, bounds, transformations, results, options."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import scipy.stats
import pytest
from scipy import optimize

import granjax  # noqa: F401  (x64)
from granjax import FitError, ParameterError
from granjax.fit import (
    FitResult, Param, fit_batch, fit_ragged, least_squares, multistart, profile_ci,
)

SIGMA = 0.02
X = np.linspace(0.0, 3.0, 25)
Y = 2.0 * np.exp(-1.3 * X) + SIGMA * np.random.default_rng(1).normal(size=X.size)


def model(x, a, k):
    return a * np.exp(-k * x)


def residuals(v, x, y):
    return (y - v["a"] * jnp.exp(-v["k"] * x)) / SIGMA


PARAMS = {"a": Param(1.0), "k": Param(1.0, min=0.0)}


@pytest.fixture(scope="module")
def fit():
    return least_squares(residuals, PARAMS, args=(X, Y))


@pytest.mark.parametrize("absolute_sigma", [True, False])
def test_matches_curve_fit(absolute_sigma):
    result = least_squares(residuals, PARAMS, args=(X, Y), absolute_sigma=absolute_sigma)
    popt, pcov = optimize.curve_fit(model, X, Y, p0=(1.0, 1.0), sigma=np.full(X.size, SIGMA),
                                    absolute_sigma=absolute_sigma, xtol=1e-14, ftol=1e-14)
    assert result.converged
    np.testing.assert_allclose([result.values["a"], result.values["k"]], popt, rtol=1e-6)
    np.testing.assert_allclose([result.stderr["a"], result.stderr["k"]], np.sqrt(np.diag(pcov)),
                               rtol=1e-6)
    np.testing.assert_allclose(result.covariance, pcov, rtol=1e-6)


@pytest.mark.parametrize("loss", ["soft_l1", "huber", "cauchy"])
def test_robust_losses_match_scipy(loss):
    y = Y.copy()
    y[5] += 0.5  # an outlier
    result = least_squares(residuals, PARAMS, args=(X, y), loss=loss, f_scale=2.0)
    ref = optimize.least_squares(lambda p: (y - model(X, *p)) / SIGMA, (1.0, 1.0), loss=loss,
                                 f_scale=2.0, xtol=1e-14, ftol=1e-14, gtol=1e-14)
    np.testing.assert_allclose([result.values["a"], result.values["k"]], ref.x, rtol=1e-6)


@pytest.mark.slow
def test_parameter_at_bound_has_no_error_bar():
    params = {"a": Param(1.0, max=1.5), "k": Param(1.0, min=0.0)}
    result = least_squares(residuals, params, args=(X, Y))
    assert result.converged
    assert float(result.values["a"]) == pytest.approx(1.5, abs=1e-6)
    assert np.isnan(result.stderr["a"]) and result.stderr_reason["a"] == "at bound"
    assert np.isfinite(result.stderr["k"]) and result.stderr_reason["k"] == ""
    # the free parameter's error bar is conditional on the bound one
    ref = least_squares(residuals, {"a": Param(1.5, vary=False), "k": Param(1.0)}, args=(X, Y))
    np.testing.assert_allclose(result.stderr["k"], ref.stderr["k"], rtol=1e-4)
    assert result.to_dict()["stderr"]["a"] is None
    assert "at bound" in result.report()


def test_interior_bounds_do_not_change_the_fit(fit):
    boxed = least_squares(residuals, {"a": Param(1.0, min=0, max=10), "k": Param(1.0, min=0.5)},
                          args=(X, Y))
    for n in "ak":
        np.testing.assert_allclose(boxed.values[n], fit.values[n], rtol=1e-8)
        np.testing.assert_allclose(boxed.stderr[n], fit.stderr[n], rtol=1e-6)


def test_fixed_parameter_drops_out(fit):
    result = least_squares(residuals, {"a": Param(2.0, vary=False), "k": 1.0}, args=(X, Y))
    assert result.param_names == ("k",) and result.covariance.shape == (1, 1)
    assert float(result.values["a"]) == 2.0 and result.stderr_reason["a"] == "fixed"
    assert result.dof == X.size - 1


@pytest.mark.slow
def test_result_contents(fit):
    assert isinstance(fit, FitResult) and fit.converged and fit.message == "converged"
    chi2 = float(np.sum(np.asarray(fit.residual) ** 2))
    assert float(fit.chi2) == pytest.approx(chi2)
    assert fit.dof == X.size - 2 and float(fit.redchi) == pytest.approx(chi2 / (X.size - 2))
    n = X.size
    # one convention (granjax.fit._stats): -2 ln L without the normalisation constant, chi2
    # with known error bars (the default absolute_sigma), n ln(chi2/n) with an estimated scale
    assert fit.absolute_sigma
    assert float(fit.aic) == pytest.approx(chi2 + 4)
    assert float(fit.bic) == pytest.approx(chi2 + np.log(n) * 2)
    # PARAMS (k >= 0, inactive at the optimum): the program test_matches_curve_fit[False] compiled
    scaled = least_squares(residuals, PARAMS, args=(X, Y), absolute_sigma=False)
    assert float(scaled.aic) == pytest.approx(n * np.log(chi2 / n) + 4)
    assert float(scaled.bic) == pytest.approx(n * np.log(chi2 / n) + np.log(n) * 2)
    # goodness of fit against scipy's chi-square law; none where the scale is estimated
    assert float(fit.gof_p_value) == pytest.approx(scipy.stats.chi2.sf(chi2, n - 2), rel=1e-10)
    assert np.isnan(scaled.gof_p_value)
    # intervals: normal quantiles with known errors, Student-t with the fit's dof otherwise
    lo, hi = fit.interval(0.95)["a"]
    a, s = float(fit.values["a"]), float(fit.stderr["a"])
    assert (lo, hi) == pytest.approx((a - scipy.stats.norm.ppf(0.975) * s, a + scipy.stats.norm.ppf(0.975) * s))
    lo, hi = scaled.interval(0.95)["a"]
    a, s = float(scaled.values["a"]), float(scaled.stderr["a"])
    t = scipy.stats.t.ppf(0.975, n - 2)
    assert (lo, hi) == pytest.approx((a - t * s, a + t * s))
    np.testing.assert_allclose(np.diag(fit.correlation), 1.0)
    d = fit.to_dict()
    assert json.loads(json.dumps(d))["values"]["a"] == pytest.approx(float(fit.values["a"]))
    text = fit.report()
    assert "[[Variables]]" in text and "C(a, k)" in text and "<table>" in fit._repr_html_()
    value, err = fit.derive(lambda v: v["a"] * v["k"])
    g = np.array([fit.values["k"], fit.values["a"]])
    assert float(err) == pytest.approx(np.sqrt(g @ np.asarray(fit.covariance) @ g))
    assert len(jax.tree_util.tree_leaves(fit)) > 0  # a pytree


@pytest.mark.slow
def test_jit_vmap_float32(fit):
    jitted = jax.jit(lambda y: least_squares(residuals, PARAMS, args=(X, y)).values["k"])
    assert float(jitted(jnp.asarray(Y))) == pytest.approx(float(fit.values["k"]), rel=1e-10)
    ys = jnp.stack([jnp.asarray(Y), jnp.asarray(Y) * 1.1])
    batched = jax.vmap(lambda y: least_squares(residuals, PARAMS, args=(X, y)))(ys)
    assert batched.batch_shape == (2,)
    assert float(batched.values["k"][0]) == pytest.approx(float(fit.values["k"]), rel=1e-10)
    res32 = least_squares(residuals, PARAMS, args=(X.astype(np.float32), Y.astype(np.float32)))
    assert res32.values["k"].dtype == jnp.float32 and res32.converged
    np.testing.assert_allclose(res32.values["k"], fit.values["k"], rtol=1e-4)
    np.testing.assert_allclose(res32.stderr["k"], fit.stderr["k"], rtol=1e-3)


@pytest.mark.slow
def test_fit_batch_and_ragged(fit):
    ys = np.stack([Y, 1.05 * Y, 0.95 * Y])
    batch = fit_batch(residuals, PARAMS, (np.stack([X] * 3), ys))
    assert batch.batch_shape == (3,) and bool(np.all(batch.converged))
    np.testing.assert_allclose(batch.values["a"][1] / batch.values["a"][0], 1.05, rtol=1e-10)
    assert batch.message == ["converged"] * 3
    profiles = [(X[:n], Y[:n]) for n in (12, 20, 25)]
    ragged = fit_ragged(residuals, PARAMS, profiles)
    assert list(np.asarray(ragged.dof)) == [10, 18, 23]
    for i, (x, y) in enumerate(profiles):
        one = least_squares(residuals, PARAMS, args=(x, y))
        np.testing.assert_allclose(ragged.values["k"][i], one.values["k"], rtol=1e-9)
        np.testing.assert_allclose(ragged.stderr["k"][i], one.stderr["k"], rtol=1e-7)


@pytest.mark.slow
def test_fit_batch_in_chunks_matches_one_vmap():
    """Chunks of 2 over a batch of 5 (3 chunks, one padded member dropped again): every member
    has the same fit as in one vmap over all 5 and as a single fit, with a mask and an unbatched
    argument (in_axes None) too. Members never interact, so they agree to the solver's
    tolerance; bit equality is not expected, as XLA may order a member's sums differently for
    another batch shape."""
    scale = np.array([1.0, 1.05, 0.95, 1.1, 0.9])
    ys = Y[None, :] * scale[:, None]
    mask = np.ones(ys.shape, bool)
    mask[3, 20:] = False
    kw = dict(in_axes=(None, 0), mask=mask)
    whole = fit_batch(residuals, PARAMS, (X, ys), chunk_size=None, **kw)
    chunked = fit_batch(residuals, PARAMS, (X, ys), chunk_size=2, **kw)
    assert chunked.batch_shape == (5,) and bool(np.all(chunked.converged))
    assert list(np.asarray(chunked.dof)) == [23, 23, 23, 18, 23]
    for k in ("a", "k"):
        np.testing.assert_allclose(chunked.values[k], whole.values[k], rtol=1e-10)
        np.testing.assert_allclose(chunked.stderr[k], whole.stderr[k], rtol=1e-8)
    one = least_squares(residuals, PARAMS, args=(X[:20], ys[3, :20]))
    np.testing.assert_allclose(chunked.values["k"][3], one.values["k"], rtol=1e-9)
    np.testing.assert_allclose(chunked.values["a"][1] / chunked.values["a"][0], 1.05, rtol=1e-10)


def test_fit_batch_chunk_size_rules():
    from granjax.fit._batch import CPU_CHUNK, _chunk_size

    assert _chunk_size(None, 10_000) == 0
    assert _chunk_size(600, 500) == 0  # one chunk: a plain vmap
    assert _chunk_size(512, 10_000) == 500  # 20 equal chunks, not 19 of 512 and a remainder
    assert _chunk_size(3, 10) == 3  # 4 chunks of 3: two padded members
    assert _chunk_size("auto", 10 * CPU_CHUNK) == (CPU_CHUNK if jax.default_backend() == "cpu"
                                                   else 0)
    for bad in (0, -3, 2.5, True, "fast"):
        with pytest.raises(ParameterError, match="chunk_size"):
            fit_batch(residuals, PARAMS, (np.stack([X] * 2), np.stack([Y] * 2)), chunk_size=bad)
    with pytest.raises(granjax.DataError, match="batch size"):
        fit_batch(residuals, PARAMS, (np.stack([X] * 2), np.stack([Y] * 3)), chunk_size=1)
    with pytest.raises(granjax.DataError, match="argument 1 .* no batch axis"):
        fit_batch(residuals, PARAMS, (np.stack([X] * 2), 1.0))


@pytest.mark.slow
def test_gradient_methods_agree(fit):
    for method in ("lbfgs", "adam"):
        result = least_squares(residuals, PARAMS, args=(X, Y), method=method)
        assert result.converged, method
        np.testing.assert_allclose(result.values["k"], fit.values["k"], rtol=1e-5)


@pytest.mark.slow
def test_profile_ci_and_multistart(fit):
    ci = profile_ci(residuals, fit, ["k"], args=(X, Y))
    lo, hi = ci.intervals["k"][1]
    k, s = float(fit.values["k"]), float(fit.stderr["k"])
    assert lo < k < hi
    np.testing.assert_allclose([k - lo, hi - k], [s, s], rtol=0.05)  # nearly linear here
    lo2, hi2 = ci.intervals["k"][2]
    assert lo2 < lo and hi2 > hi
    ms = multistart(residuals, PARAMS, {"k": np.array([0.2, 1.0, 3.0, 8.0])}, args=(X, Y))
    assert ms.n_converged >= 3 and ms.n_at_best >= 3
    np.testing.assert_allclose(ms.best.values["k"], fit.values["k"], rtol=1e-8)


def test_errors_name_the_parameter():
    with pytest.raises(ParameterError, match="'k'"):
        least_squares(residuals, {"a": 1.0, "k": Param(-1.0, min=0.0)}, args=(X, Y))
    with pytest.raises(ParameterError, match="'a'"):
        least_squares(residuals, {"a": Param(1.0, min=2, max=1), "k": 1.0}, args=(X, Y))
    with pytest.raises(ParameterError, match="method"):
        least_squares(residuals, PARAMS, args=(X, Y), method="newton")
    with pytest.raises(ParameterError, match="loss"):
        least_squares(residuals, PARAMS, args=(X, Y), loss="l7")
    with pytest.raises(FitError, match="no varying"):
        least_squares(residuals, {"a": Param(1.0, vary=False)}, args=(X, Y))
    with pytest.raises(FitError, match="1-D"):
        least_squares(lambda v, x: jnp.outer(x, x) * v["a"], {"a": 1.0}, args=(X,))
    with pytest.raises(ParameterError, match="'k'"):
        multistart(residuals, PARAMS, {"k": np.array([1.0, -2.0])}, args=(X, Y))


def test_not_converged_is_reported():
    result = least_squares(residuals, PARAMS, args=(X, Y), max_steps=1)
    assert not result.converged and "maximum number of steps" in result.message
    assert "not converged" in result.stderr_reason["k"]


@pytest.mark.parametrize("bounded", [False, True])
@pytest.mark.slow
def test_the_two_halves_of_a_fit_are_the_fit_bit_for_bit_also_vmapped(bounded):
    """``finish_stage(solve_stage(...))`` (the two programs a scene's batch runs, see
    ``scene/_driver.py``) gives what ``least_squares`` gives, every output bit for bit, for one
    fit and for a vmapped batch of starts; ``solved_like`` has the solver's shapes and types (so
    the second program is found without running the first). Bounded: the paused first run and
    the snap onto a bound (``_lm``'s fallback)."""
    from granjax.fit._least_squares import finish_stage, solve_stage, solved_like

    x, y = X, Y
    lo = 0.0 if bounded else None

    def params(a0, k0):
        return {"a": Param(a0, min=lo, max=10.0 if bounded else None), "k": Param(k0, min=lo)}

    def whole(a0, k0):
        return least_squares(residuals, params(a0, k0), args=(x, y))

    def halves(a0, k0):
        solved = solve_stage(residuals, params(a0, k0), args=(x, y))
        return finish_stage(residuals, params(a0, k0), solved, args=(x, y))

    like = solved_like(2, jnp.float64)
    got = solve_stage(residuals, params(1.0, 1.0), args=(x, y))
    assert jax.tree.map(lambda a: (a.shape, a.dtype), got) == jax.tree.map(lambda a: (a.shape, a.dtype), like)
    starts = (jnp.array([1.0, 4.0, 0.5]), jnp.array([1.0, 0.2, 3.0]))
    for a, b in ((whole(1.0, 1.0), halves(1.0, 1.0)),
                 (jax.vmap(whole)(*starts), jax.vmap(halves)(*starts))):
        assert bool(np.all(np.asarray(a.converged)))
        for name, u, v in zip(("values", "stderr", "covariance", "chi2", "n_steps", "status", "reason_codes"),
                              (a.values, a.stderr, a.covariance, a.chi2, a.n_steps, a.status, a.reason_codes),
                              (b.values, b.stderr, b.covariance, b.chi2, b.n_steps, b.status, b.reason_codes)):
            for p, q in zip(jax.tree.leaves(u), jax.tree.leaves(v)):
                np.testing.assert_array_equal(np.asarray(p), np.asarray(q), err_msg=name)


@pytest.mark.slow
def test_profile_ci_uses_student_t_with_an_estimated_scale():
    """A straight line: its profile is exactly quadratic, so the profile interval is
    value +- q stderr with q the crossing level: sigma with known errors, Student's t quantile
    of sigma's coverage (68.27 %, 95.45 %) with the fit's dof where the scale is estimated."""
    x = np.linspace(0.0, 1.0, 8)
    y = 0.5 + 2.0 * x + 0.1 * np.random.default_rng(3).normal(size=x.size)

    def line(v, x, y):
        return y - v["a"] - v["b"] * x

    for absolute in (True, False):
        fit = least_squares(line, {"a": 0.0, "b": 1.0}, args=(x, y), absolute_sigma=absolute)
        ci = profile_ci(line, fit, ["b"], args=(x, y), sigmas=(1, 2), absolute_sigma=absolute)
        b, s = float(fit.values["b"]), float(fit.stderr["b"])
        for sigma in (1, 2):
            q = sigma if absolute else scipy.stats.t.ppf(0.5 + scipy.stats.norm.cdf(sigma) - 0.5, 6)
            np.testing.assert_allclose(ci.intervals["b"][sigma], (b - q * s, b + q * s), rtol=1e-6)
        assert ("F(1, 6)" in ci.rule) is (not absolute)


def test_one_rule_keeps_the_best_start():
    """granjax.fit.better_start is the rule of multistart and of the scene fits (their driver calls
    it): a finite chi2 only, converged before not converged, then a chi2 lower by more than 1e-12
    relative, so of two starts at one optimum the earlier is kept."""
    from granjax.fit import best_start, better_start
    from granjax.scene import _driver

    nan = float("nan")
    assert best_start([5.0, 3.0, 4.0], [True, False, True]) == 2  # converged first
    assert best_start([5.0, 3.0, 4.0], [False, False, False]) == 1  # then the lowest chi2
    assert best_start([2.0, 2.0 * (1 - 1e-13), 1.0], [True, True, False]) == 0  # a tie keeps the first
    assert best_start([2.0, 2.0 * (1 - 1e-11)], [True, True]) == 1
    assert best_start([nan, 7.0, float("inf")], [True, False, True]) == 1
    assert best_start([nan, nan], [True, True]) == 0
    assert not better_start(nan, True) and better_start(1.0, False)
    Start = _driver.Start
    a = Start(values={}, stderr={}, cov=None, chi2=1.0, converged=False, steps=0, codes={}, status=0, free=())
    b = Start(values={}, stderr={}, cov=None, chi2=9.0, converged=True, steps=0, codes={}, status=0, free=())
    assert _driver._better(b, a) and not _driver._better(a, b) and _driver._better(a, None)


@pytest.mark.parametrize("absolute_sigma, rule", [(True, "-2 ln L = chi2 (error bars given)"),
                                                  (False, "-2 ln L = n ln(chi2/n) with the raw chi2")])
def test_report_states_the_aic_convention_it_computes(absolute_sigma, rule):
    fit = least_squares(residuals, PARAMS, args=(X, Y), absolute_sigma=absolute_sigma)
    text = fit.report()
    assert "AIC/BIC convention:   AIC = -2 ln L + 2k, BIC = -2 ln L + k ln n, with " + rule in text
    chi2, n = float(fit.chi2), X.size
    m2ll = chi2 if absolute_sigma else n * np.log(chi2 / n)
    assert float(fit.aic) == pytest.approx(m2ll + 2 * 2) and f"{float(fit.aic):.8g}"[:6] in text
    assert "steps:                " + f"{int(fit.n_steps)} steps\n" in text


def test_report_steps_count_both_runs_at_max_steps():
    """Levenberg-Marquardt retries a first run that stopped at max_steps once from the start:
    n_steps counts both runs (max_steps = 2: 4), and the report says so (issue 40)."""
    fit = least_squares(residuals, PARAMS, args=(X, Y), max_steps=2)
    assert not bool(fit.converged) and int(fit.n_steps) == 4
    assert "steps:                4 steps over 2 runs: the first and a retry from the start" in fit.report()
