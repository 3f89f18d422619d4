"""A batch scene fitted by ``granjax.fit_scene`` in a subprocess, for tests/test_sharding.py:

    python -m tests._scene_sharded OUT.npz     # with XLA_FLAGS=--xla_force_host_platform_device_count=4 or not

The scene layer's chunk sizes are made small (8 and 16 members) so that 40 profiles make three
chunks, fitted by three devices at once where there are several. Saves every numeric column of
the result's profiles table, and ``sharded``: how many sharded programs the driver built.
"""

from __future__ import annotations

import sys

import numpy as np
import pandas as pd


def table(count=40, n=16, seed=5):
    from granjax import couette

    rng = np.random.default_rng(seed)
    frames = []
    for k in range(count):
        lam, lam_star = float(rng.uniform(1.5, 6.0)), float(rng.uniform(0.5, 3.0))
        nn = np.arange(n)
        v = np.exp(np.asarray(couette.profile(nn, lam=lam, lam_star=lam_star, fidelity="one_sided").log_v))
        err = 0.02 * v + 1e-4
        frames.append(pd.DataFrame({"profile_id": f"p{k:02d}", "n": nn, "v": v + err * rng.normal(size=n),
                                    "v_err": err}))
    return pd.concat(frames, ignore_index=True)


def main(out):
    import jax

    import granjax
    from granjax.scene import _driver

    _driver.SMALL_CHUNK, _driver.CHUNK = 8, 16
    scene = {"scene": "couette", "fidelity": "one_sided", "data": {"velocity": {}}}
    res = granjax.fit_scene(scene, data={"velocity": table()}, progress=False)
    prof = res.profiles
    cols = {c: np.asarray(prof[c], float) for c in prof.names
            if np.asarray(prof[c]).dtype.kind in "fiub"}
    np.savez(out, devices=len(jax.devices()), sharded=len(_driver._SHARDED),
             status=np.asarray(prof["status"]).astype(str), **cols)


if __name__ == "__main__":
    main(sys.argv[1])
