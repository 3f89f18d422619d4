r"""Exact derivatives of a fit's outputs: implicit differentiation at the optimum.

The solver (a ``lax.while_loop``) is never differentiated: ``_fit`` runs it on
``stop_gradient``-ed inputs and hands its end point to :func:`at_optimum`, an identity (the primal
program is unchanged: a ``jax.custom_jvp`` rule is traced only when something differentiates)
whose JVP rule puts back the dependence on the data.

Write :math:`x` for the varying parameters in user coordinates, :math:`z` for the fixed ones,
:math:`a` for the array leaves of ``args`` and :math:`e(x, z, a)` for the residuals the solver
minimises (the robust ones where ``loss`` is not linear), so the cost is
:math:`C = \tfrac12 \sum_i e_i^2`. At the optimum :math:`x^*` the gradient vanishes,

.. math:: g(x^*, z, a) = J_e^T e = 0, \qquad J_e = \partial e / \partial x,

and the implicit function theorem gives the tangent of :math:`x^*` along :math:`(\dot z, \dot a)`:

.. math:: H \dot x^* = -\left(\partial_z g\,\dot z + \partial_a g\,\dot a\right), \qquad
          H = \partial_x g = J_e^T J_e + \sum_i e_i \nabla^2_x e_i

(the full Hessian of :math:`C`, not its Gauss-Newton part; likewise
:math:`\partial_z g = J_e^T \partial_z e + \sum_i e_i \partial_z \nabla_x e_i`). A parameter
held at a bound (``stderr_reason`` "at bound") satisfies the KKT condition, not
:math:`g_k = 0`: its tangent is 0 and it drops out of :math:`H` (the others' tangents are
conditional on it). The raw residuals :math:`r` and the Jacobian :math:`J_e` at the optimum then
get their full tangents, :math:`\dot r = \partial_{(x,z)} r\,(\dot x^*, \dot z) +
\partial_a r\,\dot a` and :math:`\dot J_e = \partial_{(x,z)} J_e\,(\dot x^*, \dot z) +
\partial_a J_e\,\dot a`, so ``chi2`` (envelope theorem), ``residual`` and, through the
covariance's own rule, ``covariance`` and ``stderr`` are differentiable.

Every derivative in the parameters (:math:`J`, :math:`\partial_{(x,z)} J_e`, hence :math:`H`) is
taken in forward mode at the primal point and enters the tangents as a constant matrix; only
:math:`\partial_a` acts on a tangent. So reverse mode (``jax.grad``, ``jax.jacrev``) needs the
model to be reverse-differentiable in ``args`` only, not in the parameters: a model with a
``while_loop`` in its parameters (the symmetric Couette closure) still gets exact gradients with
respect to the data and to fixed parameters.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ._linalg import qr_r, solve_upper
from ._losses import robust_residuals

__all__ = ["Optimum", "at_optimum", "twice", "value_and_jac"]


@dataclasses.dataclass(frozen=True, eq=False)
class Optimum:
    """The static description of a fit that :func:`at_optimum`'s rule needs.

    ``model(x_all, dynamic, mask)``: the raw residuals at all parameter values ``x_all``;
    ``free``: indices of the varying parameters in ``x_all``; ``held(x, resid, jac, mask)``:
    which varying parameters are held at a bound (the covariance's criterion)."""

    model: Callable
    free: tuple[int, ...]
    loss: str
    f_scale: float
    held: Callable


def value_and_jac(pair_fn, u):
    """``(a, J_b)`` for ``pair_fn(u) = (a, b)`` in one forward-mode pass: ``jax.jacfwd``'s own
    construction (a vmapped JVP over the unit basis) keeping the primal ``a`` and the Jacobian of
    ``b`` only (the tangents of ``a`` are never used and are not computed). ``a`` and ``b`` may be
    pytrees (each Jacobian with the derivative axis last)."""
    basis = jnp.eye(u.shape[0], dtype=u.dtype)

    def one(t):
        (a, _), (_, db) = jax.jvp(pair_fn, (u,), (t,))
        return a, db

    return jax.vmap(one, out_axes=(None, -1))(basis)


def twice(r):
    return r, r


def _inverse(h):
    """Inverse of a small symmetric matrix, equilibrated first (``D^-1 H D^-1`` with
    ``D = sqrt|diag H|``: parameters of very different magnitudes, as in NIST Thurber, leave the
    raw Hessian far worse conditioned than the scaled one), then by QR (``_linalg``: LAPACK for
    one, Householder under ``vmap``, where a batched LAPACK call is avoided); a rounding-level
    pivot gives 0."""
    d = jnp.sqrt(jnp.abs(jnp.diag(h)))
    d = jnp.where(d > 0, d, 1.0)
    r, qt = qr_r(h / jnp.outer(d, d), jnp.eye(h.shape[0], dtype=h.dtype))
    return solve_upper(r, qt) / jnp.outer(d, d)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def at_optimum(problem: Optimum, x, resid, jac, x0_all, dynamic, mask):
    """The solver's ``(x, resid, jac)`` unchanged; differentiated, the implicit-function tangents
    with respect to ``x0_all`` (its fixed entries), ``dynamic`` (the array leaves of ``args``)."""
    del problem, x0_all, dynamic, mask
    return x, resid, jac


@at_optimum.defjvp
def _at_optimum_jvp(problem, primals, tangents):
    x, resid, jac, x0_all, dynamic, mask = primals
    _, _, _, dz, ddynamic, _ = tangents
    free = np.asarray(problem.free)
    fixed = np.ones(x0_all.shape[0], bool)
    fixed[free] = False
    x_all = x0_all.at[free].set(x)
    dz = jnp.where(fixed, dz, 0.0)  # the free entries of x0_all are start values: no effect

    def residuals(v, d):
        r = problem.model(v, d, mask)
        return r, robust_residuals(r, problem.loss, problem.f_scale)

    def jacobians(d):
        """``(r, e)`` and their Jacobians in all parameters (n x P) at ``x_all``."""
        return value_and_jac(lambda v: twice(residuals(v, d)), x_all)

    def jac_e_free(v):
        return value_and_jac(lambda w: twice(residuals(w, dynamic)[1]), v)[1][:, free]

    # every derivative in the parameters by forward mode at the primal point (constants below)
    ((_, e), (jac_r, jac_e)), ((dr_a, de_a), (_, djac_a)) = jax.jvp(
        jacobians, (dynamic,), (ddynamic,))
    _, t = value_and_jac(lambda v: twice(jac_e_free(v)), x_all)  # d J_e / d x_all: (n, p, P)
    je = jac_e[:, free]
    djac_a = djac_a[:, free]
    curvature = jnp.einsum("i,ijk->jk", e, t)
    hess = je.T @ je + curvature[:, free]
    g_z = je.T @ jac_e + curvature  # d g / d x_all (its free columns multiply zeros)
    rhs = g_z @ dz + djac_a.T @ e + je.T @ de_a
    held = problem.held(x, resid, jac, mask)
    both = held[:, None] | held[None, :]
    hess = jnp.where(both, jnp.eye(hess.shape[0], dtype=hess.dtype), hess)
    dx = -_inverse(hess) @ jnp.where(held, 0.0, rhs)
    dx_all = dz.at[free].set(dx, unique_indices=True)
    return (x, resid, jac), (dx, jac_r @ dx_all + dr_a, t @ dx_all + djac_a)
