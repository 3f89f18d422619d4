"""A batch of coupled Couette fits never hangs (issue 39).

The coupled closure solves a tridiagonal Newton system per layer grid. It used to call
``jax.lax.linalg.tridiagonal_solve``, which XLA:CPU runs as a LAPACK custom call
(``lapack_dgtsv_ffi``); batched coupled fits run from two threads at once then hung inside it,
both compute threads waiting on each other. The solve is now plain arithmetic in two scans
(``couette._gtsv``, LAPACK's dgtsv algorithm with partial pivoting): no custom call is left in a
coupled program, and a whole batch runs to its end.
"""

import os
import re
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax import couette
from granjax.couette import _gtsv


def _dense(dl, d, du):
    return np.diag(d) + np.diag(du[:-1], 1) + np.diag(dl[1:], -1)


@pytest.mark.parametrize("m", [1, 2, 3, 7, 40])
def test_gtsv_matches_a_dense_solve_with_and_without_pivoting(m):
    rng = np.random.default_rng(m)
    solve = jax.jit(_gtsv)
    for k in range(20):
        dl, d, du, b = (rng.standard_normal(m) for _ in range(4))
        if k % 2:
            d = d * 1e-4  # small diagonal: only row interchanges keep the elimination stable
        x = np.asarray(solve(*map(jnp.asarray, (dl, d, du, b))))
        ref = np.linalg.solve(_dense(dl, d, du), b)
        cond = np.linalg.cond(_dense(dl, d, du))
        assert np.allclose(x, ref, rtol=0, atol=1e-13 * cond * np.abs(ref).max())


def test_gtsv_vmap_and_grad_agree_with_numpy():
    rng = np.random.default_rng(0)
    dl, d, du, b = (jnp.asarray(rng.standard_normal((5, 9))) for _ in range(4))
    x = jax.vmap(_gtsv)(dl, d, du, b)
    for i in range(5):
        ref = np.linalg.solve(_dense(*(np.asarray(a[i]) for a in (dl, d, du))), np.asarray(b[i]))
        np.testing.assert_allclose(x[i], ref, rtol=1e-11)
    # d x / d b = A^-1 (the solve is linear in b): a column of the inverse
    a0 = _dense(*(np.asarray(a[0]) for a in (dl, d, du)))
    jac = jax.jacfwd(lambda bb: _gtsv(dl[0], d[0], du[0], bb))(b[0])
    np.testing.assert_allclose(jac, np.linalg.inv(a0), rtol=1e-10, atol=1e-12)


def test_a_singular_system_gives_a_non_finite_solution():
    z = jnp.zeros(4)
    assert not np.all(np.isfinite(np.asarray(_gtsv(z, z, z, jnp.ones(4)))))


def test_a_coupled_program_holds_no_custom_call():
    def log_v(lam, lam_star):
        return couette.profile(np.arange(25), lam=lam, lam_star=lam_star, fidelity="coupled").log_v

    batched = jax.jit(jax.vmap(jax.jacfwd(log_v, argnums=(0, 1))))
    text = batched.lower(jnp.full(4, 8.0), jnp.full(4, 0.8)).as_text()
    assert re.findall(r"custom_call @(\w+)", text) == []


_BATCH = textwrap.dedent('''
    import sys
    from pathlib import Path
    import numpy as np
    from granjax import couette, fit_scene
    folder = Path(sys.argv[1])
    rng = np.random.default_rng(3)
    rows = ["profile_id,y_mm,u,u_err"]
    for k in range(int(sys.argv[2])):
        lam, lam_star = rng.uniform(3, 15), rng.uniform(0.4, 1.2)
        v = 50 * np.exp(np.asarray(couette.profile(np.arange(25), lam=lam, lam_star=lam_star,
                                                   fidelity="coupled").log_v))
        err = 0.03 * v + 1e-3
        noisy = v + err * rng.standard_normal(25)
        rows += [f"r{k:03d},{2 * i},{float(a)!r},{float(e)!r}" for i, (a, e) in enumerate(zip(noisy, err))]
    (folder / "runs.csv").write_text("\\n".join(rows) + "\\n")
    (folder / "scene.toml").write_text(
        'scene = "couette"\\nfidelity = "coupled"\\n[units]\\nlength = "mm"\\nvelocity = "mm/s"\\n'
        'bead_diameter = 2.0\\n[data.velocity]\\npath = "runs.csv"\\n'
        'columns = { y = "y_mm", v = "u", v_err = "u_err" }\\n')
    fit_scene(folder / "scene.toml", progress=False).write(folder / "out")
''')


@pytest.mark.slow
def test_a_coupled_batch_runs_to_its_end_on_two_threads(tmp_path):
    """A coupled batch in chunks that run two at a time (the CPU's two cores) must finish: the
    guard is a hang detector (the hang was forever), not a speed requirement."""
    proc = subprocess.run([sys.executable, "-c", _BATCH, str(tmp_path), "48"], capture_output=True,
                          text=True, timeout=900, env={**os.environ, "GRANJAX_CACHE_DIR": "off"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    import pandas as pd

    table = pd.read_csv(tmp_path / "out" / "profiles.csv")
    assert len(table) == 48 and (table["fidelity"] == "coupled").all()
    assert table["converged"].all() and np.isfinite(table["lam"]).all()
