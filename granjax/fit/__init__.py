"""granjax.fit: bounded least squares with honest uncertainties, JAX-native and vmappable.

- ``Param(value, *, min=None, max=None, vary=True)``: a fit parameter.
- ``least_squares(residuals, params, *, args=(), method="lm", loss="linear", ...)``: one fit,
  returning a ``FitResult`` (values, stderr, covariance, chi2, AIC/BIC, convergence, reasons).
- ``fit_batch`` / ``fit_ragged``: many data sets in one compiled, vmapped call.
- ``profile_ci``: profile-likelihood confidence intervals; ``multistart``: many starts at once.
"""

from ._batch import fit_batch, fit_ragged
from ._least_squares import least_squares
from ._nist import NIST_MODELS, NistProblem, load_nist
from ._params import Param
from ._profile import MultistartResult, ProfileCI, multistart, profile_ci
from ._result import FitResult

__all__ = [
    "NIST_MODELS",
    "FitResult",
    "MultistartResult",
    "NistProblem",
    "Param",
    "ProfileCI",
    "fit_batch",
    "fit_ragged",
    "least_squares",
    "load_nist",
    "multistart",
    "profile_ci",
]
