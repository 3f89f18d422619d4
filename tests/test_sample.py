"""``granjax.fit.sample``: NUTS posterior draws against closed forms, the least-squares error bars
and ArviZ.

Monte-Carlo checks use 3 standard errors from the bulk ESS (se of a mean sd / sqrt(ESS), of a
variance var * sqrt(2 / ESS)); the keys are fixed, so each check passes or fails the same way on
every run.
"""

import dataclasses
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import granjax  # noqa: F401  (x64)
from benchmarks import _fit_problems as P
from granjax import FitError, ParameterError
from granjax.fit import Param, sample
from granjax.fit._sample import prefetch

T = np.linspace(0.0, 1.0, 20)
SIGMA = 0.1 + 0.05 * T
DESIGN = np.stack([np.ones_like(T), T, T**2], axis=1)
Y = DESIGN @ np.array([1.0, -2.0, 0.5]) + SIGMA * np.random.default_rng(0).normal(size=T.size)
ARGS = tuple(jnp.asarray(a) for a in (T, Y, SIGMA))


def _poly(values, t, y, sigma):
    return (values["a"] + values["b"] * t + values["c"] * t**2 - y) / sigma


def _mc_se(post, name):
    """Monte-Carlo standard errors of the mean and of the variance of ``name``."""
    row = post.summary(diagnostics="granjax").loc[name]
    return row["sd"] / np.sqrt(row["ess_bulk"]), row["sd"] ** 2 * np.sqrt(2 / row["ess_bulk"])


@pytest.fixture(scope="module")
def linear():
    return sample(_poly, {"a": 0.0, "b": 0.0, "c": 0.0}, args=ARGS, num_warmup=300,
                  num_samples=500, key=1)


@pytest.mark.slow
def test_linear_gaussian_matches_the_analytic_posterior(linear):
    """Flat prior, linear model: the posterior is N((A^T W A)^-1 A^T W y, (A^T W A)^-1)."""
    w = 1 / SIGMA**2
    cov = np.linalg.inv(DESIGN.T @ (w[:, None] * DESIGN))
    mean = cov @ DESIGN.T @ (w * Y)
    draws = np.stack([linear.draws[n].ravel() for n in "abc"])
    sample_cov = np.cov(draws)
    for k, name in enumerate("abc"):
        se_mean, se_var = _mc_se(linear, name)
        assert abs(draws[k].mean() - mean[k]) < 3 * se_mean, name
        assert abs(sample_cov[k, k] - cov[k, k]) < 3 * se_var, name
    corr = sample_cov / np.sqrt(np.outer(np.diag(sample_cov), np.diag(sample_cov)))
    ref = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    # a correlation's se is (1 - rho^2) / sqrt(ESS), with the ESS of the products of the centred
    # draws (the chains of x_i x_j): NUTS draws can be anticorrelated in each marginal (bulk ESS
    # above the number of draws) while their products are not, so a marginal ESS would overstate it
    from granjax.fit._diagnostics import ess_bulk

    centred = {n: linear.draws[n] - linear.draws[n].mean() for n in "abc"}
    for i, j in ((0, 1), (0, 2), (1, 2)):
        ess = ess_bulk(centred["abc"[i]] * centred["abc"[j]])
        assert abs(corr[i, j] - ref[i, j]) <= 3 * (1 - ref[i, j] ** 2) / np.sqrt(ess), ("abc"[i], "abc"[j], ess)
    summary = linear.summary()
    assert (summary["r_hat"] < 1.01).all() and linear.divergences.sum() == 0
    assert linear.draws["a"].shape == (4, 500) and linear.divergences.shape == (4,)


@pytest.mark.slow
def test_same_key_same_draws_other_key_other_draws(linear):
    again = sample(_poly, {"a": 0.0, "b": 0.0, "c": 0.0}, args=ARGS, num_warmup=300,
                   num_samples=500, key=1)
    for name in "abc":
        np.testing.assert_array_equal(again.draws[name], linear.draws[name])
    other = sample(_poly, {"a": 0.0, "b": 0.0, "c": 0.0}, args=ARGS, num_warmup=300,
                   num_samples=500, key=2)
    assert not np.array_equal(other.draws["a"], linear.draws["a"])


