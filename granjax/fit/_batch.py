"""Many fits in one compiled call: ``fit_batch`` (vmap over ``args``) and ``fit_ragged``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import DataError, ParameterError
from ._least_squares import _core, fit_options, prepare
from ._result import FitResult

__all__ = ["fit_batch", "fit_ragged"]


#: Members fitted at once by ``fit_batch(..., chunk_size="auto")`` on a CPU: large enough to fill
#: the vector units and both intra-op threads, small enough that a chunk's working set stays in
#: the caches (measured on the 2-core benchmark machine: 10,000 Couette profiles in chunks of 500
#: ran 1.1x-1.5x faster than one vmap over all of them, over repeated runs; chunks of 250-400 were
#: slower than no chunking, as their fusions no longer split over both threads).
CPU_CHUNK = 512


def _chunk_size(chunk_size, count):
    """Members per chunk (0: one vmap over the whole batch)."""
    if chunk_size == "auto":
        chunk_size = CPU_CHUNK if jax.default_backend() == "cpu" else None
    if chunk_size is None:
        return 0
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ParameterError(f"fit_batch: chunk_size must be a positive integer, None or 'auto', "
                             f"got {chunk_size!r}")
    if count <= chunk_size:
        return 0
    chunks = -(-count // int(chunk_size))
    return -(-count // chunks)  # equal chunks: at most chunks - 1 padded members


def _axes_per_arg(args, in_axes):
    """``in_axes`` as one int-or-None per argument, or None where it is a finer pytree prefix
    (then the batch is not chunked: ``jax.vmap`` reads such prefixes itself)."""
    if not isinstance(in_axes, (tuple, list)):
        in_axes = (in_axes,) * len(args)
    if len(in_axes) != len(args):
        raise ParameterError(f"fit_batch: in_axes has {len(in_axes)} entries for {len(args)} args")
    if not all(ax is None or isinstance(ax, (int, np.integer)) for ax in in_axes):
        return None
    return tuple(in_axes)


def fit_batch(residuals, params, args_batched, *, in_axes=0, mask=None, chunk_size="auto",
              **options) -> FitResult:
    """Fit every member of a batch of ``args`` with one compile; returns a batched FitResult.

    ``args_batched`` is the tuple of ``residuals``' extra arguments with a leading batch axis
    (``in_axes`` as in ``jax.vmap``: an int or ``None`` for all, or one per argument); ``mask``
    (batch axis 0, the residual vector's shape) zeroes padded residuals and counts only the rest
    as data. ``options`` are those of ``least_squares``.

    ``chunk_size``: members fitted at once. The batch runs as a sequence of vmapped chunks of
    (nearly) equal size, each an LM loop that stops when its own slowest member has converged,
    so a slow member holds up only its chunk, and each chunk's arrays stay in the CPU caches.
    ``"auto"`` (default): :data:`CPU_CHUNK` on a CPU, the whole batch at once on an accelerator;
    ``None``: the whole batch at once. Members never interact, so a member's fit does not depend
    on the chunking beyond rounding (XLA may order a member's sums differently for another chunk
    shape, which can move the point where LM stops within its tolerance).
    """
    _, args, layout, opts, x0 = prepare(params, args_batched, **fit_options(options))
    if mask is not None:
        mask = jnp.asarray(mask, bool)
    axes = _axes_per_arg(args, in_axes)
    size = 0
    if axes is not None:
        counts = set()
        for i, (a, ax) in enumerate(zip(args, axes)):
            for leaf in jax.tree.leaves(a) if ax is not None else ():
                shape = np.shape(leaf)
                if not -len(shape) <= ax < len(shape):
                    raise DataError(f"fit_batch: argument {i} has shape {shape}, no batch axis "
                                    f"{ax} (pass in_axes=None for an argument shared by all)")
                counts.add(int(shape[ax]))
        if mask is not None:
            counts.add(int(mask.shape[0]))
        if len(counts) != 1:
            raise DataError("fit_batch: the batched arguments disagree on the batch size: "
                            f"{sorted(counts)}" if counts else "fit_batch: no batched argument")
        count = counts.pop()
        size = _chunk_size(chunk_size, count)
    else:
        _chunk_size(chunk_size, 0)  # still reject a malformed chunk_size

    def solve(a, m):
        return _core(residuals, layout, opts, x0, a, m)

    if not size:
        ax = in_axes if axes is None else axes
        if mask is None:
            return jax.vmap(lambda a: solve(a, None), in_axes=(ax,))(args)
        return jax.vmap(solve, in_axes=(ax, 0))(args, mask)

    chunks = -(-count // size)
    pad = chunks * size - count

    def split(x, ax):  # batch axis first, padded by repeating the last member, then (chunks, size)
        x = jnp.moveaxis(jnp.asarray(x), ax, 0)
        x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]) if pad else x
        return x.reshape(chunks, size, *x.shape[1:])

    batched = tuple(None if ax is None else jax.tree.map(lambda x, ax=ax: split(x, ax), a)
                    for a, ax in zip(args, axes))
    fixed = tuple(a if ax is None else None for a, ax in zip(args, axes))
    mask_chunks = None if mask is None else split(mask, 0)

    def one_chunk(xs):
        b, m = xs
        full = tuple(f if ax is None else x for f, x, ax in zip(fixed, b, axes))
        inner = tuple(None if ax is None else 0 for ax in axes)
        if m is None:
            return jax.vmap(lambda a: solve(a, None), in_axes=(inner,))(full)
        return jax.vmap(solve, in_axes=(inner, 0))(full, m)

    out = jax.lax.map(one_chunk, (batched, mask_chunks))
    return jax.tree.map(lambda y: y.reshape(chunks * size, *y.shape[2:])[:count], out)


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
