"""The fit engine's linear algebra (granjax.fit._linalg) against NumPy/LAPACK on both of its
paths (LAPACK for one matrix, plain jnp under vmap), and the checks that a batched fit compiles
without LAPACK custom calls (the CPU deadlock they caused) while a single fit uses them."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax import couette
from granjax.fit import Param, fit_batch, least_squares
from granjax.fit._linalg import damped_step, qr_r, solve_upper, svd_small

# "lapack": a plain call (one LAPACK call each); "vmap": the vectorised path that a batch takes
# (Householder QR, one-sided Jacobi SVD), run here on a batch of one.
PATHS = ("lapack", "vmap")


def _on(path, fn, *args):
    if path == "lapack":
        return jax.jit(fn)(*args)
    out = jax.jit(jax.vmap(fn))(*(x[None] for x in args))
    return jax.tree.map(lambda x: x[0], out)



def _rng(name="") -> np.random.Generator:
    """A generator per test case (not one shared by the module: the draws would then depend on
    which tests ran before, which differs under pytest-xdist)."""
    return np.random.default_rng([7, *name.encode()])


def _cases():
    rng = _rng()
    a = rng.normal(size=(43, 3))
    scaled = a * np.array([1e-6, 1.0, 1e6])  # badly scaled columns
    ill = np.column_stack([a[:, 0], a[:, 0] + 1e-9 * a[:, 1], a[:, 2]])  # cond ~ 1e9
    zero_col = a.copy()
    zero_col[:, 1] = 0.0
    tall = rng.normal(size=(200, 7))
    return {"random": a, "scaled": scaled, "ill": ill, "zero_col": zero_col, "7 params": tall}


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("name", list(_cases()))
def test_qr_matches_lapack(name, path):
    a = _cases()[name]
    b = _rng(name).normal(size=a.shape[0])
    r, qtb = (np.asarray(x) for x in _on(path, qr_r, jnp.asarray(a), jnp.asarray(b)))
    assert np.allclose(np.tril(r, -1), 0.0)
    # invariants of any QR (backward stability): R^T R = A^T A and R^T Q^T b = A^T b
    ata = a.T @ a
    np.testing.assert_allclose(r.T @ r, ata, atol=1e-13 * np.abs(ata).max())
    np.testing.assert_allclose(r.T @ qtb, a.T @ b,
                               atol=1e-13 * np.linalg.norm(a, 2) * np.linalg.norm(b))
    if name in ("random", "7 params"):  # well conditioned: R itself is unique up to row signs
        q_ref, r_ref = np.linalg.qr(a)
        signs = np.sign(np.diag(r_ref)) * np.sign(np.diag(r))
        np.testing.assert_allclose(r * signs[:, None], r_ref, atol=1e-13 * np.abs(r_ref).max())
        np.testing.assert_allclose(qtb * signs, q_ref.T @ b, atol=1e-12 * np.linalg.norm(b))


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("lam", [0.0, 1e-8, 1e-3, 1.0, 1e6])
def test_damped_step_matches_augmented_lstsq(lam, path):
    a = _cases()["scaled"]
    res = _rng(f"{lam}").normal(size=a.shape[0])
    d = np.linalg.norm(a, axis=0)

    def step(a, res, lam, d):
        r, qtr = qr_r(a, res)
        return damped_step(r, qtr, lam, d)

    h = np.asarray(_on(path, step, jnp.asarray(a), jnp.asarray(res), jnp.asarray(lam),
                       jnp.asarray(d)))
    # the reference solves the same problem in the scaled unknowns z = D h, where the matrix
    # [A D^-1; sqrt(lam) I] has unit columns and is well conditioned (lstsq on the unscaled
    # [A; sqrt(lam) D], cond ~ 1e12 here, is itself only good to ~1e-4 in the small column)
    aug = np.vstack([a / d, np.sqrt(lam) * np.eye(3)])
    z_ref = np.linalg.lstsq(aug, -np.concatenate([res, np.zeros(3)]), rcond=None)[0]
    np.testing.assert_allclose(h * d, z_ref, rtol=1e-9, atol=1e-12 * np.abs(z_ref).max())


def test_solve_upper_singular_gives_basic_solution():
    r = jnp.array([[2.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 4.0]])
    x = np.asarray(solve_upper(r, jnp.array([3.0, 5.0, 8.0])))
    assert np.all(np.isfinite(x)) and x[1] == 0.0
    np.testing.assert_allclose(x, [1.5, 0.0, 2.0])


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("name", list(_cases()))
def test_svd_small_matches_lapack(name, path):
    a = _cases()[name]
    r = qr_r(jnp.asarray(a))
    s, vt = _on(path, svd_small, r)
    s_ref = np.linalg.svd(a, compute_uv=False)
    # singular values to high relative accuracy (Jacobi), the smallest one included
    np.testing.assert_allclose(np.asarray(s), s_ref, rtol=1e-10, atol=1e-14 * s_ref[0])
    v = np.asarray(vt).T
    np.testing.assert_allclose(v.T @ v, np.eye(a.shape[1]), atol=1e-12)
    # A^T A = V S^2 V^T
    ata = a.T @ a
    np.testing.assert_allclose(v @ np.diag(np.asarray(s) ** 2) @ v.T, ata,
                               atol=1e-11 * np.abs(ata).max())


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.slow
def test_float32(path):
    a = np.stack([_cases()["random"] for _ in range(5)]).astype(np.float32)
    b = _rng("float32").normal(size=(5, 43)).astype(np.float32)
    if path == "lapack":
        r, qtb = zip(*(qr_r(jnp.asarray(x), jnp.asarray(y)) for x, y in zip(a, b)))
        r = jnp.stack(r)
        s = jnp.stack([svd_small(x)[0] for x in r])
    else:
        r, qtb = jax.vmap(qr_r)(jnp.asarray(a), jnp.asarray(b))
        s, _ = jax.vmap(svd_small)(r)
    assert r.dtype == jnp.float32 and s.dtype == jnp.float32
    s_ref = np.linalg.svd(a.astype(np.float64), compute_uv=False)
    np.testing.assert_allclose(np.asarray(s), s_ref, rtol=2e-5)


def test_nested_vmap_takes_the_vectorised_path():
    """vmap of vmap (a batch of multi-starts, say) reaches the batching rule at each level."""
    a = np.stack([np.stack([_cases()["random"]] * 2)] * 3)
    r = jax.jit(jax.vmap(jax.vmap(qr_r)))(jnp.asarray(a))
    s, _ = jax.jit(jax.vmap(jax.vmap(svd_small)))(r)
    assert r.shape == (3, 2, 3, 3) and s.shape == (3, 2, 3)
    np.testing.assert_allclose(np.asarray(s[1, 0]), np.linalg.svd(a[1, 0], compute_uv=False),
                               rtol=1e-12)
    hlo = jax.jit(jax.vmap(jax.vmap(qr_r))).lower(jnp.asarray(a)).as_text()
    assert "lapack" not in hlo.lower()


def _residuals(values, n, v, v_err):
    prof = couette.profile(n, lam=values["lam"], lam_star=values["lam_star"],
                           log_v0=values["log_v0"], fidelity="symmetric", n_layers=n.shape[-1])
    return (jnp.exp(prof.log_v) - v) / v_err


def test_batched_fit_has_no_lapack_custom_calls():
    """jaxlib's batched LAPACK kernels (svd/gesdd, used by jnp.linalg.lstsq) split their batch over
    the intra-op thread pool and wait on it; two at once in a vmapped while_loop deadlocked on a
    2-core CPU (jaxlib 0.10.2). The fit engine must not emit them."""
    n = jnp.tile(jnp.arange(20), (4, 1))
    v = jnp.exp(-0.3 * n.astype(float))
    params = {"log_v0": Param(0.0), "lam": Param(5.0, min=0.05), "lam_star": Param(1.0, min=0.05)}
    hlo = jax.jit(lambda a: fit_batch(_residuals, params, a)).lower(
        (n, v, 0.03 * v + 1e-5)).as_text()
    targets = [line for line in hlo.splitlines() if "custom_call" in line]
    assert not [t for t in targets if "lapack" in t.lower()], targets[:3]


def test_single_fit_uses_lapack():
    """The other side of the switch: one fit, not batched, factorises with LAPACK (a few
    microseconds a call on a CPU, where the vectorised QR runs as ~50 small kernels)."""
    n = jnp.arange(20)
    v = jnp.exp(-0.3 * n.astype(float))
    params = {"log_v0": Param(0.0), "lam": Param(5.0, min=0.05), "lam_star": Param(1.0, min=0.05)}
    hlo = jax.jit(lambda a: least_squares(_residuals, params, args=a)).lower(
        (n, v, 0.03 * v + 1e-5)).as_text()
    calls = [line for line in hlo.splitlines() if "custom_call" in line and "lapack" in line.lower()]
    assert any("geqrf" in c for c in calls) and any("gesdd" in c or "gesvd" in c for c in calls), calls[:3]
