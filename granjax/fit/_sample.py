r"""``sample``: posterior draws of a least-squares model by NUTS, started at the fit.

The sampler is blackjax's NUTS with Stan's window adaptation (step size by dual averaging, a
diagonal mass matrix from the warmup draws). blackjax, not numpyro: both are maintained JAX
libraries with a NUTS of the same lineage (Hoffman & Gelman 2014 with Betancourt's multinomial
variant) and import in about the same time (~0.3 s after jax on the 2-core CPU of the
benchmarks), but blackjax is a library of pure ``init``/``step`` functions on a log-density,
which is all this module needs: the chains' warmup and draws are written as ``jax.vmap`` of a
``lax.scan`` inside the one ``jax.jit`` of :func:`_jitted_sampler`, with no model language,
distribution objects, global state or progress machinery (numpyro's ``MCMC`` drives its own
chains and jit), and it adds no package beyond what granjax already needs (jax, optax, numpy,
scipy, typing-extensions; numpyro adds multipledispatch).

blackjax, pandas and (optionally) ArviZ are imported inside the functions that use them:
``import granjax`` does not load them.
"""

from __future__ import annotations

import dataclasses
import functools
import numbers

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import FitError, ParameterError
from . import _diagnostics
from ._least_squares import fit_options, join_args, least_squares, prepare, split_args
from ._params import as_dict
from ._result import FitResult

__all__ = ["Posterior", "sample"]

#: Quantiles reported by :meth:`Posterior.summary` (equal-tailed, numpy's default interpolation).
QUANTILES = (0.03, 0.97)


@dataclasses.dataclass(frozen=True)
class Posterior:
    """Posterior draws of the varying parameters.

    - ``draws``: name -> array of shape ``(chains, draws)`` in user coordinates;
    - ``divergent``: whether each draw's transition diverged, shape ``(chains, draws)``, and
      ``divergences``: their count per chain (after warmup), shape ``(chains,)``;
    - ``step_size``: the adapted NUTS step size per chain (in the sampler's whitened
      coordinates); ``n_leapfrog``: leapfrog steps (gradient evaluations) of each draw, shape
      ``(chains, draws)``;
    - ``fit``: the least-squares :class:`FitResult` the chains started from;
    - ``fixed``: the values of the parameters with ``vary=False``.
    """

    draws: dict
    divergent: np.ndarray
    step_size: np.ndarray
    n_leapfrog: np.ndarray
    fit: FitResult
    fixed: dict

    @property
    def divergences(self) -> np.ndarray:
        return self.divergent.sum(axis=1)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.draws)

    @property
    def num_chains(self) -> int:
        return int(self.divergent.shape[0])

    @property
    def num_samples(self) -> int:
        return int(next(iter(self.draws.values())).shape[1])

    def summary(self, *, diagnostics: str = "auto"):
        """A pandas DataFrame, one row per varying parameter, with the columns ``mean``, ``sd``
        (``ddof=1`` over all draws), ``q3%`` and ``q97%`` (equal-tailed quantiles, numpy's
        linear interpolation; not ArviZ's HDI), ``r_hat`` (rank-normalised split-R-hat),
        ``ess_bulk`` and ``ess_tail`` (Vehtari et al. 2021).

        ``diagnostics``: who computes the last three: ``"arviz"`` (``arviz.rhat``/``arviz.ess``),
        ``"granjax"`` (:mod:`granjax.fit._diagnostics`, the same estimators in NumPy) or
        ``"auto"`` (ArviZ where it is installed, else granjax's).
        """
        import pandas as pd

        if diagnostics not in ("auto", "arviz", "granjax"):
            raise ParameterError(f"summary: diagnostics must be 'auto', 'arviz' or 'granjax', "
                                 f"got {diagnostics!r}")
        az = None
        if diagnostics != "granjax":
            try:
                import arviz as az
            except ImportError:
                if diagnostics == "arviz":
                    raise FitError("summary(diagnostics='arviz') needs arviz "
                                   "(pip install arviz)") from None
        if az is None:
            r_hat, bulk, tail = (_diagnostics.r_hat, _diagnostics.ess_bulk, _diagnostics.ess_tail)
        else:
            r_hat = functools.partial(az.rhat, method="rank")
            bulk = functools.partial(az.ess, method="bulk")
            tail = functools.partial(az.ess, method="tail")
        rows = {}
        for name, d in self.draws.items():
            d = np.asarray(d, float)
            lo, hi = np.quantile(d, QUANTILES)
            rows[name] = {"mean": d.mean(), "sd": d.std(ddof=1), "q3%": lo, "q97%": hi,
                          "r_hat": float(r_hat(d)), "ess_bulk": float(bulk(d)),
                          "ess_tail": float(tail(d))}
        return pd.DataFrame.from_dict(rows, orient="index")

    def to_arviz(self):
        """The draws as an ``arviz.InferenceData`` (posterior, and ``diverging`` in
        ``sample_stats``); needs arviz."""
        try:
            import arviz as az
        except ImportError:
            raise FitError("Posterior.to_arviz() needs arviz (pip install arviz)") from None
        return az.from_dict(posterior={n: np.asarray(d) for n, d in self.draws.items()},
                            sample_stats={"diverging": self.divergent,
                                          "n_steps": self.n_leapfrog})