def test_summary_matches_arviz(linear):
    import arviz as az  # a test dependency (pyproject's test extra)

    ours = linear.summary(diagnostics="granjax")
    theirs = linear.summary(diagnostics="arviz")
    for column in ("r_hat", "ess_bulk", "ess_tail"):
        np.testing.assert_allclose(ours[column], theirs[column], rtol=1e-10)
    for name in "abc":
        d = linear.draws[name]
        row = ours.loc[name]
        assert row["mean"] == pytest.approx(d.mean(), rel=1e-12)
        assert row["sd"] == pytest.approx(d.std(ddof=1), rel=1e-12)
        assert (row["q3%"], row["q97%"]) == pytest.approx(tuple(np.quantile(d, [0.03, 0.97])))
    ref = az.summary(linear.to_arviz(), kind="diagnostics")
    np.testing.assert_allclose(ours["ess_bulk"], ref.loc[list("abc"), "ess_bulk"], rtol=1e-3)
    assert list(ours.columns) == ["mean", "sd", "q3%", "q97%", "r_hat", "ess_bulk", "ess_tail"]


@pytest.mark.slow
def test_couette_posterior_sd_matches_the_covariance_error_bars():
    """A well-determined Couette fit (40 layers, 3 % errors): the posterior is close to the
    Gaussian of the least-squares covariance, so the sds agree within 5 %."""
    prob = P.couette3()
    post = sample(prob.gj_residuals, prob.params, args=prob.gj_args, num_warmup=300,
                  num_samples=600, key=3)
    summary = post.summary()
    for name in prob.names:
        assert summary.loc[name, "sd"] == pytest.approx(float(post.fit.stderr[name]), rel=0.05)
    assert (summary["r_hat"] < 1.01).all() and post.divergences.sum() == 0
    assert bool(post.fit.converged)


@pytest.mark.slow
def test_bounds_priors_and_fixed_parameters_give_truncated_gaussians():
    """A line with orthogonal columns (sum t = 0, equal errors), so the flat-prior posterior is
    a product of Gaussians: ``a`` bounded on both sides, ``b`` >= 0 where the data fall (the
    least-squares fit holds it at the bound) with a Gaussian prior, and a fixed offset ``c``.
    Each marginal is then a truncated normal (the prior's precision added to b's)."""
    t = np.linspace(-1.0, 1.0, 20)
    sigma = 0.1
    y = 1.0 - 0.2 * t + sigma * np.random.default_rng(9).normal(size=t.size) + 0.25
    mu_a, sd_a = np.mean(y) - 0.25, sigma / np.sqrt(t.size)
    mu_b, sd_b = np.sum(t * y) / np.sum(t * t), sigma / np.sqrt(np.sum(t * t))
    prior_sd = 0.05
    prec = 1 / sd_b**2 + 1 / prior_sd**2
    mu_b_post, sd_b_post = mu_b / sd_b**2 / prec, 1 / np.sqrt(prec)
    lo, hi = float(mu_a - 0.5 * sd_a), float(mu_a + sd_a)

    def line(values, t, y):
        return (values["a"] + values["b"] * t + values["c"] - y) / sigma

    params = {"a": Param(float(mu_a), min=lo, max=hi), "b": Param(0.1, min=0.0),
              "c": Param(0.25, vary=False)}
    post = sample(line, params, args=(jnp.asarray(t), jnp.asarray(y)), num_warmup=300,
                  num_samples=500, key=4, priors={"b": lambda b: -0.5 * (b / prior_sd) ** 2})
    assert post.fit.stderr_reason["b"] == "at bound"
    assert set(post.draws) == {"a", "b"} and float(post.fixed["c"]) == 0.25
    assert np.all(post.draws["b"] > 0)
    assert np.all((post.draws["a"] > lo) & (post.draws["a"] < hi))
    summary = post.summary()
    assert np.all(np.isfinite(summary.to_numpy()))
    assert 0 < summary.loc["b", "q3%"] < summary.loc["b", "mean"] < summary.loc["b", "q97%"]
    for name, (mu, sd, a, b) in {"a": (mu_a, sd_a, lo, hi),
                                 "b": (mu_b_post, sd_b_post, 0.0, np.inf)}.items():
        ref = stats.truncnorm((a - mu) / sd, (b - mu) / sd, loc=mu, scale=sd)
        se_mean, se_var = _mc_se(post, name)
        draws = post.draws[name]
        assert abs(draws.mean() - ref.mean()) < 3 * se_mean, name
        assert abs(draws.var(ddof=1) - ref.var()) < 3 * se_var, name
    assert (summary["r_hat"] < 1.01).all() and post.divergences.sum() == 0


