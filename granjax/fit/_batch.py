"""Many fits in one compiled call: ``fit_batch`` (vmap over ``args``, sharded over devices) and
``fit_ragged``."""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .._errors import DataError, ParameterError
from ._least_squares import _core, check_call, fit_options, is_array, prepare
from ._result import FitResult

__all__ = ["fit_batch", "fit_ragged"]


#: Members fitted at once by ``fit_batch(..., chunk_size="auto")`` on a CPU: large enough to fill
#: the vector units and both intra-op threads, small enough that a chunk's working set stays in
#: the caches; smaller chunks no longer split their fusions over both threads
#: (benchmarks/DESIGN.md, "Chunk size of a CPU batch").
CPU_CHUNK = 512

#: The name of the one mesh axis that ``fit_batch`` shards the batch over.
BATCH_AXIS = "batch"


def _pieces(chunk_size, count, n_devices=1, platform=None):
    """``(size, per_device)``: the batch is cut into ``n_devices * per_device`` equal pieces of
    ``size`` members (the last ones padded), each fitted as one vmap; ``per_device`` is the
    fewest pieces per device that keep a piece within ``chunk_size``."""
    if chunk_size == "auto":
        platform = platform or jax.default_backend()
        chunk_size = CPU_CHUNK if platform == "cpu" else None
    if chunk_size is not None and (isinstance(chunk_size, bool)
                                   or not isinstance(chunk_size, (int, np.integer))
                                   or chunk_size < 1):
        raise ParameterError(f"fit_batch: chunk_size must be a positive integer, None or 'auto', "
                             f"got {chunk_size!r}")
    per_device = 1
    if chunk_size is not None and count > n_devices * chunk_size:
        per_device = -(-count // (n_devices * int(chunk_size)))
    return -(-count // (n_devices * per_device)), per_device


def _chunk_size(chunk_size, count):
    """Members per chunk on one device (0: one vmap over the whole batch)."""
    size, chunks = _pieces(chunk_size, count)
    return size if chunks > 1 else 0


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


def _batch_size(leaves, mask):
    """The one batch size of ``leaves`` (``(argument index, leaf, axis)``, axis None for a leaf
    shared by all members) and ``mask``; a DataError names what disagrees."""
    counts = set()
    for i, leaf, ax in leaves:
        if ax is None:
            continue
        shape = np.shape(leaf)
        if not -len(shape) <= ax < len(shape):
            raise DataError(f"fit_batch: argument {i} has shape {shape}, no batch axis "
                            f"{ax} (pass in_axes=None for an argument shared by all)")
        counts.add(int(shape[ax]))
    if mask is not None:
        counts.add(int(np.shape(mask)[0]))
    if len(counts) != 1:
        raise DataError("fit_batch: the batched arguments disagree on the batch size: "
                        f"{sorted(counts)}" if counts else "fit_batch: no batched argument")
    return counts.pop()


def _batch_first(x, ax, pad, xp=jnp):
    """``x`` with its batch axis ``ax`` first, padded by ``pad`` copies of the last member."""
    x = xp.moveaxis(xp.asarray(x), ax, 0)
    return xp.concatenate([x, xp.repeat(x[-1:], pad, axis=0)]) if pad else x


def _mesh(devices):
    """The one-axis mesh that ``devices`` names, or None to run on the default device."""
    if devices is None:
        chosen = jax.devices()
    elif isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        available = jax.devices()
        if not 1 <= devices <= len(available):
            raise ParameterError(f"fit_batch: devices={devices}, but there are "
                                 f"{len(available)} {jax.default_backend()} device(s)")
        chosen = available[:devices]
    elif isinstance(devices, Sequence) and not isinstance(devices, str):
        chosen = list(devices)
        if not chosen or not all(isinstance(d, jax.Device) for d in chosen):
            raise ParameterError("fit_batch: devices must be None, a device count or a "
                                 f"non-empty sequence of jax.Device, got {devices!r}")
        if len(set(chosen)) != len(chosen) or len({d.platform for d in chosen}) != 1:
            raise ParameterError("fit_batch: devices must be distinct and of one platform, "
                                 f"got {chosen}")
    else:
        raise ParameterError("fit_batch: devices must be None, a device count or a sequence of "
                             f"jax.Device, got {devices!r}")
    if len(chosen) == 1 and chosen[0] == jax.devices()[0]:
        return None
    return Mesh(np.array(chosen), (BATCH_AXIS,))


def fit_batch(residuals, params, args_batched, *, in_axes=0, mask=None, chunk_size="auto",
              devices=None, **options) -> FitResult:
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

    ``devices``: where the batch runs. ``None`` (default): every device of the default backend
    (``jax.devices()``); an int ``k``: the first ``k`` of them; or a sequence of ``jax.Device``.
    On one device (a plain CPU) the batch runs there as described above. On several, the batch
    axis is sharded over them (a ``NamedSharding`` on a one-axis ``Mesh`` named
    :data:`BATCH_AXIS`) and each device fits its own shard with its own LM loops
    (``jax.shard_map``: no communication between devices while they fit), in one compiled
    program. The batch is cut into ``n_devices * k`` equal pieces, ``k`` per device, the fewest
    that keep a piece within ``chunk_size`` (the last pieces padded with copies of the last
    member); a device fits its pieces one after the other, each as one vmap. A member's result
    depends only on the size of its piece and its place in it, so it is bit for bit the result
    of a one-device run that cuts the batch into the same pieces: ``devices=1,
    chunk_size=size`` with ``size = ceil(count / (n_devices * k))``; that is the default
    one-device run itself whenever its ``ceil(count / chunk_size)`` chunks divide evenly over
    the devices (10,000 profiles in chunks of 500 on 1, 2, 4 or 5 devices). Other piece sizes
    agree to the solver's tolerance, as chunks do. The returned arrays are sharded over the
    batch axis of the devices used, or replicated over them where the batch size is not a
    multiple of their number (a ``NamedSharding`` has equal shards).

    Several hosts: call ``jax.distributed.initialize()`` in every process first; then
    ``jax.devices()`` lists the devices of all processes, and every process calls ``fit_batch``
    with the same whole batch (NumPy arrays) and the same ``devices``; each places and fits only
    the shards of its own devices. The result is a global array: read a process's own members
    from ``x.addressable_shards``, or gather every member into every process (NumPy arrays)
    with ``jax.experimental.multihost_utils.process_allgather(result, tiled=True)``.
    """
    check_call(residuals, **fit_options(options))
    _, args, layout, opts, x0 = prepare(params, args_batched, **fit_options(options))
    mesh = _mesh(devices)
    if mesh is not None:
        return _fit_sharded(residuals, layout, opts, x0, args, in_axes, mask, chunk_size, mesh)
    if mask is not None:
        mask = jnp.asarray(mask, bool)
    axes = _axes_per_arg(args, in_axes)
    size = 0
    if axes is not None:
        count = _batch_size([(i, leaf, ax) for i, (a, ax) in enumerate(zip(args, axes))
                             for leaf in (jax.tree.leaves(a) if ax is not None else ())], mask)
        size = _chunk_size(chunk_size, count)
    else:
        _chunk_size(chunk_size, 0)  # still reject a malformed chunk_size

    if not size:
        def solve(a, m):
            return _core(residuals, layout, opts, x0, a, m)

        ax = in_axes if axes is None else axes
        if mask is None:
            return jax.vmap(lambda a: solve(a, None), in_axes=(ax,))(args)
        return jax.vmap(solve, in_axes=(ax, 0))(args, mask)
    leaves, treedef = jax.tree.flatten(args)
    leaf_axes = jax.api_util.flatten_axes("fit_batch in_axes", treedef, axes)
    arrays, static, batched = _split_static(leaves, leaf_axes)
    chunks = -(-count // size)
    program = _program(residuals, layout, opts, treedef, static, batched, size, chunks, count,
                       chunks * size - count, mask is not None, None)
    return program(x0, arrays, mask)


def _split_static(leaves, axes):
    """The array leaves (traced), the other leaves (static, None at an array's place) and the
    batch axis of each array leaf (None: shared by all members)."""
    arrays, static, batched = [], [], []
    for leaf, ax in zip(leaves, axes):
        if is_array(leaf) or ax is not None:
            arrays.append(leaf)
            static.append(None)
            batched.append(ax)
        else:
            static.append(leaf)
    return arrays, tuple(static), tuple(batched)


def _fit_sharded(residuals, layout, opts, x0, args, in_axes, mask, chunk_size, mesh):
    """``fit_batch`` over the devices of ``mesh``: see its docstring."""
    if not isinstance(in_axes, (tuple, list)):
        in_axes = (in_axes,) * len(args)
    if len(in_axes) != len(args):
        raise ParameterError(f"fit_batch: in_axes has {len(in_axes)} entries for {len(args)} args")
    leaves, treedef = jax.tree.flatten(args)
    leaf_axes = jax.api_util.flatten_axes("fit_batch in_axes", treedef, tuple(in_axes))
    arg_of = [i for i, a in enumerate(args) for _ in jax.tree.leaves(a)]
    count = _batch_size(list(zip(arg_of, leaves, leaf_axes)), mask)
    if count == 0:
        raise DataError("fit_batch: the batch is empty")
    n_devices = mesh.devices.size
    size, per_device = _pieces(chunk_size, count, n_devices, mesh.devices.flat[0].platform)
    pad = n_devices * per_device * size - count
    arrays, static, batched = _split_static(leaves, leaf_axes)
    spread = NamedSharding(mesh, PartitionSpec(BATCH_AXIS))
    whole = NamedSharding(mesh, PartitionSpec())
    arrays = [_place(x, whole) if ax is None else _place(_batch_first(x, ax, pad, _xp(x)), spread)
              for x, ax in zip(arrays, batched)]
    if mask is not None:
        mask = _place(_batch_first(_xp(mask).asarray(mask, bool), 0, pad, _xp(mask)), spread)
    program = _program(residuals, layout, opts, treedef, static,
                       tuple(None if ax is None else 0 for ax in batched), size, per_device,
                       count, 0, mask is not None, mesh)
    return program(_place(x0, whole), arrays, mask)


def _xp(x):
    """jnp for JAX arrays (kept on their devices, traced under jit), NumPy for host data."""
    return jnp if isinstance(x, jax.Array) else np


def _place(x, sharding):
    """``x`` laid out as ``sharding``: a NumPy array by each process for its own devices (so
    several hosts each place their shards of the same whole batch); a JAX array moved there;
    under a trace (``fit_batch`` inside ``jax.jit``) left to the program's sharding."""
    if isinstance(x, jax.core.Tracer):
        return x
    if isinstance(x, jax.Array):
        return jax.device_put(x, sharding)
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


@functools.lru_cache(maxsize=64)
def _program(residuals, layout, opts, treedef, static, batched, size, chunks, count, pad, masked,
             mesh):
    """The jitted batch fit for one set of static inputs: ``f(x0, arrays, mask)``.

    ``arrays`` are the array leaves of ``args`` (batch axes ``batched``, None where shared),
    ``pad`` the members the program appends (copies of the last) to make ``chunks`` whole
    pieces of ``size`` (per device); the result holds the first ``count`` members. With a
    ``mesh`` the batched inputs arrive padded and sharded over it, and each device fits its
    shard (``shard_map``)."""
    spread = PartitionSpec(BATCH_AXIS)

    def local(x0, arrays, mask):
        def solve(arrays, m):
            leaves = iter(arrays)
            args = jax.tree.unflatten(treedef, [next(leaves) if s is None else s for s in static])
            return _core(residuals, layout, opts, x0, args, m)

        def one_chunk(xs):
            b, m = xs
            full = [x if ax is None else c for x, c, ax in zip(arrays, b, batched)]
            axes = ([None if ax is None else 0 for ax in batched], None if m is None else 0)
            return jax.vmap(solve, in_axes=axes)(full, m)

        split = [None if ax is None else x.reshape(chunks, size, *x.shape[1:])
                 for x, ax in zip(arrays, batched)]
        mask_chunks = None if mask is None else mask.reshape(chunks, size, *mask.shape[1:])
        if chunks == 1:
            return one_chunk((arrays, mask))
        out = jax.lax.map(one_chunk, (split, mask_chunks))
        return jax.tree.map(lambda y: y.reshape(chunks * size, *y.shape[2:]), out)

    if mesh is not None:
        specs = [PartitionSpec() if ax is None else spread for ax in batched]
        local = jax.shard_map(local, mesh=mesh, out_specs=spread, check_vma=False,
                              in_specs=(PartitionSpec(), specs, spread if masked else None))

    def run(x0, arrays, mask):
        arrays = [x if ax is None else _batch_first(x, ax, pad) for x, ax in zip(arrays, batched)]
        mask = None if mask is None else _batch_first(mask, 0, pad)
        out = local(x0, arrays, mask)
        return jax.tree.map(lambda y: y[:count], out)

    if mesh is None:
        return jax.jit(run)
    n_devices = mesh.devices.size
    return jax.jit(run, out_shardings=NamedSharding(
        mesh, spread if count % n_devices == 0 else PartitionSpec()))


def _bucket(n: int) -> int:
    return 1 << max(int(n) - 1, 0).bit_length()


def fit_ragged(residuals, params, profiles, **options) -> FitResult:
    """Fit profiles of different lengths, padded to one power-of-two length with a mask.

    ``profiles`` is a sequence of tuples of 1-D arrays (e.g. ``(n, v, sigma)``), all arrays of one
    profile of the same length. Each array is padded by repeating its last element to the bucket
    length ``2**ceil(log2(max length))``, so a new length compiles again only when it changes
    bucket; padded residuals are zeroed and not counted as data (``dof`` is per profile).
    ``options`` are those of :func:`fit_batch` (``chunk_size``, ``devices``, solver options).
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