# --------------------------------------------------------------------------------------------
# Bijections from R onto each parameter's range: x = T(z), with log|dT/dz|.


def _to_user(kind, lo, hi, z):
    if kind == "free":
        return z, jnp.zeros_like(z)
    if kind == "both":
        return lo + (hi - lo) * jax.nn.sigmoid(z), (
            jnp.log(hi - lo) + jax.nn.log_sigmoid(z) + jax.nn.log_sigmoid(-z))
    e = jnp.exp(z)
    return (lo + e if kind == "lower" else hi - e), z


def _to_unconstrained(kind, lo, hi, x):
    if kind == "free":
        return x
    if kind == "both":
        return jnp.log(x - lo) - jnp.log(hi - x)
    return jnp.log(x - lo if kind == "lower" else hi - x)


def _start(kind, lo, hi, x, sd):
    """A point strictly inside the range near ``x``: a parameter within half its (unconstrained
    Gaussian) error bar ``sd`` of a bound starts that far from it."""
    if kind == "free":
        return x
    if kind == "both":
        d = jnp.minimum(0.5 * sd, 0.25 * (hi - lo))
        return jnp.clip(x, lo + d, hi - d)
    return jnp.maximum(x, lo + 0.5 * sd) if kind == "lower" else jnp.minimum(x, hi - 0.5 * sd)


