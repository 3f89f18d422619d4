"""The fit engine's one jitted core: bounded least squares with covariance, pure jnp.

``least_squares`` checks its inputs in Python (where they are concrete), then calls ``_core``, a
jitted function (as with ``equinox.filter_jit``): its non-array inputs (residual function,
parameter layout, solver options, non-array ``args``) are static, its arrays (start values,
``args``, an optional mask) traced. ``_core`` has bounded steps (a ``lax.while_loop`` with ``max_steps``), so ``jax.vmap`` of it over ``args`` or start values is one
compile; under ``vmap`` members that have converged are frozen by the batched loop's select.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import FitError, GranjaxError, ParameterError
from .._text import safe
from .._status import (
    AT_BOUND,
    FIXED,
    ILL_CONDITIONED,
    NO_DOF,
    NOT_CONVERGED,
    SINGULAR,
    STATUS_CONVERGED,
    STATUS_FAILED,
    STATUS_MAX_STEPS,
    STATUS_NONFINITE,
)
from ._implicit import Optimum, at_optimum, twice, value_and_jac
from ._linalg import damped_step, qr_r, svd_small
from ._losses import check_loss, robust_residuals
from ._params import (
    Layout,
    Param,
    _kind,
    _real_scalar,
    as_dict,
    as_params,
    edges,
    scales,
    start_values,
    to_internal,
    to_user,
)
from ._result import FitResult

__all__ = ["least_squares"]

#: Steps the first run of a Levenberg-Marquardt fit with bounded parameters takes before the
#: retry is tried (``Options.first_run``; see :func:`_lm`).
FIRST_RUN_STEPS = 100

METHODS = ("lm", "adam", "lbfgs")
_DEFAULT_MAX_STEPS = {"lm": 1000, "lbfgs": 2000, "adam": 20000}


@dataclasses.dataclass(frozen=True)
class Options:
    """Static solver options (hashable: part of the jit cache key)."""

    method: str = "lm"
    loss: str = "linear"
    f_scale: float = 1.0
    absolute_sigma: bool = True
    max_steps: int = 1000
    rtol: float | None = None
    atol: float | None = None
    learning_rate: float = 1e-2
    first_run: int | None = FIRST_RUN_STEPS  # lm, bounded parameters: see _lm (None: no pause)

    def tolerances(self, dtype) -> tuple[float, float]:
        """``(rtol, atol)``; defaults follow the working precision."""
        eps = float(jnp.finfo(dtype).eps)
        rtol = self.rtol if self.rtol is not None else max(1e-10, 2 * eps**0.75)
        atol = self.atol if self.atol is not None else max(1e-12, 2 * eps**0.9)
        return rtol, atol


def make_options(*, method, loss, f_scale, absolute_sigma, max_steps, rtol, atol,
                 learning_rate) -> Options:
    if method not in METHODS:
        raise ParameterError(f"method must be one of {METHODS}, got {method!r}")
    check_loss(loss, f_scale)
    max_steps = _DEFAULT_MAX_STEPS[method] if max_steps is None else int(max_steps)
    if max_steps < 1:
        raise ParameterError(f"max_steps must be >= 1, got {max_steps}")
    for name, tol in (("rtol", rtol), ("atol", atol)):
        if tol is not None and not float(tol) >= 0:
            raise ParameterError(f"{name} must be >= 0, got {tol}")
    return Options(method, loss, float(f_scale), bool(absolute_sigma), max_steps,
                   None if rtol is None else float(rtol), None if atol is None else float(atol),
                   float(learning_rate))


def working_dtype(params: dict[str, Param], args):
    """float64 (under x64) unless the data or start values are in a narrower float type."""
    leaves = [p.value for p in params.values()] + jax.tree_util.tree_leaves(args)
    dtypes = frozenset(x.dtype for x in leaves if hasattr(x, "dtype"))
    # keyed on the canonical float too, which follows jax_enable_x64
    return _float_result(dtypes, jax.dtypes.canonicalize_dtype(float))


@functools.lru_cache(maxsize=256)
def _float_result(dtypes, canonical_float):
    return jnp.result_type(float, *(d for d in dtypes if jnp.issubdtype(d, jnp.floating)))


# --------------------------------------------------------------------------------------------
# Minimisers of sum(fn(u)**2) in the internal coordinates. Each returns (u, n_steps, status,
# fallback): ``fallback`` is None, or (u_plain, cost there, whether u differs) where ``u`` was
# snapped onto a bound and is to be kept only if it is no worse (see ``_finish``).


def _cost(r):
    """The least-squares cost ``0.5 * sum(r**2)``."""
    return 0.5 * jnp.sum(jnp.square(r))


def _lm(fn, u0, opts, rtol, atol, edge_fn, first_run=None):
    """Levenberg-Marquardt with Nielsen's damping update; a run that ends degenerate is retried
    once with the other damping, and the better of the two runs (converged first, then lower
    cost) is kept.

    The step solves ``min |J h + r|^2 + lam |D h|^2`` from the QR factorisation ``J = QR`` kept
    with each new Jacobian (``_linalg.damped_step``: the ``2p x p`` system ``[R; sqrt(lam) D]``);
    the residuals and the Jacobian of a trial point come from one forward-mode pass;
    ``D`` is the running maximum of the column norms of ``J`` (MINPACK's scale-invariant choice)
    or, in the retry, a constant (damping in the internal coordinates, scaled by the start
    values). Converged when the scaled gradient (cosine between ``r`` and each column of ``J``)
    is below ``atol`` (parameters that sit on a bound with the cost falling towards it, see
    ``_params.edges``, excepted: the KKT condition), when an accepted step changes ``D u`` by
    less than ``rtol`` relative with a relative decrease of the cost below ``rtol**2``, or when a
    rejected step finds that not even the undamped Gauss-Newton step predicts a decrease beyond
    rounding (that last step is still taken if it lowers the gradient: the "floor" below).
    A rejected step raises ``lam`` to at least ``nu * lam`` and the curvature ``|J h|^2/|D h|^2``
    along the failed step.

    Both runs are phases of one ``while_loop`` (phase 0, the retry phase 1, done 2): a run that
    ends degenerate restarts from ``u0`` in the next pass. So the model is compiled into one loop
    body, not two (XLA:CPU's launch cost grows with the size of the executable, run or not), and
    under ``vmap`` a member retries as soon as its own first run ends.

    ``first_run`` (a number of steps, below ``max_steps``): the first run is paused there if it
    has not ended, and the retry runs; a retry that converges at a cost no higher than the paused
    run's is kept, else the first run resumes where it was paused (phase 3), and at its end it is
    kept as if it had never been paused (where it ended degenerate, the better of it and the
    retry, compared as above). Why: with MINPACK's scaling (the running maximum of the column
    norms) a parameter that runs towards a bound, where the bound's transform flattens its column, stays
    damped as when its column was largest, and the first run crawls towards the bound, where a
    retry damped in the internal coordinates reaches the minimum in tens of steps
    (benchmarks/DESIGN.md, "The first run's pause").
    The result differs from running the first run to its end only where the retry converged
    no higher than the paused run (the first run would have gone on down, to the same minimum or
    another); the 11 bundled scenes gave the same result.json, bit for bit, but for one value
    that was 4e-14 from its bound and is now on it (fits/dem_shear_U0.5's ``a``). Fits without
    bounds (the NIST problems) get no pause (``first_run`` None) and the same results, bit for
    bit, steps included.
    """
    eps = jnp.finfo(u0.dtype).eps
    cost = _cost

    pause = first_run is not None and first_run < opts.max_steps

    def run_ended(run, phase):
        step, flag = run[-2:]
        if not pause:
            return (flag != 0) | (step >= opts.max_steps)
        return (flag != 0) | (step >= jnp.where(phase == 0, first_run, opts.max_steps))

    def pinned(u, r, jac):
        near, ue = edge_fn(u)
        return near & ((jac.T @ r) * (ue - u) <= 0)

    def cosine(u, r, jac):
        """The largest cosine between ``r`` and a column of ``jac`` (pinned columns excepted)."""
        norms = jnp.linalg.norm(jac, axis=0)
        denom = jnp.maximum(norms * jnp.linalg.norm(r), jnp.finfo(r.dtype).tiny)
        active = (norms > 0) & ~pinned(u, r, jac)
        return jnp.max(jnp.where(active, jnp.abs(jac.T @ r) / denom, 0.0))

    def evaluate(u):
        return value_and_jac(lambda v: twice(fn(v)), u)

    def step_(c, identity):
        u, r, jac, rr, qtr, d, lam, nu, f, cos, step, _ = c  # f, cos: cost and cosine at u
        d = jnp.where(identity, d, jnp.maximum(d, jnp.linalg.norm(jac, axis=0)))
        h = damped_step(rr, qtr, lam, d)
        u_new = u + h
        r_new, jac_trial = evaluate(u_new)
        f_new = cost(r_new)
        jh = jac @ h
        predicted = -(r @ jh) - 0.5 * (jh @ jh)  # no cancellation against f
        rho = (f - f_new) / jnp.where(predicted > 0, predicted, 1.0)
        ok = jnp.isfinite(f_new) & (predicted > 0) & (rho > 1e-4)
        rr_new, qtr_new = qr_r(jac_trial, r_new)
        small_step = jnp.linalg.norm(d * h) <= rtol * (jnp.linalg.norm(d * u) + rtol)
        flat = (f - f_new <= rtol**2 * f) & (predicted <= rtol**2 * f)
        # the undamped (Gauss-Newton) model's best decrease, 0.5 |Q^T r|^2 (no cancellation)
        floor = jnp.maximum(rtol**2, 16 * eps) * f
        at_floor = ~ok & (0.5 * (qtr @ qtr) <= floor)
        # At the floor the cost no longer tells a better point from a worse one, but the step
        # still does: Q^T r is far above rounding (|Q^T r|^2 ~ eps |r|^2, not eps^2 |r|^2), so
        # the (nearly Gauss-Newton) step is accurate. It is taken where it lowers the gradient
        # (the largest cosine) without raising the cost beyond rounding, and the run ends there.
        # (Without this the run stopped up to ~2e-10 relative short of the minimum, depending on
        # rounding in the last accepted step.)
        cos_new = cosine(u_new, r_new, jac_trial)
        polish = at_floor & jnp.isfinite(f_new) & (f_new - f <= 1e3 * floor) & (cos_new < cos)
        take = ok | polish
        jac_new = jnp.where(take, jac_trial, jac)
        done = (ok & ((cos_new <= atol) | (small_step & flat) | (f_new == 0))) | at_floor
        # A rejected step is too long. Raising lam to at least the model's curvature along it
        # (the Rayleigh quotient |J h|^2 / |D h|^2) about halves that step's component at the
        # next try (a trust-region shrink); doubling alone takes several rejections to get there
        # when lam started far below the curvature of the direction that failed.
        curvature = (jh @ jh) / jnp.maximum(jnp.sum(jnp.square(d * h)), jnp.finfo(h.dtype).tiny)
        lam_rej = jnp.maximum(lam * nu, curvature)
        lam = jnp.where(ok, lam * jnp.maximum(1 / 3, 1 - (2 * rho - 1) ** 3), lam_rej)
        nu = jnp.where(ok, 2.0, 2 * nu)
        stuck = ~ok & (lam > 1e16) & ~at_floor
        # Stuck at rounding level with a gradient small against the largest column norms seen
        # (as where a parameter has run into a bound, and dx/du -> 0): converged.
        g_rel = jnp.abs(jac.T @ r) / jnp.maximum(d * jnp.linalg.norm(r), jnp.finfo(r.dtype).tiny)
        settled = stuck & (jnp.max(g_rel) <= jnp.sqrt(atol))
        flag = jnp.where(settled | done, 1, jnp.where(stuck, 2, 0))
        return (jnp.where(take, u_new, u), jnp.where(take, r_new, r), jac_new,
                jnp.where(take, rr_new, rr), jnp.where(take, qtr_new, qtr), d, lam, nu,
                jnp.where(take, f_new, f), jnp.where(take, cos_new, cos), step + 1, flag)

    r0, jac0 = evaluate(u0)
    rr0, qtr0 = qr_r(jac0, r0)

    def start(identity):
        d0 = jnp.linalg.norm(jac0, axis=0)
        d0 = jnp.where(identity, jnp.max(d0), d0)
        cos0 = cosine(u0, r0, jac0)
        return (u0, r0, jac0, rr0, qtr0, d0, jnp.asarray(1e-3, r0.dtype),
                jnp.asarray(2.0, r0.dtype), cost(r0), cos0, jnp.asarray(0),
                (cos0 <= atol).astype(int))

    def select(which, a, b):
        return jax.tree_util.tree_map(lambda x, y: jnp.where(which, x, y), a, b)

    def better(a, b):
        """Whether run end ``a`` (u, r, steps, flag, jac) replaces ``b``: it converged where ``b``
        did not, or it is no worse in that respect and reached a lower cost."""
        return ((a[3] == 1) & (b[3] != 1)) | (((a[3] == 1) | (b[3] != 1)) & (cost(a[1]) < cost(b[1])))

    def advance(run, phase, best, paused):
        """After a pass: a run that has ended is kept (``best``: u, r, steps, flag, jac), and
        phase 0 moves on to the retry if it ended degenerate, else to done; a first run paused at
        ``first_run`` steps (``paused``: the first run as it ended, or as it was paused) resumes
        after a retry that did not converge below it (phase 3)."""
        u, r, jac, *_, step, flag = run
        ended = run_ended(run, phase) & (phase != 2)
        this = (u, r, step, flag, jac)
        degenerate = _degenerate(u, jac, flag, edge_fn)
        retry = ended & (phase == 0) & degenerate
        if pause:
            paused = select(ended & (phase == 0), run, paused)
            # the first run was paused (not ended) where it stopped at first_run steps undecided
            was_paused = (paused[-2] >= first_run) & (paused[-1] == 0)
            # kept: a retry that converged no higher than where the first run was paused
            kept_retry = (flag == 1) & (cost(r) <= cost(paused[1]))
            resume = ended & (phase == 1) & was_paused & ~kept_retry
        else:
            resume = jnp.asarray(False)
        # the retry's result replaces the first run's if better; a resumed first run's result
        # is kept, as where it had not been paused, if it did not end degenerate (no retry would
        # have run) or the retry's is not better (the same comparison, same order)
        at_end = ~degenerate | ~better(best, this)
        keep = jnp.where(phase == 0, True, jnp.where(phase == 3, at_end, better(this, best)))
        keep = keep | resume  # the retry's end is kept for the comparison at the resumed run's end
        kept = select(keep, this, best)
        steps = jnp.where(phase == 0, step, jnp.where(phase == 3, best[2] + step - (first_run or 0),
                                                      best[2] + step))
        kept = kept[:2] + (steps,) + kept[3:]
        best = select(ended, kept, best)
        run = select(retry, retry_start, run)
        if pause:
            run = select(resume, paused, run)
        phase = jnp.where(ended, jnp.where(retry, 1, jnp.where(resume, 3, 2)), phase)
        return run, phase, best, paused

    def body(c):
        run, phase, best, paused = c
        run = step_(run, phase == 1)
        # the bookkeeping of a run's end only in the pass where it ends (a select under vmap)
        return jax.lax.cond(run_ended(run, phase), advance, lambda *c: c, run, phase, best, paused)

    first, retry_start = start(False), start(True)
    best0 = (u0, r0, jnp.asarray(0), jnp.asarray(0), jac0)
    # twice: a start that already satisfies the tolerances ends both runs without a step
    paused0 = first if pause else ()  # the first run as it ends, or is paused
    init = advance(*advance(first, jnp.asarray(0), best0, paused0))
    _, _, (u, r, steps, flag, jac), _ = jax.lax.while_loop(lambda c: c[1] != 2, body, init)
    # snap coordinates that converged onto a bound exactly onto it; the final evaluation
    # (_finish) checks that this is no worse and falls back to ``u`` otherwise
    near, ue = edge_fn(u)
    snap = near & pinned(u, r, jac) & (flag == 1)
    u_snap = jnp.where(snap, ue, u)
    status = jnp.where(flag == 1, STATUS_CONVERGED,
                       jnp.where(flag == 2, STATUS_FAILED, STATUS_MAX_STEPS))
    return u_snap, steps, status, (u, cost(r), jnp.any(snap))


def _degenerate(u, jac, flag, edge_fn):
    """Not converged, or stopped where some parameter has no resolvable effect (a plateau).

    A parameter at a bound (about to be snapped onto it) has no effect by construction and does
    not count."""
    sensitivity = jnp.linalg.norm(jac, axis=0) * jnp.maximum(jnp.abs(u), 1.0)
    eps = jnp.finfo(u.dtype).eps
    on_bound = edge_fn(u)[0]
    flat = (sensitivity <= jnp.sqrt(eps) * jnp.max(sensitivity)) & ~on_bound
    return (flag != 1) | jnp.any(flat)


def _gradient(fn, u0, opts, rtol, atol, edge_fn=None):
    """optax Adam or L-BFGS (zoom line search) on ``0.5 * sum(fn(u)**2)``.

    Converged when ``max|grad| <= rtol * max(cost, 1) + atol``.
    """

    import optax  # only the gradient methods need it (its import is a measurable start-up cost)

    def cost(u):
        return _cost(fn(u))

    if opts.method == "adam":
        opt = optax.adam(opts.learning_rate)
        value_and_grad = lambda u, state: jax.value_and_grad(cost)(u)  # noqa: E731
    else:
        opt = optax.lbfgs()
        value_and_grad = optax.value_and_grad_from_state(cost)

    def small(value, grad):
        return jnp.max(jnp.abs(grad)) <= rtol * jnp.maximum(value, 1.0) + atol

    def body(carry):
        u, state, step, _ = carry
        value, grad = value_and_grad(u, state=state)
        updates, state = opt.update(grad, state, u, value=value, grad=grad, value_fn=cost)
        u_new = optax.apply_updates(u, updates)
        done = small(value, grad) | ~jnp.all(jnp.isfinite(u_new))
        return jnp.where(done, u, u_new), state, step + 1, done

    def cond(carry):
        return (~carry[3]) & (carry[2] < opts.max_steps)

    carry = (u0, opt.init(u0), jnp.asarray(0), jnp.asarray(False))
    u, _, steps, done = jax.lax.while_loop(cond, body, carry)
    return u, steps, jnp.where(done, STATUS_CONVERGED, STATUS_MAX_STEPS), None


# --------------------------------------------------------------------------------------------
# Covariance with the reasons an error bar is missing or unreliable.


def _cov_parts(jac, keep):
    """The covariance of the ``keep`` columns of ``jac`` (see :func:`_scaled_cov`) with the
    pieces its derivative needs: ``(cov, full_rank, cond), (sv, vt, js, norms, safe)``."""
    n, p = jac.shape
    dtype = jac.dtype
    eps = jnp.finfo(dtype).eps
    norms = jnp.linalg.norm(jac, axis=0)
    safe = jnp.where(norms > 0, norms, 1.0)
    js = jnp.where(keep, jac / safe, 0.0)
    aug = jnp.concatenate([js, jnp.diag((~keep).astype(dtype))], axis=0)
    sv, vt = svd_small(qr_r(aug))  # the singular values of aug are those of its R
    rank_ok = sv[-1] > sv[0] * eps * max(n, p)
    inv = jnp.where(sv > 0, 1.0 / jnp.where(sv > 0, sv, 1.0) ** 2, 0.0)
    cov = (vt.T * inv) @ vt / jnp.outer(safe, safe)
    return (cov, rank_ok & jnp.all(norms > 0), (sv[0] / sv[-1]) ** 2), (sv, vt, js, norms, safe)


@jax.custom_jvp
def _scaled_cov(jac, keep):
    r"""``(J_k^T J_k)^{-1}`` over the columns ``keep`` of ``jac`` (the others get the diagonal
    ``1 / |J_j|^2`` and no correlation), whether that is full rank, and the condition number of
    the column-scaled :math:`J_k^T J_k`.

    Columns are scaled to unit norm (scale-invariant conditioning) and the inverse is taken from
    the SVD of the triangle of ``[J_s; diag(~keep)]``. ``_linalg``'s factorisations have no
    derivative rules; this function's own: for :math:`C = (J^T J)^{-1}`,
    :math:`\dot C = -C (\dot J^T J + J^T \dot J) C` on the kept block, and for the condition
    number :math:`\kappa = s_1^2 / s_p^2` of the scaled matrix
    :math:`\dot{(s_i^2)} = 2 (J_s v_i) \cdot (\dot J_s v_i)` (first-order perturbation of a
    simple eigenvalue of :math:`J_s^T J_s`)."""
    return _cov_parts(jac, keep)[0]


@_scaled_cov.defjvp
def _scaled_cov_jvp(primals, tangents):
    jac, keep = primals
    djac = tangents[0]
    (cov, full_rank, cond), (sv, vt, js, norms, safe) = _cov_parts(jac, keep)
    jk, djk = jnp.where(keep, jac, 0.0), jnp.where(keep, djac, 0.0)
    ck = jnp.where(keep[:, None] & keep[None, :], cov, 0.0)
    m = djk.T @ jk
    dsafe = jnp.where(norms > 0, jnp.sum(jac * djac, axis=0) / safe, 0.0)
    dcov = -ck @ (m + m.T) @ ck + jnp.diag(jnp.where(keep, 0.0, -2 * dsafe / safe**3))
    djs = jnp.where(keep, djac / safe - jac * dsafe / safe**2, 0.0)
    v = vt.T
    ds2 = 2 * jnp.sum((js @ v) * (djs @ v), axis=0)
    dcond = cond * (ds2[0] / sv[0] ** 2 - ds2[-1] / sv[-1] ** 2)
    return (cov, full_rank, cond), (dcov, np.zeros((), jax.dtypes.float0), dcond)


def _held_at_bound(jac, e, x_free, layout, chi2, dof, opts):
    """Which varying parameters are held by an active bound, with the factorisation with every
    parameter (:func:`_scaled_cov`) and the covariance's scale (1, or the reduced chi2).

    Active means the Karush-Kuhn-Tucker multiplier is positive: the parameter sits at its
    nearest bound (within 1e-3 of its magnitude) and the unconstrained Gauss-Newton step
    ``-(J^T J)^{-1} J^T e`` from there points outward by more than the distance to the bound
    and the solver's own tolerance (``10 rtol |x|``): the minimum of the local quadratic model
    lies beyond the bound. A parameter at an interior optimum has a step of the size of the
    solver's tolerance, so however close to a bound it is (a hundredth of its error bar, say)
    it keeps its error bar and its derivative. Where ``J^T J`` is singular the step is taken
    per column (``-g_j / |J_j|^2``). ``jac``: the Jacobian of the effective residuals ``e`` in
    user coordinates."""
    p = jac.shape[1]
    dtype = jac.dtype
    scale = 1.0
    if not opts.absolute_sigma:
        scale = jnp.where(dof > 0, chi2 / jnp.maximum(dof, 1), jnp.nan)
    first = _scaled_cov(jac, jnp.ones(p, bool))
    cov0, full_rank, _ = first
    lo = jnp.asarray(np.asarray(layout.lower, dtype=float), dtype)
    hi = jnp.asarray(np.asarray(layout.upper, dtype=float), dtype)
    d_lo, d_hi = x_free - lo, hi - x_free
    upper_side = d_hi < d_lo
    dist = jnp.minimum(d_lo, d_hi)
    g = jac.T @ e
    col = jnp.sum(jnp.square(jac), axis=0)
    per_column = -g / jnp.where(col > 0, col, 1.0)
    step = -(cov0 @ g)
    step = jnp.where(full_rank & jnp.all(jnp.isfinite(step)), step, per_column)
    outward = jnp.where(upper_side, step, -step)
    rtol = opts.tolerances(dtype)[0]
    tol = 10 * rtol * jnp.abs(x_free)
    near = dist <= 1e-3 * jnp.maximum(jnp.abs(x_free), 1.0)
    at_bound = near & (outward > dist + tol) & (col > 0)
    return at_bound, first, scale


def _covariance(jac, e, x_free, layout, converged, chi2, dof, opts):
    """Covariance of the varying parameters from the Jacobian in user coordinates.

    A parameter at a bound (:func:`_held_at_bound`) is held there: its row and column are NaN
    and the others are conditional on it. Returns ``(cov, flags, cond)`` with ``flags`` a bitmask
    per varying parameter and ``cond`` the condition number of the scaled ``J^T J``.
    Differentiable in ``jac`` and ``chi2`` (:func:`_scaled_cov`).
    """
    eps = jnp.finfo(jac.dtype).eps
    at_bound, first, scale = _held_at_bound(jac, e, x_free, layout, chi2, dof, opts)
    # held parameters: factorise again without them (with none held that is the first result,
    # bit for bit; under vmap the cond is a select of both)
    cov, full_rank, cond = jax.lax.cond(jnp.any(at_bound), lambda: _scaled_cov(jac, ~at_bound),
                                        lambda: first)
    cov = cov * scale
    held = at_bound[:, None] | at_bound[None, :]
    cov = jnp.where(held | ~full_rank, jnp.nan, cov)
    ill = cond > 1e-3 / eps
    flags = (
        jnp.where(at_bound, AT_BOUND, 0)
        | jnp.where(full_rank, 0, SINGULAR)
        | jnp.where(ill & full_rank, ILL_CONDITIONED, 0)
        | jnp.where(converged, 0, NOT_CONVERGED)
        | jnp.where((dof <= 0) & (not opts.absolute_sigma), NO_DOF, 0)
    )
    return cov, flags, cond


# --------------------------------------------------------------------------------------------


def _core(residuals, layout: Layout, opts: Options, x0_all, args, mask, stage="fit", *solved):
    """The jitted fit: ``residuals``, ``layout``, ``opts`` and the non-array leaves of ``args``
    are static, the start values, the array leaves of ``args`` and ``mask`` traced.

    Like ``equinox.filter_jit`` (arrays traced, everything else static), but the compiled function
    for one set of static inputs is kept (:func:`_jitted_core`) and called through ``jax.jit``'s C++
    dispatch: a single fit of a small model spends less time in Python than in XLA. ``stage``
    and ``solved``: the whole fit, or one of its halves (:func:`solve_stage`)."""
    dynamic, treedef, static = split_args(args)
    fn = _jitted_core(residuals, layout, opts, treedef, static, stage)
    return fn(x0_all, dynamic, mask, *solved)


def is_array(x) -> bool:
    """Whether a pytree leaf is an array (traced by the engine's programs; any other leaf is
    static), as ``equinox.is_array`` decides."""
    return isinstance(x, (jax.Array, np.ndarray, np.generic))


def split_args(args):
    """``(dynamic, treedef, static)``: the leaves of ``args`` that are arrays (``None`` at the
    others), its tree structure, and the other leaves (``None`` at the arrays: a pytree leaf is
    never ``None``), hashable where they are."""
    leaves, treedef = jax.tree.flatten(args)
    arrays = [is_array(x) for x in leaves]
    return ([x if a else None for x, a in zip(leaves, arrays)], treedef,
            tuple(None if a else x for x, a in zip(leaves, arrays)))


def join_args(dynamic, treedef, static):
    """The inverse of :func:`split_args`."""
    return jax.tree.unflatten(treedef, [s if d is None else d for d, s in zip(dynamic, static)])


@functools.lru_cache(maxsize=256)
def _jitted_core(residuals, layout, opts, treedef, static, stage="fit"):
    """The jitted fit for one set of static inputs; ``static`` holds the non-array leaves of
    ``args`` (``None`` where the leaf is an array: a pytree leaf is never ``None``). ``stage``:
    the whole fit, or its first or second half, ``"solve"`` or ``"finish"`` (:func:`solve_stage`)."""

    def run(x0_all, dynamic, mask, *solved):
        setup = _Setup(residuals, layout, opts, x0_all, dynamic, treedef, static, mask)
        if stage == "solve":
            return _solved(_solve(setup), x0_all.dtype)
        return _finish(setup, solved[0] if stage == "finish" else _solve(setup))

    return jax.jit(run)


def _counts(resid, mask, n_free):
    """``(n_data, dof)``: the residuals counted as data (those in ``mask``) and the degrees of
    freedom left by ``n_free`` varying parameters."""
    n_data = jnp.asarray(resid.shape[0] if mask is None else jnp.sum(mask))
    return n_data, n_data - n_free


class _Setup:
    """What the solver and the finish of one fit share (traced values and closures): the model
    at all parameter values (``model``), its residuals as the solver sees them (``raw``, start
    values and data through stop_gradient), the scales and the start in the internal
    coordinates. Built by each of the fit's programs that needs it (one, or the two halves)."""

    def __init__(self, residuals, layout: Layout, opts: Options, x0_all, dynamic, treedef, static, mask):
        """``dynamic, treedef, static``: the fit's ``args`` as :func:`split_args` gives them."""
        dtype = x0_all.dtype
        free = jnp.asarray(layout.free)
        every = layout.free == tuple(range(len(layout.names)))

        def model(x_all, dynamic, mask):
            """The raw residuals at all parameter values ``x_all`` (masked entries 0)."""
            r = jnp.asarray(residuals(as_dict(layout.names, x_all), *join_args(dynamic, treedef, static)))
            if r.ndim != 1:
                raise FitError(f"residuals must return a 1-D array, got shape {r.shape}")
            r = r.astype(dtype)
            return r if mask is None else jnp.where(mask, r, 0.0)

        # The solver and the final evaluation see the start values and data through
        # stop_gradient: they are never differentiated (their loops have no reverse rule);
        # ``at_optimum`` (in _finish) puts the dependence back by implicit differentiation at
        # the optimum (``_implicit``).
        x0_solve, dynamic_solve = jax.lax.stop_gradient((x0_all, dynamic))
        scale = scales(layout, x0_solve)

        def raw(x_free):
            return model(x_free if every else x0_solve.at[free].set(x_free), dynamic_solve, mask)

        self.layout, self.opts, self.x0_all, self.dynamic, self.mask = layout, opts, x0_all, dynamic, mask
        self.model, self.raw, self.scale = model, raw, scale
        self.u0 = to_internal(layout, x0_solve, scale)


def _solve(setup: _Setup):
    """The solver's run from the start: ``(u, n_steps, status, fallback)`` (see :func:`_lm`)."""
    layout, opts = setup.layout, setup.opts
    rtol, atol = opts.tolerances(setup.x0_all.dtype)

    def fn(u):
        return robust_residuals(setup.raw(to_user(layout, u, setup.scale)), opts.loss, opts.f_scale)

    def edge_fn(u):
        return edges(layout, u)

    u0 = setup.u0
    if opts.method == "lm":
        # the first run is paused for the retry only where a parameter has a bound (see _lm)
        return _lm(fn, u0, opts, rtol, atol, edge_fn, opts.first_run if layout.bounded else None)
    return _gradient(fn, u0, opts, rtol, atol, edge_fn)


def _solved(solved, dtype):
    """The solver's run with fixed types (the counts int32, nothing weakly typed): what the
    ``"solve"`` program returns and :func:`solved_like` stands in for."""
    u, n_steps, status, fallback = solved
    if fallback is not None:
        fallback = (jnp.asarray(fallback[0], dtype), jnp.asarray(fallback[1], dtype),
                    jnp.asarray(fallback[2], bool))
    return jnp.asarray(u, dtype), jnp.asarray(n_steps, jnp.int32), jnp.asarray(status, jnp.int32), fallback


def _finish(setup: _Setup, solved):
    """The :class:`FitResult` where the solver stopped (``solved``, from :func:`_solve`): the
    final evaluation, the optimum's derivatives and the covariance."""
    layout, opts, x0_all, dynamic, mask = setup.layout, setup.opts, setup.x0_all, setup.dynamic, setup.mask
    model, raw, scale = setup.model, setup.raw, setup.scale
    dtype = x0_all.dtype
    free = jnp.asarray(layout.free)
    u, n_steps, status, fallback = solved

    def final(u):
        """The raw residuals and the Jacobian of the effective ones in user coordinates."""
        x = to_user(layout, u, scale)
        resid, jac = value_and_jac(
            lambda x: (lambda r: (r, robust_residuals(r, opts.loss, opts.f_scale)))(raw(x)), x)
        return x, resid, jac

    if fallback is None:
        x_free, resid, jac = final(u)
    else:
        # A point snapped onto a bound is kept if its cost is finite and no higher than where
        # the solver stopped; else that point is evaluated instead. One loop of at most two
        # passes, so the model is compiled once here (XLA:CPU's launch cost grows with the
        # size of the program) and the second pass runs only when a member needs it.
        u_plain, f_plain, snapped = fallback

        def once(c):
            k, u_eval, *_ = c
            x, resid, jac = final(u_eval)
            f = _cost(robust_residuals(resid, opts.loss, opts.f_scale))
            worse = (k == 0) & snapped & ~(jnp.isfinite(f) & (f <= f_plain))
            return k + jnp.where(worse, 1, 2), jnp.where(worse, u_plain, u_eval), x, resid, jac

        shapes = jax.eval_shape(final, u)
        init = (jnp.asarray(0), u, *(jnp.zeros(a.shape, a.dtype) for a in shapes))
        _, _, x_free, resid, jac = jax.lax.while_loop(lambda c: c[0] < 2, once, init)

    def held(x, resid, jac, mask):
        dof = _counts(resid, mask, len(layout.free))[1]
        e = robust_residuals(resid, opts.loss, opts.f_scale)
        return _held_at_bound(jac, e, x, layout, jnp.sum(jnp.square(resid)), dof, opts)[0]

    problem = Optimum(model, layout.free, opts.loss, opts.f_scale, held)
    x_free, resid, jac = at_optimum(problem, x_free, resid, jac, x0_all, dynamic, mask)
    chi2 = jnp.sum(jnp.square(resid))
    status = jnp.where(jnp.isfinite(chi2) & jnp.all(jnp.isfinite(x_free)), status,
                       STATUS_NONFINITE)
    converged = status == STATUS_CONVERGED
    n_data, dof = _counts(resid, mask, len(layout.free))
    cov, flags, cond = _covariance(jac, robust_residuals(resid, opts.loss, opts.f_scale), x_free,
                                   layout, converged, chi2, dof, opts)
    x_all = x0_all.at[free].set(x_free)
    stderr_free = jnp.sqrt(jnp.diag(cov))
    stderr_all = jnp.full(x_all.shape, jnp.nan, dtype).at[free].set(stderr_free)
    codes = jnp.full(x_all.shape, FIXED).at[free].set(flags)
    return FitResult(
        values=as_dict(layout.names, x_all),
        stderr=as_dict(layout.names, stderr_all),
        covariance=cov,
        chi2=chi2,
        dof=dof,
        ndata=n_data,
        converged=converged,
        n_steps=jnp.asarray(n_steps),
        residual=resid,
        cond=cond,
        status=status,
        reason_codes=codes,
        param_names=layout.free_names,
        names=layout.names,
        bounds=layout.bounds,
        method=opts.method,
        loss=opts.loss,
        absolute_sigma=opts.absolute_sigma,
    )


def prepare(params, args, *, hold=(), **options):
    """Checked parameters, layout, options and start values (shared by all entry points)."""
    params = as_params(params)
    args = tuple(args) if isinstance(args, (tuple, list)) else (args,)
    for name in hold:
        if name not in params:
            raise ParameterError(f"unknown parameter {name!r}; have {list(params)}")
    layout = Layout.of(params, hold=tuple(hold))
    if not layout.free:
        raise FitError("no varying parameters: every Param has vary=False")
    opts = make_options(**options)
    x0 = start_values(params, working_dtype(params, args))
    return params, args, layout, opts, x0


_DEFAULTS = dict(method="lm", loss="linear", f_scale=1.0, absolute_sigma=True, max_steps=None,
                 rtol=None, atol=None, learning_rate=1e-2)


def fit_options(options: dict) -> dict:
    """``least_squares``' keyword options with defaults filled in (unknown names rejected)."""
    unknown = set(options) - set(_DEFAULTS)
    if unknown:
        raise ParameterError(f"unknown fit options {sorted(unknown)}; have {sorted(_DEFAULTS)}")
    return {**_DEFAULTS, **options}


def check_call(residuals, *, method="lm", loss="linear", f_scale=1.0, absolute_sigma=True,
               max_steps=None, rtol=None, atol=None, learning_rate=1e-2) -> None:
    """The types and ranges of a fit's residual function and options (:func:`least_squares`'
    keywords), checked before anything is traced; :class:`~granjax.ParameterError` names the
    argument. The parameters are checked by :func:`~granjax.fit._params.as_params`."""
    if not callable(residuals):
        raise ParameterError(f"residuals must be a function residuals(values, *args) returning an "
                             f"array, got {_kind(residuals)}.")
    for name, value, choices in (("method", method, METHODS), ("loss", loss, None)):
        if not isinstance(value, str):
            from ._losses import LOSSES

            known = METHODS if choices is not None else tuple(sorted(LOSSES))
            raise ParameterError(f"{name} must be one of {', '.join(map(repr, known))}, got {_kind(value)}.")

    def real(value):
        return _real_scalar(value) and not isinstance(value, jax.core.Tracer) and math.isfinite(float(value))

    if not (real(f_scale) and float(f_scale) > 0):
        raise ParameterError(f"f_scale must be a finite number > 0, got {_kind(f_scale)}.")
    if not isinstance(absolute_sigma, (bool, np.bool_)):
        raise ParameterError(f"absolute_sigma must be True or False, got {_kind(absolute_sigma)}.")
    if max_steps is not None and not (real(max_steps) and float(max_steps) == int(max_steps)
                                      and int(max_steps) >= 1):
        raise ParameterError(f"max_steps must be None or a whole number >= 1, got {_kind(max_steps)}.")
    for name, tol in (("rtol", rtol), ("atol", atol)):
        if tol is not None and not (real(tol) and float(tol) >= 0):
            raise ParameterError(f"{name} must be None or a finite number >= 0, got {_kind(tol)}.")
    if not (real(learning_rate) and float(learning_rate) > 0):
        raise ParameterError(f"learning_rate must be a finite number > 0, got {_kind(learning_rate)}.")


def check_output(residuals, layout: Layout, x0, args) -> None:
    """Evaluates ``residuals`` abstractly (``jax.eval_shape``, nothing computed) at the start
    values, once per residual function, parameter names and shapes of ``args``: a function that
    cannot be called as ``residuals(values, *args)`` or returns no numeric array raises
    :class:`~granjax.ParameterError` before the fit is compiled. Skipped under a trace (the
    fit's own trace then reports it) and where the function's own code raises (the same error
    is raised, unchanged, by the fit)."""
    dynamic, treedef, static = split_args(args)
    if isinstance(x0, jax.core.Tracer) or any(isinstance(d, jax.core.Tracer) for d in dynamic):
        return
    shapes = tuple(None if d is None else (tuple(np.shape(d)), d.dtype) for d in dynamic)
    key = (residuals, len(args), layout.names, treedef, static, shapes, tuple(np.shape(x0)), x0.dtype)
    try:
        hash(key)
    except TypeError:
        problem = _output_problem(*key)
    else:
        problem = _output_problem_cached(*key)
    if problem is not None:
        raise ParameterError(problem)


def _output_problem(residuals, n_args, names, treedef, static, shapes, x0_shape, x0_dtype) -> str | None:
    try:
        signature = inspect.signature(residuals)
    except (TypeError, ValueError):
        signature = None
    if signature is not None:
        try:
            signature.bind(None, *([None] * n_args))
        except TypeError:
            return (f"residuals{safe(signature, 120)} cannot be called as residuals(values, *args) "
                    f"with {n_args} argument(s) in args.")
    found = {}

    def call(x_all, dynamic):
        r = residuals(as_dict(names, x_all), *join_args(dynamic, treedef, static))
        try:
            return jnp.asarray(r)
        except (TypeError, ValueError):
            found["kind"] = _kind(r)
            return jnp.zeros(0)

    spec = [None if s is None else jax.ShapeDtypeStruct(*s) for s in shapes]
    try:
        jax.eval_shape(call, jax.ShapeDtypeStruct(x0_shape, x0_dtype), spec)
    except GranjaxError:
        raise
    except Exception:  # the function's own error: the fit raises it as it always has
        return None
    if "kind" in found:
        return (f"residuals must return a 1-D numeric array (residuals / sigma), but at the start "
                f"values it returned {found['kind']}.")
    return None


_output_problem_cached = functools.lru_cache(maxsize=256)(_output_problem)


def least_squares(
    residuals,
    params,
    *,
    args=(),
    method: str = "lm",
    loss: str = "linear",
    f_scale: float = 1.0,
    absolute_sigma: bool = True,
    max_steps: int | None = None,
    rtol: float | None = None,
    atol: float | None = None,
    learning_rate: float = 1e-2,
) -> FitResult:
    r"""Fit ``params`` so that ``residuals(values, *args)`` is least squares.

    ``residuals(values: dict[str, Array], *args) -> Array`` returns a 1-D array of residuals
    already divided by their measurement errors; ``params`` is a dict name -> ``Param`` (or a
    number, a free unbounded parameter).

    ``method``: ``"lm"`` (Levenberg-Marquardt, exact Jacobians by forward-mode autodiff),
    ``"adam"`` or ``"lbfgs"`` (optax). ``loss``: ``"linear"``, ``"soft_l1"``, ``"huber"`` or
    ``"cauchy"`` with scale ``f_scale`` (scipy's conventions). ``absolute_sigma=False`` scales the
    covariance by the reduced chi-square (curve_fit's convention). ``max_steps`` bounds the
    solver's steps (default 1000 for lm, 2000 lbfgs, 20000 adam; lm's in each of its runs: a
    first run that stops short is retried once from the start, and ``n_steps`` counts both);
    ``rtol``/``atol`` its
    tolerances (defaults follow the working precision). Works under ``jax.jit`` and ``jax.vmap``
    over ``args``.

    **Derivatives.** ``jax.grad``, ``jax.jacrev`` and ``jax.jacfwd`` of any function of the result
    with respect to the array leaves of ``args`` (data, error bars, ...) and to the values of
    fixed parameters (``Param(v, vary=False)`` with ``v`` traced) are exact derivatives of the
    optimum, by implicit differentiation rather than through the solver's iterations (which are
    never differentiated; start values have derivative 0). With :math:`e` the residuals the
    solver minimises (robust ones where ``loss`` is not linear), :math:`C = \tfrac12 \sum e_i^2`
    and :math:`g = \nabla_x C = J^T e` in the user coordinates of the varying parameters
    :math:`x`, the optimum's tangent along a change :math:`\dot\theta` of the data or fixed
    parameters solves

    .. math:: H \dot x^* = -\partial_\theta g\,\dot\theta, \qquad
              H = J^T J + \sum_i e_i \nabla^2 e_i

    (the full Hessian); a parameter held at a bound (``stderr_reason`` "at bound") has derivative
    0 and the others are conditional on it. ``chi2`` and ``residual`` at the optimum then carry
    their full derivatives, and ``covariance``/``stderr`` too (:math:`\dot C = -C(\dot J^T J +
    J^T \dot J) C` with :math:`J` moving through :math:`x^*` and :math:`\theta`, times the
    reduced chi-square's own derivative where ``absolute_sigma=False``). Also under ``jit`` and
    ``vmap`` (``fit_batch``). Derivatives in the parameters are taken in forward mode at the
    optimum, so reverse mode needs ``residuals`` reverse-differentiable in ``args`` only. The
    formula assumes the fit converged to a minimum (else it is applied where the solver stopped).
    When nothing is differentiated none of this is compiled (``jax.custom_jvp`` rules).

    Bad arguments (``residuals`` not a function, or returning no numeric array at the start
    values; a parameter or option of the wrong type or out of range) raise
    :class:`~granjax.ParameterError` before anything is compiled.
    """
    options = dict(method=method, loss=loss, f_scale=f_scale, absolute_sigma=absolute_sigma,
                   max_steps=max_steps, rtol=rtol, atol=atol, learning_rate=learning_rate)
    check_call(residuals, **options)
    _, args, layout, opts, x0 = prepare(params, args, **fit_options(options))
    check_output(residuals, layout, x0, args)
    return _core(residuals, layout, opts, x0, args, None)


def solve_stage(residuals, params, *, args=(), **options):
    """The first half of :func:`least_squares` (the same arguments): the solver's run, a tuple of
    arrays for :func:`finish_stage`; ``finish_stage(..., solve_stage(...))`` is
    ``least_squares(...)``, bit for bit. For a fit compiled as two programs: the scene layer's
    batched fit is, so that a later process loads the two executables at once, on two cores
    (``scene/_driver.py``)."""
    _, args, layout, opts, x0 = prepare(params, args, **fit_options(options))
    return _core(residuals, layout, opts, x0, args, None, "solve")


def solved_like(n_free: int, dtype, method: str = "lm") -> tuple:
    """Zeros of the shapes and types :func:`solve_stage` returns for ``n_free`` varying
    parameters in ``dtype``: the second program is found, or compiled, without running the first."""
    u, i = np.zeros(n_free, dtype), np.zeros((), np.int32)
    return u, i, i, ((u, np.zeros((), dtype), np.zeros((), bool)) if method == "lm" else None)


def finish_stage(residuals, params, solved, *, args=(), **options):
    """The second half of :func:`least_squares`: its :class:`FitResult` where the solver's run
    ``solved`` (:func:`solve_stage`, with the same arguments) stopped."""
    _, args, layout, opts, x0 = prepare(params, args, **fit_options(options))
    return _core(residuals, layout, opts, x0, args, None, "finish", solved)