def test_typed_errors():
    params = {"a": 0.0, "b": 0.0, "c": Param(0.0, vary=False)}
    with pytest.raises(ParameterError, match="unknown parameter 'z'"):
        sample(_poly, params, args=ARGS, priors={"z": lambda x: 0.0})
    with pytest.raises(ParameterError, match="does not vary"):
        sample(_poly, params, args=ARGS, priors={"c": lambda x: 0.0})
    with pytest.raises(ParameterError, match="callable"):
        sample(_poly, params, args=ARGS, priors={"a": 3.0})
    with pytest.raises(ParameterError, match="num_samples"):
        sample(_poly, params, args=ARGS, num_samples=0)
    with pytest.raises(ParameterError, match="key"):
        sample(_poly, params, args=ARGS, key="seed")


@pytest.mark.slow
def test_without_arviz(linear, monkeypatch):
    """No ArviZ: summary() falls back to granjax's estimators, to_arviz() names what is
    missing."""
    expected = linear.summary(diagnostics="granjax")
    monkeypatch.setitem(sys.modules, "arviz", None)
    np.testing.assert_array_equal(linear.summary().to_numpy(), expected.to_numpy())
    with pytest.raises(FitError, match="needs arviz"):
        linear.to_arviz()


def test_average_ranks_are_scipy_s_with_ties():
    """The rank normalisation's own ranks (granjax.fit._diagnostics, no scipy.stats) against
    scipy.stats.rankdata(method="average"), on draws with many ties and on distinct ones."""
    from granjax.fit._diagnostics import _average_ranks

    rng = np.random.default_rng(3)
    for x in (rng.integers(0, 7, size=(4, 251)).astype(float), rng.normal(size=(2, 100)),
              np.array([[2.0, 2.0, 2.0], [2.0, 1.0, 3.0]])):
        np.testing.assert_array_equal(_average_ranks(x), stats.rankdata(x, method="average").reshape(x.shape))