@functools.lru_cache(maxsize=64)
def _jitted_sampler(residuals, layout, treedef, static, priors, num_warmup, num_samples,
                    num_chains):
    """The jitted sampler for one set of static inputs (as ``_least_squares._jitted_core``):
    ``run(key, x_all, dynamic) -> (draws, divergent, step_size, n_leapfrog)``."""
    import blackjax
    from blackjax.adaptation.base import get_filter_adapt_info_fn

    free = np.asarray(layout.free)
    kinds, lower, upper = layout.kinds, layout.lower, layout.upper
    prior_fns = dict(priors)

    def run(key, x_all, dynamic):
        args = join_args(dynamic, treedef, static)
        dtype = x_all.dtype

        def resid(x_free):
            values = as_dict(layout.names, x_all.at[free].set(x_free))
            return jnp.asarray(residuals(values, *args)).astype(dtype)

        # the Gaussian approximation without bounds: covariance (J^T J)^+ at the optimum
        x_hat = x_all[free]
        jac = jax.jacfwd(resid)(x_hat)
        cov = jnp.linalg.pinv(jac.T @ jac)
        sd = jnp.sqrt(jnp.abs(jnp.diag(cov)))
        sd = jnp.where(jnp.isfinite(sd) & (sd > 0), sd, 0.1 * jnp.maximum(jnp.abs(x_hat), 1.0))
        parts = [(kinds[k], lower[k], upper[k]) for k in range(len(free))]
        x_start = jnp.stack([_start(*p, x_hat[k], sd[k]) for k, p in enumerate(parts)])
        centre = jnp.stack([_to_unconstrained(*p, x_start[k]) for k, p in enumerate(parts)])
        # ... carried into the unconstrained coordinates (dz/dx at the start) and factorised:
        # z = centre + L u with L L^T that covariance, so u is about standard normal
        dz = jnp.stack([1 / jnp.abs(jax.grad(lambda z, p=p: _to_user(*p, z)[0])(centre[k]))
                        for k, p in enumerate(parts)])
        cov_z = jnp.where(jnp.all(jnp.isfinite(cov)), cov, jnp.diag(sd**2)) * jnp.outer(dz, dz)
        w, v = jnp.linalg.eigh(cov_z)
        top = jnp.max(w)
        # unidentified directions (w ~ 0: flat) get the largest scale
        w = jnp.where(w > top * jnp.finfo(dtype).eps * len(free), w, top)
        whiten = v * jnp.sqrt(w)

        def user(u):
            """User values of the varying parameters and log|dx/du| at standardised ``u``."""
            z = centre + whiten @ u
            pairs = [_to_user(*p, z[k]) for k, p in enumerate(parts)]
            return jnp.stack([x for x, _ in pairs]), sum(j for _, j in pairs)

        def logdensity(u):
            x, log_jac = user(u)
            lp = -0.5 * jnp.sum(jnp.square(resid(x))) + log_jac
            for k, name in enumerate(layout.free_names):
                if name in prior_fns:
                    lp = lp + jnp.asarray(prior_fns[name](x[k]), dtype)
            return jnp.where(jnp.isfinite(lp), lp, -jnp.inf)

        def chain(key):
            k_start, k_warm, k_draw = jax.random.split(key, 3)
            u0 = jax.random.normal(k_start, x_hat.shape, dtype)  # a draw of the approximation
            # target acceptance 0.9 (Stan's default is 0.8): the bounded parameters' logistic
            # transforms give curved tails (lam_star of a shear profile), where 0.8 leaves a few
            # divergent transitions per thousand; the smaller step costs about 20 % more steps
            warmup = blackjax.window_adaptation(blackjax.nuts, logdensity, target_acceptance_rate=TARGET_ACCEPTANCE,
                                                adaptation_info_fn=get_filter_adapt_info_fn())
            (state, tuned), _ = warmup.run(k_warm, u0, num_steps=num_warmup)
            step = blackjax.nuts(logdensity, **tuned).step

            def one(state, k):
                state, info = step(k, state)
                return state, (user(state.position)[0], info.is_divergent,
                               info.num_integration_steps)

            _, out = jax.lax.scan(one, state, jax.random.split(k_draw, num_samples))
            return (*out, tuned["step_size"])

        return jax.vmap(chain)(jax.random.split(key, num_chains))

    return jax.jit(run)


TARGET_ACCEPTANCE = 0.9

