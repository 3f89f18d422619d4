r"""``sample``: posterior draws of a least-squares model by NUTS, started at the fit.

The sampler is blackjax's NUTS with Stan's window adaptation (step size by dual averaging, a
diagonal mass matrix from the warmup draws). blackjax, not numpyro: both are maintained JAX
libraries with a NUTS of the same lineage (Hoffman & Gelman 2014 with Betancourt's multinomial
variant) and import in about the same time (benchmarks/DESIGN.md, "Imports"), but blackjax is a library of pure ``init``/``step`` functions on a log-density,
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
import itertools
import numbers

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import FitError, ParameterError
from .._threads import calls, workers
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
    - ``fixed``: the values of the parameters with ``vary=False``;
    - ``betas``: the inverse temperatures of each chain's replicas (``(1.0,)``: plain NUTS),
      and ``swap_acceptance``: the accepted fraction of proposed swaps of each neighbouring
      pair, shape ``(chains, len(betas) - 1)``.
    """

    draws: dict
    divergent: np.ndarray
    step_size: np.ndarray
    n_leapfrog: np.ndarray
    fit: FitResult
    fixed: dict
    betas: tuple = (1.0,)
    swap_acceptance: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))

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
def _jitted_sampler(*config):
    """The jitted sampler for one set of static inputs (as ``_least_squares._jitted_core``;
    ``config`` as for :func:`_sampler_fn`)."""
    return jax.jit(_sampler_fn(*config))


def _program_sampler(*config):
    """The sampler as a ``granjax._cache.Program``: compiled once and kept on disk, so that a
    later process loads it instead of tracing blackjax's NUTS and its window adaptation again
    (seconds: benchmarks/DESIGN.md, "Imports"). Only for residuals whose ``repr`` names them (the scene layer's);
    the PRNG keys go in as their raw data (a serialised executable takes plain arrays)."""
    from .._cache import Program

    run = _sampler_fn(*config)

    def from_key_data(key_data, x_all, dynamic):
        return run(jax.random.wrap_key_data(key_data), x_all, dynamic)

    prog = Program("sample", from_key_data, config)
    return _KeyData(prog)


@dataclasses.dataclass(frozen=True)
class _KeyData:
    """A program on raw key data, called with keys (see :func:`_program_sampler`)."""

    program: object

    def __call__(self, keys, x_all, dynamic):
        return self.program(jax.random.key_data(keys), x_all, dynamic)

    def prefetch(self, keys, x_all, dynamic):
        self.program.prefetch(jax.random.key_data(keys), x_all, dynamic)


