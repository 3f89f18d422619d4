"""Many fits in one compiled call: ``fit_batch`` (vmap over ``args``) and ``fit_ragged``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import DataError
from ._least_squares import _core, fit_options, prepare
from ._result import FitResult

__all__ = ["fit_batch", "fit_ragged"]


def fit_batch(residuals, params, args_batched, *, in_axes=0, mask=None, **options) -> FitResult:
    """Fit every member of a batch of ``args`` with one compile; returns a batched FitResult.

    ``args_batched`` is the tuple of ``residuals``' extra arguments with a leading batch axis
    (``in_axes`` as in ``jax.vmap``); ``mask`` (same batch axis, shape of the residual vector)
    zeroes padded residuals and counts only the rest as data. ``options`` are those of
    ``least_squares``.
    """
    _, args, layout, opts, x0 = prepare(params, args_batched, **fit_options(options))
    solve = lambda a, m: _core(residuals, layout, opts, x0, a, m)  # noqa: E731
    if mask is None:
        return jax.vmap(lambda a: solve(a, None), in_axes=(in_axes,))(args)
    return jax.vmap(solve, in_axes=(in_axes, 0))(args, jnp.asarray(mask, bool))


def _bucket(n: int) -> int:
    return 1 << max(int(n) - 1, 0).bit_length()


def fit_ragged(residuals, params, profiles, **options) -> FitResult:
    """Fit profiles of different lengths, padded to one power-of-two length with a mask.

    ``profiles`` is a sequence of tuples of 1-D arrays (e.g. ``(n, v, sigma)``), all arrays of one
    profile of the same length. Each array is padded by repeating its last element to the bucket
    length ``2**ceil(log2(max length))``, so a new length compiles again only when it changes
    bucket; padded residuals are zeroed and not counted as data (``dof`` is per profile).
    """
    profiles = [tuple(np.asarray(a) for a in p) for p in profiles]
    if not profiles:
        raise DataError("fit_ragged: no profiles")
    lengths = []
    for k, prof in enumerate(profiles):
        sizes = {a.shape[0] for a in prof}
        if len(sizes) != 1 or any(a.ndim != 1 for a in prof):
            raise DataError(f"fit_ragged: profile {k} needs 1-D arrays of one length, "
                            f"got shapes {[a.shape for a in prof]}")
        lengths.append(sizes.pop())
    size = _bucket(max(lengths))
    stacked = tuple(
        np.stack([np.pad(p[j], (0, size - n), mode="edge") for p, n in zip(profiles, lengths)])
        for j in range(len(profiles[0]))
    )
    mask = np.arange(size)[None, :] < np.asarray(lengths)[:, None]
    return fit_batch(residuals, params, stacked, mask=mask, **options)