def _count(name, value, minimum):
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ParameterError(f"sample: {name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _key(key):
    if key is None:
        return jax.random.key(0)
    if isinstance(key, numbers.Integral) and not isinstance(key, bool):
        return jax.random.key(int(key))
    if isinstance(key, jax.Array) and (jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
                                       or (key.dtype == jnp.uint32 and key.shape == (2,))):
        return key
    raise ParameterError(f"sample: key must be None, an int seed or a JAX PRNG key, got {key!r}")


def _priors(priors, layout):
    """``priors`` as a hashable tuple of ``(name, log_prior)``, checked."""
    if priors is None:
        return ()
    if not isinstance(priors, dict):
        raise ParameterError("sample: priors must be a dict name -> log_prior(x)")
    out = []
    for name, prior in priors.items():
        if name not in layout.names:
            raise ParameterError(f"sample: prior for unknown parameter {name!r}; "
                                 f"have {list(layout.names)}")
        if name not in layout.free_names:
            raise ParameterError(f"sample: prior for {name!r}, which does not vary")
        fn = getattr(prior, "log_prob", prior)
        if not callable(fn):
            raise ParameterError(f"sample: the prior of {name!r} must be a callable log density "
                                 f"or have a log_prob method, got {prior!r}")
        out.append((name, fn))
    return tuple(sorted(out, key=lambda item: item[0]))


def sample(residuals, params, *, args=(), num_warmup=1000, num_samples=1000, num_chains=4,
           key=None, priors=None) -> Posterior:
    r"""Draws from the posterior of ``params`` under the Gaussian likelihood of ``residuals``.

    ``residuals(values, *args)`` and ``params`` are those of :func:`least_squares` (residuals
    already divided by their errors). The log posterior density is

    .. math:: \log p(x \mid \text{data}) = -\tfrac12 \sum_i r_i(x)^2 + \sum_k \log\pi_k(x_k)
              + \text{const},

    with :math:`\pi_k` uniform inside the bounds of each parameter by default (an improper flat
    prior where a side is open). ``priors`` maps names of varying parameters to a log density
    ``log_prior(x) -> scalar`` in user coordinates (unnormalised is fine; an object with a
    ``log_prob`` method, such as a numpyro distribution, works too); it replaces the flat
    default of that parameter, still truncated to its bounds. Parameters with ``vary=False``
    stay at their values.

    Sampling runs in unconstrained coordinates :math:`z`, with the log-Jacobian of the bijection
    :math:`x = T(z)` added: :math:`x = z` (no bounds), :math:`x = \min + e^z` or
    :math:`x = \max - e^z` (one bound, :math:`\log|T'| = z`), :math:`x = \min + (\max - \min)
    \sigma(z)` (two, :math:`\log|T'| = \log(\max - \min) + \log\sigma(z) + \log\sigma(-z)`),
    whitened by the least-squares covariance: :math:`z = z_0 + L u` with :math:`L L^T` the
    covariance :math:`(J^T J)^{+}` at the optimum (bounds ignored) carried into :math:`z`, so
    that :math:`u` is about standard normal where the Gaussian approximation is good (the
    adapted diagonal mass matrix corrects the rest). The chains start at that
    optimum (:func:`least_squares`, run first; a parameter at a bound starts half its error bar
    inside) plus a standard-normal jitter in :math:`u` (a draw of the
    Gaussian approximation), then run ``num_warmup`` steps of NUTS with window adaptation (step
    size and diagonal mass matrix, per chain) and keep ``num_samples`` draws each: all chains in
    one ``jax.vmap``-ed, jitted call (compiled once per model, data shapes and sizes).

    ``key``: a JAX PRNG key or an int seed (default ``0``); the same key gives bit-identical
    draws. Returns a :class:`Posterior`.
    """
    num_warmup = _count("num_warmup", num_warmup, 1)
    num_samples = _count("num_samples", num_samples, 1)
    num_chains = _count("num_chains", num_chains, 1)
    key = _key(key)
    _, args, layout, _, _ = prepare(params, args, **fit_options({}))
    priors = _priors(priors, layout)
    fit = least_squares(residuals, params, args=args)
    x_all = jnp.stack([fit.values[n] for n in layout.names])
    if not bool(jnp.all(jnp.isfinite(x_all))):
        raise FitError(f"sample: the least-squares start is not finite ({fit.message})")
    dynamic, treedef, static = split_args(args)
    run = _jitted_sampler(residuals, layout, treedef, static, priors, num_warmup, num_samples,
                          num_chains)
    draws, divergent, n_leapfrog, step_size = jax.device_get(run(key, x_all, dynamic))
    return Posterior(
        draws={n: draws[..., k] for k, n in enumerate(layout.free_names)},
        divergent=divergent,
        step_size=step_size,
        n_leapfrog=n_leapfrog,
        fit=fit,
        fixed={n: fit.values[n] for n in layout.names if n not in layout.free_names},
    )