def _sampler_fn(residuals, layout, treedef, static, priors, num_warmup, num_samples,
                betas=(1.0,)):
    """The sampler for one set of static inputs:
    ``run(keys, x_all, dynamic) -> (draws, divergent, n_leapfrog, step_size, swaps)``, one
    chain per key of ``keys`` (the leading axis of every output). :func:`sample` calls it with
    one key at a time, the chains in threads: on a CPU two chains in one ``vmap`` take about
    twice as long as one, while one chain per call runs each on a core of its own
    (benchmarks/DESIGN.md, "Chains in threads").

    ``betas``: the inverse temperatures of the replicas of each chain, ``betas[0] == 1`` the
    posterior itself; one replica is plain NUTS (``swaps`` is then empty)."""
    free = np.asarray(layout.free)
    kinds, lower, upper = layout.kinds, layout.lower, layout.upper
    prior_fns = dict(priors)
    tempered = len(betas) > 1

    def run(keys, x_all, dynamic):
        # imported when traced, not when built: a process that loads the compiled sampler from
        # disk does not import blackjax (benchmarks/DESIGN.md, "Imports")
        import blackjax
        from blackjax.adaptation.base import get_filter_adapt_info_fn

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

        # the reference of the tempered densities (see _exchange) in the open directions: a
        # Gaussian in z around the start, REFERENCE_WIDTH times the Gaussian approximation wide
        open_ = np.array([kinds[k] != "both" and name not in prior_fns
                          for k, name in enumerate(layout.free_names)], bool)
        ref_sd = REFERENCE_WIDTH * jnp.sqrt(jnp.sum(jnp.square(whiten), axis=1))

        def terms(u):
            """-chi2/2 at ``u``; log prior density plus log-Jacobian; log reference density."""
            x, log_jac = user(u)
            prior = jnp.zeros((), dtype)
            for k, name in enumerate(layout.free_names):
                if name in prior_fns:
                    prior = prior + jnp.asarray(prior_fns[name](x[k]), dtype)
            ref = -0.5 * jnp.sum(jnp.where(open_, jnp.square((whiten @ u) / ref_sd), 0.0))
            return -0.5 * jnp.sum(jnp.square(resid(x))), log_jac + prior, ref

        def tempered_part(u):
            """What the temperature multiplies: log L - log q."""
            ll, _, ref = terms(u)
            return jnp.where(jnp.isfinite(ll), ll - ref, -jnp.inf)

        def logdensity(u, beta=None):
            """The log posterior density of ``u``; with ``beta``, the tempered density
            ``beta (log L - log q) + log prior + log q``, the posterior at ``beta = 1``."""
            ll, base, ref = terms(u)
            lp = ll + base if beta is None else beta * (ll - ref) + base + ref
            return jnp.where(jnp.isfinite(lp), lp, -jnp.inf)

        def adapt(key, u0, beta, num_steps=num_warmup):
            # target acceptance 0.9 (Stan's default is 0.8): the bounded parameters' logistic
            # transforms give curved tails (lam_star of a shear profile), where 0.8 leaves a few
            # divergent transitions per thousand; the smaller step costs about 20 % more steps
            warmup = blackjax.window_adaptation(
                blackjax.nuts, functools.partial(logdensity, beta=beta),
                target_acceptance_rate=TARGET_ACCEPTANCE,
                adaptation_info_fn=get_filter_adapt_info_fn())
            (state, tuned), _ = warmup.run(key, u0, num_steps=num_steps)
            return state, tuned

        def chain(key):
            k_start, k_warm, k_draw = jax.random.split(key, 3)
            u0 = jax.random.normal(k_start, x_hat.shape, dtype)  # a draw of the approximation
            if not tempered:
                state, tuned = adapt(k_warm, u0, None)
                step = blackjax.nuts(logdensity, **tuned).step

                def one(state, k):
                    state, info = step(k, state)
                    return state, (user(state.position)[0], info.is_divergent,
                                   info.num_integration_steps)

                _, out = jax.lax.scan(one, state, jax.random.split(k_draw, num_samples))
                return (*out, tuned["step_size"], jnp.zeros((0,), dtype))
            return _exchange(k_warm, k_draw, u0)

        def _exchange(k_warm, k_draw, u0):
            """Replica exchange (parallel tempering; Swendsen & Wang 1986, Geyer 1991): one
            NUTS chain per inverse temperature ``beta_i``, drawing from
            ``(L prior)^beta_i q^(1 - beta_i)`` (the posterior at ``beta = 1``), and, after every
            step, a swap of neighbouring replicas ``i, i+1`` (the even pairs on even steps, the
            odd pairs on odd ones; Syed et al. 2021) accepted with probability
            ``min(1, exp((beta_i - beta_i+1) (l_i+1 - l_i)))``, ``l = log L - log q``. The
            reference ``q`` is a wide Gaussian in the directions with no upper or no lower bound
            (and no prior), uniform in the bounded ones: a flat prior over an open range, which
            does no harm at ``beta = 1`` where ``L`` has fallen to nothing, would leave the hot
            replicas an improper density to walk off in. Written here because blackjax 1.7
            has no replica exchange (its tempered SMC returns weighted particles, not chains).

            Warmup, in three parts: half of ``num_warmup`` steps of blackjax's window
            adaptation at each temperature alone; a quarter exchanging with those settings,
            whose draws give each temperature's diagonal mass matrix (the variance, with
            Stan's regularisation), now across the modes the swaps brought in; a quarter of
            dual averaging of each step size at that mass matrix, exchanging. The
            beta = 1 replica's settings are then fit for every mode it visits, not only the
            one its own warmup found."""
            from blackjax.adaptation.step_size import dual_averaging_adaptation

            beta = jnp.asarray(betas, dtype)
            n = len(betas)
            pair = jnp.arange(n - 1)
            n_a = max(num_warmup // 2, 1)
            n_b = (num_warmup - n_a) // 2
            n_c = num_warmup - n_a - n_b
            k_a, k_b, k_c = jax.random.split(k_warm, 3)
            states, tuned = jax.vmap(functools.partial(adapt, num_steps=n_a),
                                     in_axes=(0, None, 0))(jax.random.split(k_a, n), u0, beta)
            step_size, imm = tuned["step_size"], tuned["inverse_mass_matrix"]

            def nuts_step(k, state, b, eps, inverse_mass):
                return blackjax.nuts(functools.partial(logdensity, beta=b), step_size=eps,
                                     inverse_mass_matrix=inverse_mass).step(k, state)

            def reinit(position, b):
                return blackjax.nuts.init(position, functools.partial(logdensity, beta=b))

            def sweep(states, k, t, eps, inverse_mass):
                """One NUTS step of every replica, then the swaps of parity ``t``."""
                k_step, k_swap = jax.random.split(k)
                states, info = jax.vmap(nuts_step)(jax.random.split(k_step, n), states, beta,
                                                  eps, inverse_mass)
                ll = jax.vmap(tempered_part)(states.position)
                log_acc = (beta[:-1] - beta[1:]) * (ll[1:] - ll[:-1])
                accept = ((pair % 2 == t % 2)
                          & (jnp.log(jax.random.uniform(k_swap, (n - 1,), dtype)) < log_acc))
                a = accept.astype(jnp.int32)
                perm = jnp.arange(n) + jnp.pad(a, (0, 1)) - jnp.pad(a, (1, 0))
                return jax.vmap(reinit)(states.position[perm], beta), info, accept

            # The three exchanging parts (the draws that give the mass matrix, the step-size
            # tuning, the draws kept) are one scan, with one copy of the replicas' NUTS step, not
            # three: the compiled sampler is then about half as large, to compile and to load
            # (fits/guillard2016_shear, 8 replicas: 6.8 MB as three scans). Each part's steps
            # keep their own keys and swap parities; where num_warmup is too short for the
            # second and third parts of the warmup, the window adaptation's settings stay.
            tuning = n_b > 0 and n_c > 0
            counts = (n_b, n_c, num_samples) if tuning else (0, 0, num_samples)
            keys = jnp.concatenate([jax.random.split(k, c)
                                    for k, c in zip((k_b, k_c, k_draw), counts) if c])
            part = jnp.asarray(np.repeat(np.arange(3), counts))
            parity = jnp.asarray(np.concatenate([np.arange(c) for c in counts]))
            n_mass = max(counts[0], 1)
            da_init, da_update, da_final = dual_averaging_adaptation(TARGET_ACCEPTANCE)

            def regularised(pos):
                """Each temperature's variance over the first part's draws, with Stan's
                regularisation: the inverse mass matrix of the other two parts."""
                return (n_mass / (n_mass + 5.0)) * pos.var(axis=0) + 1e-3 * (5.0 / (n_mass + 5.0))

            def settings(p, da, imm_p):
                """The step sizes and inverse mass matrices of part ``p``: the window
                adaptation's; then ``imm_p`` (:func:`regularised`) with the step size being tuned,
                then its final value."""
                if not tuning:
                    return step_size, imm
                eps = jnp.where(p == 1, jnp.exp(da.log_step_size), jax.vmap(da_final)(da))
                return jnp.where(p == 0, step_size, eps), jnp.where(p == 0, imm, imm_p)

            def one(carry, xs):
                states, da, pos, imm_p = carry
                k, t, p, i = xs
                states, info, accept = sweep(states, k, t, *settings(p, da, imm_p))
                da = jax.tree_util.tree_map(lambda new, old: jnp.where(p == 1, new, old),
                                            jax.vmap(da_update)(da, info.acceptance_rate), da)
                j = jnp.minimum(i, n_mass - 1)
                pos = pos.at[j].set(jnp.where(p == 0, states.position, pos[j]))
                # the variance once, after the first part's last draw (not at every step)
                imm_p = jax.lax.cond(i == n_mass - 1, regularised, lambda _: imm_p, pos)
                return (states, da, pos, imm_p), (user(states.position[0])[0],
                                                  info.is_divergent[0],
                                                  info.num_integration_steps[0], accept)

            carry = (states, jax.vmap(da_init)(step_size),
                     jnp.zeros((n_mass, *states.position.shape), dtype), imm)
            (_, da, _, imm_p), out = jax.lax.scan(one, carry,
                                                  (keys, parity, part, jnp.arange(len(parity))))
            x, divergent, n_leapfrog, accepted = (o[len(parity) - num_samples:] for o in out)
            step_size = settings(2, da, imm_p)[0]
            tried = (jnp.arange(num_samples)[:, None] % 2 == pair[None, :] % 2)
            rate = accepted.sum(0) / jnp.maximum(tried.sum(0), 1)
            return x, divergent, n_leapfrog, step_size[0], rate

        return jax.vmap(chain)(keys)

    return run


TARGET_ACCEPTANCE = 0.9

#: Width of the reference Gaussian of tempered replicas in the open directions, in units of the
#: least-squares approximation (in unconstrained coordinates).
REFERENCE_WIDTH = 10.0

#: The hottest replica of an ``int`` ladder: beta = 1/100, chi2 flattened a hundredfold, so that
#: a valley of tens in chi2 between two modes is crossed.
BETA_MIN = 0.01


def _ladder(temperatures):
    """Inverse temperatures, 1 first: ``K`` (int) -> geometric from 1 to :data:`BETA_MIN`; or
    an explicit decreasing sequence of betas in (0, 1] starting at 1."""
    if isinstance(temperatures, numbers.Integral) and not isinstance(temperatures, bool):
        k = _count("temperatures", temperatures, 1)
        return tuple(float(BETA_MIN ** (i / (k - 1))) if k > 1 else 1.0 for i in range(k))
    try:
        betas = tuple(float(b) for b in temperatures)
    except (TypeError, ValueError):
        raise ParameterError(f"sample: temperatures must be an int or a sequence of inverse "
                             f"temperatures, got {temperatures!r}") from None
    if (not betas or betas[0] != 1.0 or any(not 0 < b <= 1 for b in betas)
            or any(b >= a for a, b in itertools.pairwise(betas))):
        raise ParameterError(f"sample: inverse temperatures must start at 1 and decrease within "
                             f"(0, 1], got {betas}")
    return betas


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
           key=None, priors=None, temperatures=1, _cached=False) -> Posterior:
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
    size and diagonal mass matrix, per chain) and keep ``num_samples`` draws each: one jitted program
    (compiled once per model, data shapes and sizes, whatever the number of chains) runs one
    chain per call, the chains in threads, one per core (on a CPU two chains in one ``vmap``
    take twice as long as one). Chain ``c`` draws with key ``jax.random.split(key,
    num_chains)[c]``.

    ``temperatures``: ``1`` (default) runs the NUTS chains alone. More replicas run *replica
    exchange* (parallel tempering): each chain becomes ``K`` NUTS replicas at inverse
    temperatures :math:`1 = \beta_0 > \beta_1 > \dots`, replica :math:`k` drawing from
    :math:`L^{\beta_k}\,\pi` (likelihood flattened, prior kept), with swaps of neighbours
    after every step; the draws are those of :math:`\beta_0 = 1`. Hot replicas cross the low
    valleys between modes that a NUTS chain never crosses, and the swaps carry them down, so that
    separated modes get their right weights. An ``int`` ``K`` gives the geometric ladder
    :math:`\beta_k = 0.01^{k/(K-1)}`; a decreasing sequence starting at 1 gives the betas
    themselves (denser near 1 where the posterior changes shape quickly between temperatures:
    ``Posterior.swap_acceptance``, per chain and neighbouring pair, says where swaps are rare).
    Cost: ``K`` times the NUTS chains. The hot replicas draw from
    :math:`(L\,\pi)^{\beta} q^{1-\beta}`, with a reference :math:`q` that is uniform in
    the bounded directions and, in those open on a side, a Gaussian in :math:`z` 10 times as
    wide as the least-squares approximation (which keeps them proper where a flat prior over an
    open range is not; a parameter with a prior of its own gets none, so that prior must be
    proper); the draws at :math:`\beta = 1` do not depend on it. Note that R-hat does not see
    a mode that no chain found: NUTS chains all started in one mode agree, with R-hat near 1.

    ``key``: a JAX PRNG key or an int seed (default ``0``); the same key gives bit-identical
    draws. Returns a :class:`Posterior`.
    """
    num_warmup = _count("num_warmup", num_warmup, 1)
    num_samples = _count("num_samples", num_samples, 1)
    num_chains = _count("num_chains", num_chains, 1)
    key = _key(key)
    args, dynamic, layout, _, config = _setup(residuals, params, args, priors, num_warmup,
                                              num_samples, temperatures)
    fit = least_squares(residuals, params, args=args)
    x_all = jnp.stack([fit.values[n] for n in layout.names])
    if not bool(jnp.all(jnp.isfinite(x_all))):
        raise FitError(f"sample: the least-squares start is not finite ({fit.message})")
    keys = jax.random.split(key, num_chains)
    if _cached:  # the scene layer, whose residuals have a stable repr: the program cache on disk
        run = _program_sampler(*config)
    else:  # compiled here, once, for the threads below to share
        run = _jitted_sampler(*config).lower(keys[:1], x_all, dynamic).compile()

    def chain(c):
        return jax.device_get(run(keys[c:c + 1], x_all, dynamic))

    parts = list(calls(chain, range(num_chains), workers(num_chains)))
    draws, divergent, n_leapfrog, step_size, swaps = (np.concatenate(p) for p in zip(*parts))
    betas = config[-1]
    return Posterior(
        draws={n: draws[..., k] for k, n in enumerate(layout.free_names)},
        divergent=divergent,
        step_size=step_size,
        n_leapfrog=n_leapfrog,
        fit=fit,
        fixed={n: fit.values[n] for n in layout.names if n not in layout.free_names},
        betas=betas,
        swap_acceptance=swaps,
    )


def _setup(residuals, params, args, priors, num_warmup, num_samples, temperatures):
    """``(args, dynamic, layout, x0, config)``: the prepared arguments and their array leaves
    (:func:`split_args`), the parameter layout, the start values and the static configuration of
    the sampler's program (:func:`_sampler_fn`)."""
    _, args, layout, _, x0 = prepare(params, args, **fit_options({}))
    dynamic, treedef, static = split_args(args)
    config = (residuals, layout, treedef, static, _priors(priors, layout), num_warmup,
              num_samples, _ladder(temperatures))
    return args, dynamic, layout, x0, config


def prefetch(residuals, params, *, args=(), num_warmup=1000, num_samples=1000, priors=None,
             temperatures=1) -> None:
    """Starts loading the compiled sampler of ``sample(..., _cached=True)`` with these options
    from the program cache on disk in a background thread (:meth:`granjax._cache.Program.prefetch`;
    nothing where it is not on disk or already loaded), so that the call finds it loaded: the
    scene layer calls it before the least-squares refit that starts the chains."""
    _, dynamic, _, x0, config = _setup(residuals, params, args, priors, num_warmup, num_samples,
                                       temperatures)
    _program_sampler(*config).prefetch(jax.random.split(jax.random.key(0), 1), x0, dynamic)
