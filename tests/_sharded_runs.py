"""Batch fits for tests/test_sharding.py, run in a subprocess (the device count of a JAX process is
fixed when JAX starts: ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` gives 4 CPU devices).

    python -m tests._sharded_runs OUT.npz one        # references, on the one default CPU device
    python -m tests._sharded_runs OUT.npz sharded    # the same batches sharded over 4 devices
    python -m tests._sharded_runs OUT.npz process I PORT   # process I of 2 (jax.distributed)

Every leaf of every FitResult is saved as ``<case>/<leaf path>``, and the layout of each result
(``<case>:sharding``: spec, device ids, shard indices) as a JSON string.
"""

from __future__ import annotations

import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

N_LAYERS = 40
TRUTH = {"log_v0": 0.0, "lam": 10.0, "lam_star": 1.5}


def _residuals(fidelity):
    def residuals(values, n, v, v_err):
        from granjax import couette

        prof = couette.profile(n, lam=values["lam"], lam_star=values["lam_star"],
                               log_v0=values["log_v0"], fidelity=fidelity, n_layers=N_LAYERS)
        return (jnp.exp(prof.log_v) - v) / v_err

    return residuals


SYMMETRIC, ONE_SIDED = _residuals("symmetric"), _residuals("one_sided")


def params():
    from granjax.fit import Param

    return {"log_v0": Param(0.2), "lam": Param(6.0, min=0.05), "lam_star": Param(1.0, min=0.05)}


def batch(count, fidelity, seed):
    """``count`` noisy copies (3 % errors) of one Couette profile: (n, v, v_err)."""
    from granjax import couette

    n = np.arange(N_LAYERS)
    v = np.exp(np.asarray(couette.profile(n, fidelity=fidelity, **TRUTH).log_v))
    err = 0.03 * v + 1e-5
    data = v + err * np.random.default_rng(seed).normal(size=(count, N_LAYERS))
    return np.tile(n, (count, 1)), data, np.tile(err, (count, 1))


SYM64 = dict(model="symmetric", count=64, seed=1)
OS61 = dict(model="one_sided", count=61, seed=2)

#: case -> (batch, fit_batch keywords); "devices" here: None, an int, or a list of device indices
ONE = {
    "sym64": (SYM64, dict(chunk_size=16)),
    "os61": (OS61, dict(chunk_size=16)),
}
SHARDED = {
    "sym64": (SYM64, dict(chunk_size=16)),  # 4 devices, one piece of 16 each
    "sym64_sub": (SYM64, dict(chunk_size=16, devices=[2, 3])),  # 2 of 4, two pieces each
    "os61": (OS61, dict(chunk_size=16, devices=4)),  # 3 padded members, a replicated result
    # chunk_size "auto", traced inside jax.jit: pieces of ceil(61 / 4) = 16 again
    "os61_jit": (OS61, dict(jit=True)),
}
PROCESS = {"sym64": (SYM64, dict(chunk_size=16))}


def run(case, kw):
    from granjax.fit import fit_batch

    spec, kw = dict(case), dict(kw)
    residuals = SYMMETRIC if spec["model"] == "symmetric" else ONE_SIDED
    args = batch(spec["count"], spec["model"], spec["seed"])
    if isinstance(kw.get("devices"), list):
        kw["devices"] = [jax.devices()[i] for i in kw["devices"]]
    if kw.pop("jit", False):
        return jax.jit(lambda *a: fit_batch(residuals, params(), a, **kw))(*args)
    return fit_batch(residuals, params(), args, **kw)


def layout(x):
    """The sharding of one result array, and which members each local device holds."""
    return {"type": type(x.sharding).__name__,
            "spec": [str(a) for a in getattr(x.sharding, "spec", ())],
            "devices": sorted(d.id for d in x.sharding.device_set),
            "shards": [[s.device.id, s.index[0].start or 0,
                        x.shape[0] if s.index[0].stop is None else s.index[0].stop]
                       for s in x.addressable_shards]}


def local_members(x):
    """The members this process holds, in batch order (all of them where it holds them all)."""
    pieces = {}
    for s in x.addressable_shards:
        pieces[s.index[0].start or 0] = np.asarray(s.data)
    return np.concatenate([pieces[k] for k in sorted(pieces)])


def main(argv) -> int:
    out, mode = argv[0], argv[1]
    if mode == "process":
        jax.distributed.initialize(coordinator_address=f"127.0.0.1:{argv[3]}", num_processes=2,
                                   process_id=int(argv[2]))
    import granjax  # noqa: F401  (x64, after jax.distributed.initialize)

    cases = {"one": ONE, "sharded": SHARDED, "process": PROCESS}[mode]
    saved = {"devices": np.asarray([d.id for d in jax.devices()])}
    for name, (case, kw) in cases.items():
        result = run(case, kw)
        for path, leaf in jax.tree_util.tree_leaves_with_path(result):
            saved[f"{name}/{jax.tree_util.keystr(path)}"] = local_members(leaf)
        saved[f"{name}:sharding"] = np.asarray(json.dumps(layout(result.values["lam"])))
        saved[f"{name}:batch_shape"] = np.asarray(result.batch_shape)
        if mode == "process":  # every member, gathered into this process as fit_batch says
            from jax.experimental.multihost_utils import process_allgather

            whole = process_allgather(result, tiled=True)
            for path, leaf in jax.tree_util.tree_leaves_with_path(whole):
                saved[f"{name}_gathered/{jax.tree_util.keystr(path)}"] = np.asarray(leaf)
    np.savez(out, **saved)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