@pytest.mark.slow
def test_a_scene_posterior_imports_neither_arviz_nor_scipy_stats():
    """The scene layer's posterior summary uses granjax's estimators (the same numbers as
    ArviZ's, above): its result does not depend on whether arviz is installed, and the process
    does not pay for importing it."""
    code = ("import sys, granjax\n"
            "from granjax.fit import sample\n"
            "import jax.numpy as jnp\n"
            "p = sample(lambda v, y: (v['a'] - y) / 0.1, {'a': 0.0}, args=(jnp.zeros(3),), num_warmup=50,\n"
            "           num_samples=50, key=0)\n"
            "p.summary(diagnostics='granjax')\n"
            "print(sorted(m for m in ('arviz', 'scipy.stats') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]"
    import inspect

    from granjax.scene import _posterior

    assert 'summary(diagnostics="granjax")' in inspect.getsource(_posterior)


@dataclasses.dataclass(frozen=True)
class _NamedPoly:
    """The quadratic's residuals as an object whose repr names them (as the scene layer's)."""

    def __call__(self, values, t, y, sigma):
        return _poly(values, t, y, sigma)


@pytest.mark.slow
def test_the_cached_sampler_is_a_program_a_later_process_loads(tmp_path, monkeypatch):
    """``sample(..., _cached=True)`` (the scene layer's posteriors) runs the sampler as a
    ``granjax._cache.Program``: its executable is written to the cache, a later process loads
    it instead of tracing and compiling, and the draws are bit for bit those of the plain jit."""
    from granjax import _cache

    monkeypatch.setenv("GRANJAX_CACHE_DIR", str(tmp_path))
    kw = dict(args=ARGS, num_warmup=100, num_samples=100, num_chains=2, key=4)
    plain = sample(_NamedPoly(), {"a": 0.0, "b": 0.0, "c": 0.0}, **kw)
    cached = sample(_NamedPoly(), {"a": 0.0, "b": 0.0, "c": 0.0}, _cached=True, **kw)
    assert len(list((tmp_path / "programs").glob("sample-*.bin"))) == 1
    monkeypatch.setattr(_cache, "_memory", {})  # as in a new process: only the file is left
    loaded, compiled = _cache.compile_stats["loaded"], _cache.compile_stats["compiled"]
    # the scene layer starts the load in the background before the refit that starts the chains
    prefetch(_NamedPoly(), {"a": 0.0, "b": 0.0, "c": 0.0}, args=ARGS, num_warmup=100,
             num_samples=100)
    assert len(_cache._pending) == 1
    again = sample(_NamedPoly(), {"a": 0.0, "b": 0.0, "c": 0.0}, _cached=True, **kw)
    assert _cache.compile_stats["loaded"] == loaded + 1 and _cache.compile_stats["compiled"] == compiled
    assert not _cache._pending
    for name in "abc":
        np.testing.assert_array_equal(cached.draws[name], plain.draws[name])
        np.testing.assert_array_equal(again.draws[name], plain.draws[name])
    np.testing.assert_array_equal(again.divergent, plain.divergent)


#: the two wells' parameter (benchmarks._fit_problems.two_wells) and an explicit ladder of three
#: inverse temperatures, shared by the tests below so that each sampler is compiled once
WELL_PARAMS = {"x": Param(0.9, min=-3, max=3)}
LADDER = (1.0, 0.3, 0.05)


@pytest.mark.slow
def test_chains_in_threads_are_the_chains_one_at_a_time(monkeypatch):
    """Each chain is one call of the compiled sampler, the calls in threads (one per core):
    the draws (and the tuned step sizes, the swap rates) are bit for bit those of the calls
    one after another. Three chains of replica exchange on the two wells, the sampler's static
    configuration that of test_replica_exchange_ladders_and_proper_priors (the number of chains
    is not part of it), so the file compiles that sampler once."""
    from granjax.fit import _sample

    kw = dict(num_warmup=40, num_samples=20, num_chains=3, key=6, temperatures=LADDER)
    monkeypatch.setattr(_sample, "workers", lambda n: min(n, 3))
    threaded = sample(P.two_wells, WELL_PARAMS, **kw)
    monkeypatch.setattr(_sample, "workers", lambda n: 1)
    serial = sample(P.two_wells, WELL_PARAMS, **kw)
    assert threaded.draws["x"].shape == (3, 20)
    np.testing.assert_array_equal(threaded.draws["x"], serial.draws["x"])
    np.testing.assert_array_equal(threaded.swap_acceptance, serial.swap_acceptance)
    np.testing.assert_array_equal(threaded.step_size, serial.step_size)


def test_import_loads_no_sampler():
    code = ("import sys, granjax, granjax.fit; "
            "print(sorted(m for m in ('blackjax', 'arviz', 'numpyro') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# --------------------------------------------------------------------------------------------
# Replica exchange: two separated modes of unequal weight (benchmarks._fit_problems.two_wells),
# against quadrature.

@pytest.mark.slow
def test_replica_exchange_weighs_two_modes_where_nuts_sees_one():
    right, mean = P.two_wells_exact()  # 0.727, 0.451
    params = WELL_PARAMS
    nuts = sample(P.two_wells, params, key=1)
    # the NUTS chains, all started in the right well, never leave it, and R-hat cannot tell
    assert (nuts.draws["x"] > 0).mean() > 0.99
    post = sample(P.two_wells, params, key=1, temperatures=6)
    assert post.betas == pytest.approx([0.01 ** (k / 5) for k in range(6)])
    assert post.swap_acceptance.shape == (4, 5) and (post.swap_acceptance > 0.3).all()
    assert post.draws["x"].shape == (4, 1000)
    d = post.draws["x"]
    # the weight of the right well: the indicator's own ESS gives its Monte-Carlo error
    from granjax.fit._diagnostics import ess_bulk
    ind = (d > 0).astype(float)
    p = ind.mean()
    assert abs(p - right) < 3 * np.sqrt(p * (1 - p) / ess_bulk(ind))
    se_mean, _ = _mc_se(post, "x")
    assert abs(d.mean() - mean) < 3 * se_mean
    # every chain visits both wells, in the right proportion within 4 of its own Monte-Carlo
    # errors (the chain's ESS of the indicator: 56-240 of its 1,000 draws, so 0.03-0.06). Not a
    # fixed 0.1: measured with keys 1-5, the 20 chains' deviations in those errors lie within
    # -3.02 and +2.32 (key 1's first chain: 0.624 against 0.727 on an AMD EPYC)
    for c in range(ind.shape[0]):
        err = np.sqrt(right * (1 - right) / ess_bulk(ind[c:c + 1]))
        assert abs(ind[c].mean() - right) < 4 * err, (c, ind[c].mean(), right, err)
    summary = post.summary(diagnostics="granjax")
    assert summary.loc["x", "r_hat"] < 1.01 and post.divergences.sum() == 0
    again = sample(P.two_wells, params, key=1, temperatures=6)
    np.testing.assert_array_equal(again.draws["x"], d)


@pytest.mark.slow
def test_replica_exchange_ladders_and_proper_priors():
    params = WELL_PARAMS
    post = sample(P.two_wells, params, key=0, temperatures=LADDER, num_warmup=40,
                  num_samples=20)
    assert post.betas == (1.0, 0.3, 0.05) and post.swap_acceptance.shape == (4, 2)
    # the default numbers of steps: the NUTS sampler test_replica_exchange_weighs_two_modes_...
    # compiled (num_warmup and num_samples are static), not one more program
    plain = sample(P.two_wells, params, key=0)
    assert plain.betas == (1.0,) and plain.swap_acceptance.shape == (4, 0)
    for bad in ((0.5, 0.1), (1.0, 0.2, 0.4), (1.0, 0.0), (1.0, 1.0), (), 0, "hot", True):
        with pytest.raises(ParameterError, match="temperatures|inverse temperatures"):
            sample(P.two_wells, params, temperatures=bad, num_warmup=2, num_samples=2)
    # open ranges under flat priors: the hot replicas are kept by the reference Gaussian, and the
    # draws at beta = 1 are the posterior's: N(1, 0.5^2) for x, and y - 1 ~ Exp(1) for y >= 1
    def gauss(v):
        return jnp.stack([(v["x"] - 1.0) / 0.5, jnp.sqrt(2.0 * (v["y"] - 1.0))])
    post = sample(gauss, {"x": Param(0.0), "y": Param(2.0, min=1.0)}, temperatures=4, key=2)
    x, y = post.draws["x"], post.draws["y"] - 1.0
    se_x, se_var = _mc_se(post, "x")
    assert abs(x.mean() - 1.0) < 3 * se_x and abs(x.var() - 0.25) < 3 * se_var
    se_y, _ = _mc_se(post, "y")
    assert abs(y.mean() - 1.0) < 3 * se_y
    assert post.divergences.sum() == 0 and (post.swap_acceptance > 0.2).all()
