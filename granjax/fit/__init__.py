"""granjax.fit: bounded least squares with honest uncertainties, JAX-native and vmappable.

- ``Param(value, *, min=None, max=None, vary=True)``: a fit parameter.
- ``least_squares(residuals, params, *, args=(), method="lm", loss="linear", ...)``: one fit,
  returning a ``FitResult`` (values, stderr, covariance, chi2, AIC/BIC, convergence, reasons).
- ``fit_batch`` / ``fit_ragged``: many data sets in one compiled, vmapped call.
- ``profile_ci``: profile-likelihood confidence intervals; ``multistart``: many starts at once
  (the best by ``better_start``, the rule every scene fit keeps its best start by).
- ``sample(residuals, params, *, args=(), num_warmup, num_samples, num_chains, key, priors)``:
  posterior draws by NUTS (blackjax) under the same residuals' Gaussian likelihood, returning a
  ``Posterior`` (draws, ``summary()``, divergences, ``to_arviz()``).

``least_squares`` (and ``fit_batch``) are differentiable: ``jax.grad``/``jacrev``/``jacfwd`` of
any function of the results with respect to the array leaves of ``args`` and to fixed parameters'
values are exact (implicit differentiation at the optimum, ``_implicit``).
"""

from .. import _config

_config.ensure()

from ._batch import fit_batch, fit_ragged  # noqa: E402
from ._least_squares import least_squares
from ._nist import NIST_MODELS, NistProblem, load_nist
from ._params import Param
from ._profile import MultistartResult, ProfileCI, best_start, better_start, multistart, profile_ci
from ._result import FitResult
from ._sample import Posterior, sample

__all__ = [
    "NIST_MODELS",
    "FitResult",
    "MultistartResult",
    "NistProblem",
    "Param",
    "Posterior",
    "ProfileCI",
    "best_start",
    "better_start",
    "fit_batch",
    "fit_ragged",
    "least_squares",
    "load_nist",
    "multistart",
    "profile_ci",
    "sample",
]
