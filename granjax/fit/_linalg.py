"""Small dense linear algebra for the fit engine: LAPACK for one fit, plain ``jnp`` under vmap.

A fit has few parameters (p <= ~20) and many residuals. The LM step and the covariance need a
QR factorisation of an ``n x p`` Jacobian and the SVD of a ``p x p`` triangle.

- **One fit** (no ``vmap``): one LAPACK call each (``geqrf``, ``gesdd``). On a CPU a call costs a
  few microseconds, where the same factorisation written as vector operations runs as dozens of
  small XLA kernels (benchmarks/DESIGN.md, "Factorisations").
- **Under ``vmap``** (``fit_batch``, profile likelihood, multi-start): Householder reflections (a
  static loop over the ``p`` columns) and a one-sided Jacobi SVD, ordinary vector operations, so
  the whole batch is factorised at once instead of one LAPACK call per member, and no call into
  the intra-op thread pool is made. The latter matters: jaxlib's batched LAPACK kernels
  (``svd``, ``gesdd`` via ``lstsq``) split their batch over that pool and wait for it, and two of
  them running concurrently inside a vmapped ``while_loop`` on a 2-thread pool deadlock (observed
  with jaxlib 0.10.2 on a 2-core CPU: both pool threads wait in ``jax::ParallelBatchMap``, the
  process sits at 0 % CPU forever).

The switch is ``jax.custom_batching.custom_vmap``: the plain rule calls LAPACK, the batching rule
the vectorised version. Neither is differentiated (the fit engine never differentiates through
its own solver).

Accuracy: Householder QR is backward stable (the same algorithm as LAPACK ``geqrf``) and the
one-sided (Hestenes) Jacobi SVD computes singular values to high relative accuracy, so the NIST
StRD tests hold at the same digits on either path (both are tested against NumPy).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

_JACOBI_SWEEPS = 30  # a bound only: sweeps stop once none rotates (3-6 for p <= 20 in float64)


def qr_r(a, b=None):
    r"""QR of ``a`` (n x p, n >= p): returns ``R`` (p x p, upper triangular) and, if ``b`` (n,)
    or (n, k) is given, the first p rows of :math:`Q^T b`.

    ``b`` rides along as extra columns of ``a``, so Q is never formed: the first p rows of the
    triangular factor of ``[a, b]`` are ``[R, Q^T b]``. A zero column gives a zero diagonal entry.
    """
    n, p = a.shape
    vec = b is not None and b.ndim == 1
    work = a if b is None else jnp.concatenate([a, b[:, None] if vec else b], axis=1)
    top = _qr_top(p)(work)
    r = jnp.triu(top[:, :p])
    if b is None:
        return r
    qtb = top[:, p:]
    return r, (qtb[:, 0] if vec else qtb)


def _householder_top(work, p):
    """The first ``p`` rows of the triangular factor of ``work`` after Householder reflections
    of its first ``p`` columns (the later columns ride along)."""
    n = work.shape[0]
    rows = jnp.arange(n)
    tiny = jnp.finfo(work.dtype).tiny
    for k in range(p):
        col = jnp.where(rows >= k, work[:, k], 0.0)
        norm = jnp.sqrt(jnp.sum(jnp.square(col)))
        akk = work[k, k]
        alpha = -jnp.where(akk >= 0, 1.0, -1.0) * norm
        v = col.at[k].add(-alpha)
        vv = jnp.sum(jnp.square(v))
        beta = jnp.where(vv > tiny, 2.0 / jnp.where(vv > tiny, vv, 1.0), 0.0)
        work = work - (beta * v)[:, None] * (v @ work)[None, :]
    return work[:p]


@functools.lru_cache(maxsize=None)
def _qr_top(p):
    """``work -> first p rows of R``: LAPACK ``geqrf`` for one matrix, Householder under vmap."""

    @jax.custom_batching.custom_vmap
    def top(work):
        return jnp.linalg.qr(work, mode="r")[:p]

    @top.def_vmap
    def _batched(axis_size, in_batched, work):
        return jax.vmap(functools.partial(_householder_top, p=p))(work), True

    return top


def solve_upper(r, y):
    """Back substitution ``R x = y`` for upper-triangular ``R`` (p x p); a zero (or
    rounding-level) pivot gives the component 0 (the basic solution of a singular system)."""
    p = r.shape[0]
    scale = jnp.max(jnp.abs(jnp.diag(r)))
    small = jnp.finfo(r.dtype).eps * p * scale
    x = jnp.zeros_like(y)
    for i in reversed(range(p)):
        piv = r[i, i]
        ok = jnp.abs(piv) > small
        xi = (y[i] - r[i, i + 1:] @ x[i + 1:]) / jnp.where(ok, piv, 1.0)
        x = x.at[i].set(jnp.where(ok, xi, 0.0))
    return x


def damped_step(r, qtr, lam, d):
    r"""The LM step :math:`h = \arg\min |J h + r|^2 + \lambda |D h|^2` from ``J = QR``:
    the same minimum as :math:`|R h + Q^T r|^2 + \lambda |D h|^2`, solved by a QR of the
    ``2p x p`` matrix :math:`[R; \sqrt{\lambda} D]` (MINPACK's approach, no normal equations)."""
    p = r.shape[0]
    aug = jnp.concatenate([r, jnp.diag(jnp.sqrt(lam) * d)], axis=0)
    rhs = -jnp.concatenate([qtr, jnp.zeros(p, qtr.dtype)])
    r2, y = qr_r(aug, rhs)
    return solve_upper(r2, y)


def _rotate(u, v, i, j):
    """One Jacobi rotation making columns i and j of ``u`` orthogonal (applied to ``v`` too);
    also returns whether the pair was not yet orthogonal to rounding (else it is left as is)."""
    ui, uj = u[:, i], u[:, j]
    alpha, beta, gamma = ui @ ui, uj @ uj, ui @ uj
    tiny = jnp.finfo(u.dtype).tiny
    live = jnp.abs(gamma) > jnp.finfo(u.dtype).eps * jnp.sqrt(alpha * beta) + tiny
    zeta = (beta - alpha) / (2.0 * jnp.where(live, gamma, 1.0))
    t = jnp.where(zeta >= 0, 1.0, -1.0) / (jnp.abs(zeta) + jnp.sqrt(1.0 + zeta * zeta))
    t = jnp.where(live, t, 0.0)
    c = 1.0 / jnp.sqrt(1.0 + t * t)
    s = c * t

    def apply(m):
        mi, mj = m[:, i], m[:, j]
        return m.at[:, i].set(c * mi - s * mj).at[:, j].set(s * mi + c * mj)

    return apply(u), apply(v), live


@jax.custom_batching.custom_vmap
def svd_small(a):
    r"""SVD of a small square matrix: returns ``(s, vt)`` with the singular values in decreasing
    order and :math:`A = U \operatorname{diag}(s) V^T`. LAPACK ``gesdd`` for one matrix,
    :func:`jacobi_svd` under vmap."""
    _, s, vt = jnp.linalg.svd(a)
    return s, vt


@svd_small.def_vmap
def _svd_small_batched(axis_size, in_batched, a):
    return jax.vmap(jacobi_svd)(a), (True, True)


def jacobi_svd(a):
    r"""SVD of a small square matrix by one-sided (Hestenes) Jacobi: returns ``(s, vt)`` with the
    singular values in decreasing order and :math:`A = U \operatorname{diag}(s) V^T`.

    Columns of :math:`U\Sigma = A V` are orthogonalised pairwise by plane rotations, in cyclic
    sweeps until a sweep rotates no pair (a ``while_loop``; a sweep that rotates nothing changes
    nothing, so stopping there is exact); the singular values are the column norms.
    """
    p = a.shape[1]
    v0 = jnp.eye(p, dtype=a.dtype)
    pairs = [(i, j) for i in range(p) for j in range(i + 1, p)]
    if not pairs:
        return jnp.sqrt(jnp.sum(jnp.square(a), axis=0)), v0

    def sweep(c):
        u, v, n, _ = c
        rotated = jnp.asarray(False)
        for i, j in pairs:
            u, v, live = _rotate(u, v, i, j)
            rotated = rotated | live
        return u, v, n + 1, rotated

    u, v, _, _ = jax.lax.while_loop(lambda c: c[3] & (c[2] < _JACOBI_SWEEPS), sweep,
                                    (a, v0, jnp.asarray(0), jnp.asarray(True)))
    s = jnp.sqrt(jnp.sum(jnp.square(u), axis=0))
    order = jnp.argsort(-s)
    return s[order], v[:, order].T
