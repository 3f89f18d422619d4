"""Robust losses (scipy.optimize.least_squares conventions) as a rescaling of the residuals.

scipy minimises ``0.5 * C**2 * sum(rho((r / C)**2))``. The same minimum is reached by an ordinary
least-squares solve on ``r_eff = r * sqrt(rho(z) / z)``, ``z = (r / C)**2``, because
``sum(r_eff**2) = C**2 * sum(rho(z))``; ``r_eff`` is smooth (it tends to ``r`` as ``z -> 0``), so
the exact Jacobian of the rescaled residuals is available to Levenberg-Marquardt.
"""

from __future__ import annotations

import jax.numpy as jnp

from .._errors import ParameterError

__all__ = ["LOSSES", "robust_residuals"]


def _soft_l1(z):
    return 2 * (jnp.sqrt(1 + z) - 1)


def _huber(z):
    return jnp.where(z <= 1, z, 2 * jnp.sqrt(jnp.where(z <= 1, 1.0, z)) - 1)


def _cauchy(z):
    return jnp.log1p(z)


LOSSES = {"linear": None, "soft_l1": _soft_l1, "huber": _huber, "cauchy": _cauchy}


def check_loss(loss: str, f_scale) -> None:
    if loss not in LOSSES:
        raise ParameterError(f"loss must be one of {sorted(LOSSES)}, got {loss!r}")
    if not float(f_scale) > 0:
        raise ParameterError(f"f_scale must be > 0, got {f_scale}")


def robust_residuals(r, loss: str, f_scale: float):
    """Residuals whose sum of squares is ``f_scale**2 * sum(rho((r / f_scale)**2))``."""
    rho = LOSSES[loss]
    if rho is None:
        return r
    z = jnp.square(r / f_scale)
    small = z < 1e-12
    z_safe = jnp.where(small, 1.0, z)
    return r * jnp.where(small, 1.0, jnp.sqrt(rho(z_safe) / z_safe))
