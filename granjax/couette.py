r"""Couette / shear-cell layer model: the paper's "Partially-fluidized case" (physics.md §1).

Layers are discrete: ``n = 0`` is the layer carried by the moving wall (velocity ``v_0``), the
bulk far away is a coherent solid (``v -> 0``). With the free-volume fraction of the wall layer
``a = delta_* phi_0 / d`` and ``s = sigma a = exp(-1/lam_star)`` the layer coupling is

.. math::  c_n = s\,\phi_n, \qquad \phi_n = e^{-n/\lambda}\ \text{(phisol)},

and (vcouette1) reads :math:`v_n = c_n (v_{n-1} + v_{n+1})`. Three fidelities:

``"one_sided"``
    The paper's analytic result (velsol): dropping :math:`v_{n+1}`,
    :math:`\ln v_n = \ln v_0 - n/\lambda_* - n(n+1)/(2\lambda)`, i.e.
    :math:`v_n = V_0 \exp[-(n + 1/2 + \lambda/\lambda_*)^2/(2\lambda)]`.
``"symmetric"``
    The full recursion (vcouette1) with both neighbours, ``v_0`` given and ``v -> 0`` deep in a
    semi-infinite solid (or ``v = 0`` at a stationary wall at layer ``wall_at``). Solved by the
    backward ratio recursion :math:`r_n = v_n/v_{n-1} = c_n/(1 - c_n r_{n+1})` (Miller-type: the
    decaying solution is the minimal one, the forward recursion is unstable). A positive decaying solution exists only while :math:`1 - c_n r_{n+1} > 0` for every
    ``n``.
``"coupled"``
    The free-volume closure with the :math:`v_{n+2}` term of (flux) kept: :math:`J_{n,n+1} = 0`
    gives :math:`\phi_{n+1}/\phi_n = (v_{n-1} + e^{1/\lambda} v_{n+2})/(e^{1/\lambda} v_{n-1} +
    v_{n+2})`, solved together with (vcouette1). Boundary conventions (physics.md §1.3): layers
    ``-1`` and ``0`` move with the wall (:math:`v_{-1} = v_0`), :math:`\phi_0 = 1`,
    :math:`J_{n,n+1} = 0` for ``n = 0, 1, ...``, a stationary wall at layer ``N`` has
    :math:`v_N = v_{N+1} = 0`.

Numerics. The profile is assembled from the log ratios :math:`x_n = \ln r_n`, so ``ln v`` far
below the float64 range (``ln v = -1e5``) is exact. The recursion itself runs in linear space
(only :math:`q_n = c_n r_{n+1}` and one quotient per layer are sequential; the logarithms
:math:`x_n = \ln c_n - \ln(1 - q_n)` are taken afterwards, vectorised, for the requested layers
only; an underflowing ``q`` is exactly 0 there), and its derivative is a custom JVP. As
:math:`\ln c_n = \ln s - n/\lambda`, the tangent is
:math:`\dot x_n = a_n \dot{\ln s} + b_n \dot{(1/\lambda)}`, whose coefficients obey the linear
recursions :math:`a_n = (1 + w_n) + w_n a_{n+1}`, :math:`b_n = -(1 + w_n) n + w_n b_{n+1}`,
:math:`w_n = q_n/(1 - q_n)`, run in the same backward pass (two coefficients however many tangents
are asked for, and a linear map that reverse mode transposes). For the semi-infinite solid the grid
stops at most ``tail`` layers below the deepest requested layer: where every layer has
:math:`c_n < 1/2`, only as many as a closed-form bound needs for the two closures below to agree to
:math:`\varepsilon^2` (usually 5-50 layers; see ``_tail_length``); the true ratio at the
truncation point lies
between the "wall" closure (:math:`r_{M+1} = 0`) and the constant-coupling closure
(:math:`r_{M+1} = r^*(c_{M+1})`, the fixed point of :math:`r = c/(1 - c r)`), because the map
:math:`r_{n+1} \mapsto r_n` is increasing and ``c_n`` decreases with depth. Both are computed; the
result is their midpoint and ``truncation_error`` is half their difference in ``ln v``: a bound,
not an estimate. The coupled closure is solved by Newton's method on the tridiagonal system for
``x_n`` (O(N) per step) and differentiated by the implicit function theorem
(``jax.lax.custom_root``), never by unrolling the iterations.

Inside ``jit``/``vmap`` no exception can be raised: the result carries ``exists`` and ``status``
(see :class:`CouetteProfile`). Called eagerly, :func:`profile` raises
:class:`~granjax.NoSolutionError` instead of returning a profile without a physical solution.
"""

from __future__ import annotations

import functools
import math
import numbers
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _config
from ._errors import NoSolutionError, ParameterError
from ._text import safe

_config.ensure()

__all__ = [
    "CouetteProfile",
    "FIDELITIES",
    "STATUS",
    "density",
    "profile",
]

FIDELITIES = ("one_sided", "symmetric", "coupled")

#: Meaning of :attr:`CouetteProfile.status`.
STATUS = {
    0: "ok",
    1: "no positive decaying solution: 1 - c_n r_{n+1} <= 0 at some layer (the coupling is too "
    "strong; physics.md §1.2)",
    2: "the profile is not localized within the computed layers: the coupling at the deepest "
    "layer is still >= 1/2 or the truncation error is too large (increase `tail` or `n_layers`)",
    3: "the coupled free-volume closure has no localized positive solution: Newton's method did "
    "not converge (physics.md §1.3)",
}

_DEFAULT_TAIL = 128
# Newton steps of the coupled closure's inner solve. From the symmetric ratios it converges in
# at most 8 (3,600 (lam, lam_star) points, log-uniform on [0.02, 200]^2: 2,610 converged, in
# 0-8 steps, mode 1-2); where it does not converge it stalls or wanders, and under ``vmap``
# every member of a batch then waits for those steps at every step of the outer fit.
_NEWTON_MAX_STEPS = 16
# Step halvings of its backtracking line search: an accepted step needed at most 2 on those
# points (2,609 of 2,610 none); a failed search marks the solve as stalled, and under ``vmap``
# its 30 residual evaluations per Newton step were most of a coupled batch's time
# (benchmarks/DESIGN.md, "Coupled batches").
_NEWTON_HALVINGS = 10
_PAD_LOG = -1.0e4  # ln r of the layers behind a wall: exp(-1e4) == 0 in every float type


class CouetteProfile(NamedTuple):
    """Velocity and free-volume profile at the requested layers (a pytree).

    Attributes:
        log_v: ``ln v_n``; ``-inf`` at and behind a stationary wall (``n >= wall_at``).
        phi: free-volume fraction normalised so that ``phi_0 = 1``.
        exists: ``True`` when the model has a positive, decaying (localized) solution.
        status: integer code, ``0`` when it exists; see :data:`STATUS` for the others.
        truncation_error: bound on ``|ln v_n - ln v_n(exact)|`` from the finite grid
            (0 for ``one_sided`` and with a wall).
        residual: max relative residual of the discrete equations (``coupled`` only, else 0).
        monotone: ``True`` when ``v`` decreases away from the wall at every computed layer.
            Strong coupling over many layers (large ``lam`` with ``s`` near 1) admits positive
            decaying solutions that first rise above ``v_0``; they exist mathematically
            (physics.md §1.2) and are returned, flagged ``monotone = False``.
    """

    log_v: jax.Array
    phi: jax.Array
    exists: jax.Array
    status: jax.Array
    truncation_error: jax.Array
    residual: jax.Array
    monotone: jax.Array

    @property
    def v(self) -> jax.Array:
        """Velocity ``v_n = exp(log_v)`` (underflows to 0 where ``log_v`` is below ~ -745)."""
        return jnp.exp(self.log_v)


def density(phi, *, rho_cp, a):
    r"""Density profile from the free volume, (delta) with (delphi):
    :math:`\rho_n = \rho_{cp}(1 - a\,\phi_n)` with :math:`a = \delta_*\phi_0/d`.

    Raises :class:`~granjax.ParameterError` where an argument is not numeric."""
    for name, value in (("phi", phi), ("rho_cp", rho_cp), ("a", a)):
        _check_real(f"density: {name}", value)
    return rho_cp * (1.0 - a * phi)


def _what(value) -> str:
    """A short, safe description of an argument for a message (never a long value verbatim)."""
    if isinstance(value, str):
        return f"the string {safe(repr(value), 40)}"
    if value is None or isinstance(value, (bool, np.bool_, numbers.Number)):
        return safe(repr(value), 40)
    shape = getattr(value, "shape", None)
    if shape is not None:
        return f"an array of shape {tuple(shape)} and dtype {safe(getattr(value, 'dtype', '?'), 40)}"
    return f"a {safe(type(value).__name__, 40)}"


def _check_real(name, value) -> None:
    """ParameterError unless ``value`` (where concrete) is a real number or an array of them
    (integer or float dtype; not bool, complex, text or objects)."""
    if isinstance(value, (jax.Array, np.ndarray, np.generic)):  # no copy off a device
        dtype = value.dtype
    elif isinstance(value, bool):
        dtype = None
    else:
        try:
            dtype = np.asarray(value).dtype
        except Exception:  # a ragged list, an object NumPy cannot read
            dtype = None
    if dtype is None or not (jnp.issubdtype(dtype, jnp.integer) or jnp.issubdtype(dtype, jnp.floating)):
        raise ParameterError(f"{name} must be a real number or an array of real numbers, got {_what(value)}.")


def _whole(name, value, minimum=None, *, allow_none=False) -> int | None:
    """``value`` as an int (a whole float too), or ParameterError naming ``name``; ``minimum``:
    the least value accepted (None: the caller checks the range)."""
    if value is None and allow_none:
        return None
    if isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_)):
        number = int(value)
    elif isinstance(value, (float, np.floating)) and math.isfinite(value) and float(value).is_integer():
        number = int(value)
    else:
        number = None
    if number is None or (minimum is not None and number < minimum):
        bound = "" if minimum is None else f" >= {minimum}"
        raise ParameterError(f"{name} must be {'None or ' if allow_none else ''}a whole number{bound}, "
                             f"got {_what(value)}.")
    return number


# ----------------------------------------------------------------------------- helpers


def _below_one(dtype):
    """The largest ``q`` kept in ``1 - q``: where ``q`` reaches it, no positive solution exists."""
    return 1.0 - jnp.finfo(dtype).eps


def _tail_log_ratio(log_c):
    r"""ln r* of the fixed point r* = 2c/(1 + sqrt(1 - 4c^2)) of r = c/(1 - c r), for c < 1/2,
    and its slope :math:`d\ln r^*/d\ln c = 1 + 4c^2/(S(1 + S))` with :math:`S = \sqrt{1 - 4c^2}`
    (guarded: at c >= 1/2 no fixed point exists, and the caller flags the profile)."""
    c = jnp.minimum(jnp.exp(log_c), 0.5)
    root = jnp.sqrt(jnp.maximum(1.0 - 4.0 * c * c, 0.0))
    live = root > 0
    slope = jnp.where(live, 1.0 + 4.0 * c * c / jnp.where(live, root * (1.0 + root), 1.0), 1.0)
    return log_c + jnp.log(2.0) - jnp.log1p(root), slope


def _ratio_step(r_next, cj, one):
    """One layer of the primal recursion: ``(r_j, q_j, 1/(1 - q_j))``, one division per layer."""
    q = cj * r_next
    inv = 1.0 / (1.0 - jnp.minimum(q, one))
    return cj * inv, q, inv


def _flags(q_max, mono, c, q):
    """The running maxima of ``q_j`` and ``c_j + q_j`` behind the existence and monotonicity flags,
    updated with the layers of ``c`` and ``q`` (leading layer axis, or one layer)."""
    if q.ndim > jnp.ndim(q_max):
        return (jnp.maximum(q_max, jnp.max(q, axis=0)),
                jnp.maximum(mono, jnp.max(jnp.expand_dims(c, -1) + q, axis=0)))
    return jnp.maximum(q_max, q), jnp.maximum(mono, c + q)


def _ratio_recursion(log_c, x_last):
    r"""Backward recursion ln r_j = ln c_j - ln(1 - c_j r_{j+1}) for j = M..1, any couplings.

    ``log_c``: shape (M,), ``ln c_j`` for j = 1..M; ``x_last``: shape (B,), ``ln r_{M+1}`` for B
    closures at once. Runs in linear space: ``q_j = c_j r_{j+1}``, ``r_j = c_j / (1 - q_j)``;
    the logarithms :math:`\ln r_j = \ln c_j - \ln(1 - q_j)` are taken afterwards, vectorised.
    Underflow is harmless: ``r`` enters only through ``q`` and ``q`` only through ``log1p(-q)``,
    so a ``q`` below the float range is exactly 0 there. Where ``q_j >= 1`` (no positive
    solution) it is clamped below 1 so that everything stays finite, and flagged. Returns
    ``(x, ok, monotone)``: x of shape (M, B); ok (B,) whether every ``1 - c_j r_{j+1}`` was
    positive; monotone (B,) whether every ratio ``r_j`` is below 1 (``c_j + q_j < 1``).
    Used (without derivatives) by the coupled closure; the symmetric model has its own
    geometric-coupling version with an adaptive tail, :func:`_symmetric_ratios`.
    """
    one = _below_one(log_c.dtype)

    def step(r_next, cj):
        r, q, _ = _ratio_step(r_next, cj, one)
        return r, q

    c = jnp.exp(log_c)
    _, q = jax.lax.scan(step, jnp.exp(x_last), c, reverse=True)
    zero = jnp.zeros_like(x_last)
    q_max, mono = _flags(zero, zero, c, q)
    x = log_c[:, None] - jnp.log1p(-jnp.minimum(q, one))
    return x, q_max < one, mono < 1.0


# --- the symmetric model: couplings c_j = s exp(-j / lam), adaptive tail, tangent coefficients


def _tail_length(log_s, inv_lam, k, cap):
    r"""Tail layers needed below layer ``k`` for the two closures to agree to rounding.

    With :math:`c_j = e^{\ln s - j/\lambda}` decreasing and :math:`c_{k+1} < 1/2`, a tail of
    ``T`` layers closed at :math:`M + 1 = k + T + 1` by ``r = 0`` or by :math:`r^*(c_{M+1})
    \le 2 c_{M+1}` brackets the exact ratio, and the map :math:`r_{j+1} \mapsto r_j` has slope
    :math:`r_j^2 \le r^*(c_j)^2 \le 4 c_j^2` in between. So the bracket width at layer ``k + 1``
    is at most :math:`2c_{M+1}\prod_{j=k+1}^{M} 4c_j^2 / c_{k+1}` in :math:`\ln r_{k+1}`:
    :math:`\ln(\cdot) \le \ln 2 + 2T\ln(2c_k) - T(T+2)/\lambda`. Returns the smallest ``T``
    (plus one) that puts this below :math:`\varepsilon^2`, or ``cap`` where the bound does not
    apply or asks for more. Solved in closed form (a quadratic in T).

    The bound is used only where every layer is weak, :math:`c_1 < 1/2`. Then
    :math:`r_{j+1} \le r^*(c_j) \le 2c_j` gives :math:`q_j \le 1/2`, i.e. :math:`w_j \le 1`: the
    bracket can only shrink on its way up to the wall, and every requested :math:`\ln v_n` agrees
    with the infinitely deep solid to :math:`k\varepsilon^2`, far below rounding. Where some layer
    has :math:`c_j \ge 1/2` the head can amplify the bracket without a bound known in advance, and
    the full ``cap`` is used (the reported ``truncation_error`` is a rigorous bound either way).
    """
    dtype = log_s.dtype
    log2 = jnp.log(jnp.asarray(2.0, dtype))
    ell = log2 + log_s - k * inv_lam  # ln(2 c_k)
    qa, qb = inv_lam, 2.0 * (inv_lam - ell)
    qc = 2.0 * jnp.log(jnp.asarray(jnp.finfo(dtype).eps, dtype)) - log2  # < 0
    disc = jnp.sqrt(qb * qb - 4.0 * qa * qc)
    pos = qb > 0
    # the positive root of qa T^2 + qb T + qc, in its cancellation-free form on either side
    up = qa > 0
    t = jnp.where(pos, -2.0 * qc / jnp.where(pos, qb + disc, 1.0),
                  (disc - qb) / jnp.where(~pos & up, 2.0 * qa, 1.0))
    weak = log2 + log_s - inv_lam < 0.0  # 2 c_1 < 1: then 2 c_j < 1 at every layer
    usable = weak & (pos | up) & jnp.isfinite(t)
    t = jnp.where(usable, jnp.minimum(jnp.ceil(t) + 1.0, cap), cap)
    return jnp.maximum(t, 1.0).astype(jnp.int32)


def _sym_step(state, cj, jf, one):
    r"""One layer for all closures, with the tangent's coefficients: ``x_j`` depends on
    :math:`\ln s` and :math:`1/\lambda` through :math:`\ln c_j = \ln s - j/\lambda`, so
    :math:`\dot x_j = a_j\,\dot{\ln s} + b_j\,\dot{(1/\lambda)}` with
    :math:`a_j = (1 + w_j) + w_j a_{j+1}`, :math:`b_j = -(1 + w_j) j + w_j b_{j+1}`,
    :math:`w_j = q_j/(1 - q_j)` (zero where ``q_j`` was clamped). ``state`` is
    ``(r, a, b)`` of layer ``j + 1``; returns that of layer ``j`` and ``q_j``."""
    r_next, a_next, b_next = state
    r, q, inv = _ratio_step(r_next, cj, one)
    w = jnp.where(q < one, q * inv, 0.0)
    a = (1.0 + w) + w * a_next
    b = w * b_next - (1.0 + w) * jf
    return (r, a, b), q


def _symmetric_pass(log_s, inv_lam, k, wall, t):
    """Layers ``k + t .. 1`` from the closure(s) at ``k + t + 1``; ``t`` may differ per member
    (a ``while_loop`` over the tail, whose per-layer outputs are not kept, then a ``scan`` over
    the ``k`` requested layers). Returns ``(x, a, b, q_max, mono, tail_ok)``, each (k, B) or
    (B,)."""
    dtype = log_s.dtype
    one = _below_one(dtype)
    depth = k + t + 1
    log_c_end = log_s - depth * inv_lam
    zero = jnp.zeros((), dtype)
    if wall:  # r = 0 at the wall
        r0 = a0 = b0 = zero[None]
        tail_ok = jnp.asarray(True)
    else:  # r = 0 and r = r*(c_{M+1}): the bracket
        x_star, slope = _tail_log_ratio(log_c_end)
        r0 = jnp.stack([zero, jnp.exp(x_star)])
        a0 = jnp.stack([zero, slope])
        b0 = jnp.stack([zero, -slope * depth])
        tail_ok = log_c_end < jnp.log(jnp.asarray(0.5, dtype))
    flags = jnp.zeros_like(r0)

    def tail_step(carry):  # the flags are carried: the tail's layers are not kept
        j, state, q_max, mono = carry
        jf = j.astype(dtype)
        cj = jnp.exp(log_s - jf * inv_lam)
        state, q = _sym_step(state, cj, jf, one)
        return (j - 1, state, *_flags(q_max, mono, cj, q))

    _, state, q_max, mono = jax.lax.while_loop(lambda c: c[0] > k, tail_step,
                                               (k + t, (r0, a0, b0), flags, flags))
    jh = jnp.arange(1, k + 1, dtype=dtype)
    log_c = log_s - jh * inv_lam
    c = jnp.exp(log_c)

    def head_step(state, xs):  # the flags are reduced afterwards, over all k layers at once
        state, q = _sym_step(state, *xs, one)
        return state, (q, state[1], state[2])

    _, (q, a, b) = jax.lax.scan(head_step, state, (c, jh), reverse=True)
    q_max, mono = _flags(q_max, mono, c, q)
    x = log_c[:, None] - jnp.log1p(-jnp.minimum(q, one))
    return x, a, b, q_max, mono, tail_ok


def _symmetric_solve(log_s, inv_lam, k, tail, wall):
    """:func:`_symmetric_pass` with the tail that :func:`_tail_length` asks for (all ``tail``
    layers, ending at the wall, with ``wall``)."""
    t = jnp.asarray(tail, jnp.int32) if wall else _tail_length(log_s, inv_lam, k, tail)
    return _symmetric_pass(log_s, inv_lam, k, wall, t)


@functools.partial(jax.custom_jvp, nondiff_argnums=(2, 3, 4))
def _symmetric_ratios(log_s, inv_lam, k, tail, wall):
    r"""``ln r_1 .. ln r_k`` of the symmetric model for each closure, shape (k, B), and the flags
    ``(ok, monotone, tail_ok)``: every :math:`1 - c_j r_{j+1} > 0`, every :math:`r_j < 1`, and
    :math:`c_{M+1} < 1/2` at the truncation point. ``tail`` (static) is the most layers computed
    below layer ``k`` (with ``wall``: exactly that many, ending at the wall)."""
    x, _, _, q_max, mono, tail_ok = _symmetric_solve(log_s, inv_lam, k, tail, wall)
    return x, jnp.all(q_max < _below_one(x.dtype)), jnp.all(mono < 1.0), tail_ok


@_symmetric_ratios.defjvp
def _symmetric_ratios_jvp(k, tail, wall, primals, tangents):
    """Exact tangent from the coefficients carried in the primal scan: a linear map of the two
    input tangents with constant coefficients, so reverse mode transposes it for free."""
    x, a, b, q_max, mono, tail_ok = _symmetric_solve(*primals, k, tail, wall)
    ds, dl = tangents
    flags = (jnp.all(q_max < _below_one(x.dtype)), jnp.all(mono < 1.0), tail_ok)
    no_tangent = tuple(np.zeros(jnp.shape(f), jax.dtypes.float0) for f in flags)
    return (x, *flags), (a * ds + b * dl, *no_tangent)


#: the most layers whose running sum is one matrix product (see :func:`_log_v_from_ratios`)
_SUM_AS_PRODUCT = 256


def _log_v_from_ratios(x, log_v0):
    r"""ln v_n for n = 0..M from ln r_1..ln r_M (shape (M, ...)):
    :math:`\ln v_n = \ln v_0 + \sum_{k \le n} \ln r_k`.

    Up to ``_SUM_AS_PRODUCT`` layers the running sum is one product with the strictly lower
    triangle of ones, ``L (M+1 x M) @ x``: one kernel, where an associative scan is ~20 small
    kernels, each compiled on its own by XLA:CPU (benchmarks/DESIGN.md, "A running sum as one
    product"), and no slower to run at these sizes. Its O(M^2) work is why longer profiles keep the scan (log depth, pairwise rounding);
    ``jnp.cumsum`` lowers to an O(M^2) ``reduce_window`` on CPU either way.

    The product sums the finite terms; counts of the non-finite ones (ride-along columns of the
    same product) give what a running sum of IEEE numbers gives: ``-inf`` (or ``inf``) from the
    first such term on, NaN from a NaN or from both infinities on (``0 * inf`` would spread a
    NaN to every layer). The tangent is the running sum of the tangents of the finite terms: 0 at
    a non-finite entry (the scan gave NaN or infinity there)."""
    m = x.shape[0]
    if m <= _SUM_AS_PRODUCT:
        lower = jnp.tril(jnp.ones((m + 1, m), x.dtype), -1)
        finite = jnp.isfinite(x)
        terms = [jnp.where(finite, x, 0.0), x == -jnp.inf, x == jnp.inf, jnp.isnan(x)]
        sums = jnp.tensordot(lower, jnp.stack([t.astype(x.dtype) for t in terms], axis=-1), axes=1,
                             precision=jax.lax.Precision.HIGHEST)
        total, neg, pos, nan = (sums[..., i] for i in range(4))
        total = jnp.where(neg > 0, -jnp.inf, jnp.where(pos > 0, jnp.inf, total))
        return log_v0 + jnp.where((nan > 0) | ((neg > 0) & (pos > 0)), jnp.nan, total)
    zero = jnp.zeros_like(x[:1])
    return log_v0 + jnp.concatenate([zero, jax.lax.associative_scan(jnp.add, x, axis=0)], axis=0)


def _softplus(x):
    return jnp.logaddexp(x, 0.0)


# ----------------------------------------------------------------------------- coupled closure


def _coupled_residual(x, lam, lam_star):
    r"""Residuals F_n, n = 0..M-1, of J_{n,n+1} = 0 written in the log ratios x_k = ln r_k.

    From (vcouette1), :math:`s\phi_k = c_k = r_k/(1 + r_k r_{k+1})`; (flux) with J = 0 gives
    :math:`\ln\phi_{n+1} - \ln\phi_n = -1/\lambda + \ln(1 + E t_n) - \ln(1 + t_n/E)`, with
    :math:`E = e^{1/\lambda}` and :math:`t_n = v_{n+2}/v_{n-1}` (:math:`t_0 = r_1 r_2` since
    :math:`v_{-1} = v_0`). Row n involves x_n, x_{n+1}, x_{n+2}: the Jacobian is tridiagonal.
    The two layers past the grid are a wall (r = 0).
    """
    pad = jnp.full((2,), _PAD_LOG, x.dtype)
    xe = jnp.concatenate([x, pad])  # x_1 .. x_{M+2}
    # ln(s phi_k) = x_k - ln(1 + r_k r_{k+1}), k = 1..M
    log_sphi = xe[:-2] - _softplus(xe[:-2] + xe[1:-1])
    log_phi = log_sphi + 1.0 / lam_star  # ln s = -1/lam_star
    log_phi = jnp.concatenate([jnp.zeros((1,), x.dtype), log_phi])  # phi_0 = 1
    # ln t_n: n = 0 -> x_1 + x_2 ; n >= 1 -> x_n + x_{n+1} + x_{n+2}
    log_t0 = xe[0] + xe[1]
    log_tn = xe[:-2] + xe[1:-1] + xe[2:]
    log_t = jnp.concatenate([log_t0[None], log_tn[:-1]])
    inv_lam = 1.0 / lam
    g = -inv_lam + _softplus(inv_lam + log_t) - _softplus(log_t - inv_lam)
    return (log_phi[1:] - log_phi[:-1]) - g, log_phi


def _tridiagonal_of(linear_fn, m, dtype):
    """Extract the three diagonals of a tridiagonal linear map by three coloured probes."""
    idx = jnp.arange(m)
    seeds = jnp.stack([(idx % 3 == k).astype(dtype) for k in range(3)])
    cols = jax.vmap(linear_fn)(seeds)  # (3, m): cols[k, i] = sum_{j = k mod 3} J_ij
    d = cols[idx % 3, idx]
    du = jnp.where(idx < m - 1, cols[(idx + 1) % 3, idx], 0.0)
    dl = jnp.where(idx > 0, cols[(idx - 1) % 3, idx], 0.0)
    return dl, d, du


def _gtsv(dl, d, du, b):
    """Solve the tridiagonal system ``A x = b`` by Gaussian elimination with partial pivoting.

    ``dl[i] = A[i, i-1]`` (``dl[0]`` unused), ``d[i] = A[i, i]``, ``du[i] = A[i, i+1]``
    (``du[-1]`` unused). The algorithm of LAPACK's ``dgtsv`` (row interchanges create a second
    superdiagonal), written as two ``lax.scan`` passes of plain arithmetic, so the program holds
    no custom call: under ``vmap`` it is elementwise work on the batch. Why not
    ``jax.lax.linalg.tridiagonal_solve``: on the CPU it is a LAPACK custom call, and batched
    coupled fits that ran it from two threads at once hung in XLA:CPU's thread pool (issue 39).
    A zero pivot gives a non-finite solution, as LAPACK's ``info > 0`` does there (NaN)."""
    m = d.shape[0]
    if m == 1:
        return b / d
    # the carried row i holds entries at columns i (p) and i+1 (q) and its right-hand side s
    nxt = (dl[1:], d[1:], jnp.concatenate([du[1:-1], jnp.zeros((1,), d.dtype)]), b[1:])

    def eliminate(carry, row):
        p, q, s = carry
        a, bb, c, r = row  # row i+1: columns i, i+1, i+2
        keep = jnp.abs(p) >= jnp.abs(a)  # no interchange: row i is the pivot row
        fact = jnp.where(keep, a / p, p / a)
        u = (jnp.where(keep, p, a), jnp.where(keep, q, bb), jnp.where(keep, 0.0, c),
             jnp.where(keep, s, r))
        carry = (jnp.where(keep, bb - fact * q, q - fact * bb), jnp.where(keep, c, -fact * c),
                 jnp.where(keep, r - fact * s, s - fact * r))
        return carry, u

    (p_last, _, s_last), (up, uq, uw, us) = jax.lax.scan(eliminate, (d[0], du[0], b[0]), nxt)
    x_last = s_last / p_last

    def substitute(carry, row):
        x1, x2 = carry  # x_{i+1}, x_{i+2}
        p, q, w, s = row
        x = (s - q * x1 - w * x2) / p
        return (x, x1), x

    _, xs = jax.lax.scan(substitute, (x_last, jnp.zeros((), d.dtype)), (up, uq, uw, us), reverse=True)
    return jnp.concatenate([xs, x_last[None]])


def _tridiagonal_solve(linear_fn, b):
    dl, d, du = _tridiagonal_of(linear_fn, b.shape[0], b.dtype)
    return _gtsv(dl, d, du, b)


def _newton(residual_fn, x0):
    """Damped Newton with backtracking on ||F||, tridiagonal linear solves; bounded steps."""
    dtype = x0.dtype
    tol = 64.0 * jnp.finfo(dtype).eps

    def norm(f):
        return jnp.max(jnp.abs(f))

    def cond(state):
        _, fn, k, stalled = state
        return (fn > tol) & (k < _NEWTON_MAX_STEPS) & ~stalled

    def body(state):
        x, fn, k, _ = state
        f, lin = jax.linearize(residual_fn, x)
        dx = -_tridiagonal_solve(lin, f)
        dx = jnp.where(jnp.isfinite(dx), dx, 0.0)
        dx = dx * jnp.minimum(1.0, 4.0 / jnp.maximum(jnp.max(jnp.abs(dx)), 1e-30))

        def ls_cond(c):
            alpha, fnew, j = c
            return (~(fnew < fn) | ~jnp.isfinite(fnew)) & (j < _NEWTON_HALVINGS)

        def ls_body(c):
            alpha, _, j = c
            alpha = alpha * 0.5
            return alpha, norm(residual_fn(x + alpha * dx)), j + 1

        alpha0 = jnp.asarray(1.0, dtype)
        alpha, fnew, j = jax.lax.while_loop(
            ls_cond, ls_body, (alpha0, norm(residual_fn(x + dx)), 0)
        )
        improved = (fnew < fn) & jnp.isfinite(fnew)
        x_new = jnp.where(improved, x + alpha * dx, x)
        return x_new, jnp.where(improved, fnew, fn), k + 1, ~improved

    f0 = norm(residual_fn(x0))
    x, _, _, _ = jax.lax.while_loop(cond, body, (x0, f0, 0, jnp.asarray(False)))
    return x


def _solve_coupled(x0, lam, lam_star):
    def f(x):
        return _coupled_residual(x, lam, lam_star)[0]

    def solve(fn, guess):
        return _newton(fn, guess)

    def tangent_solve(g, y):
        return _tridiagonal_solve(g, y)

    return jax.lax.custom_root(f, x0, solve, tangent_solve)


# ----------------------------------------------------------------------------- core


def _core(n, lam, lam_star, log_v0, *, fidelity, m, wall, n_layers):
    """Profile on layers 1..m (static m), gathered at the integer layers ``n < n_layers``."""
    dtype = jnp.result_type(lam, lam_star, log_v0, 0.0)
    lam, lam_star, log_v0 = (jnp.asarray(p, dtype) for p in (lam, lam_star, log_v0))
    nf = n.astype(dtype)
    zero = jnp.zeros((), dtype)
    phi_exp = jnp.exp(-nf / lam)

    if fidelity == "one_sided":
        log_v = log_v0 - nf / lam_star - nf * (nf + 1.0) / (2.0 * lam)
        return CouetteProfile(
            log_v, phi_exp, jnp.asarray(True), jnp.asarray(0), zero, zero, jnp.asarray(True)
        )

    if fidelity == "symmetric":
        # only ln r_1..ln r_K of the requested layers are kept; the deeper ones (at most `tail`,
        # as many as the bound asks for) act through the recursion
        k_head = min(m, max(n_layers - 1, 1))
        x_sym, ok_sym, mono_sym, tail_ok = _symmetric_ratios(-1.0 / lam_star, 1.0 / lam, k_head,
                                                             m - k_head, wall)
        lv = _log_v_from_ratios(x_sym, log_v0)  # (k_head + 1, B)
        lv_mid = 0.5 * (lv[:, 0] + lv[:, -1])
        half_width = 0.5 * jnp.abs(lv[:, -1] - lv[:, 0])
        phi = phi_exp
        exists_core = ok_sym
        status_bad = jnp.asarray(1)
        residual = zero
        monotone = mono_sym  # every ratio of both closures below 1, at every computed layer
    else:  # coupled: Newton from the symmetric ratios at all m layers (no derivatives needed)
        k = jnp.arange(1, m + 1, dtype=dtype)
        log_c = jax.lax.stop_gradient(-1.0 / lam_star - k / lam)  # ln c_k = ln s - k / lam
        log_c_next = jax.lax.stop_gradient(-1.0 / lam_star - (m + 1.0) / lam)
        if wall:
            closures = jnp.full((1,), _PAD_LOG, dtype)  # r_N = 0 at the wall (N = m + 1)
        else:
            closures = jnp.stack([jnp.asarray(_PAD_LOG, dtype), _tail_log_ratio(log_c_next)[0]])
        x_sym, ok_sym, _ = _ratio_recursion(log_c, closures)
        tail_ok = jnp.asarray(True) if wall else (log_c_next < jnp.log(jnp.asarray(0.5, dtype)))
        x0 = jax.lax.stop_gradient(x_sym[:, 0])
        x = _solve_coupled(x0, lam, lam_star)
        f, log_phi = _coupled_residual(x, lam, lam_star)
        residual = jnp.max(jnp.abs(f))
        tol = 1e3 * jnp.finfo(dtype).eps
        converged = (residual < tol) & jnp.all(jnp.isfinite(x)) & jnp.all(ok_sym)
        lv_mid = _log_v_from_ratios(x, log_v0)
        # truncation bound: symmetric bracket at the converged coupling c_k = s phi_k
        if wall:
            half_width = jnp.zeros_like(lv_mid)
        else:
            lc = jax.lax.stop_gradient(log_phi[1:] - 1.0 / lam_star)
            xb, _, _ = _ratio_recursion(lc, closures)
            lvb = _log_v_from_ratios(xb, log_v0)
            half_width = 0.5 * jnp.abs(lvb[:, -1] - lvb[:, 0])
        phi_grid = jnp.exp(log_phi)
        safe_n = jnp.clip(n, 0, m)
        phi = jnp.where(n <= m, phi_grid[safe_n], phi_grid[-1] * jnp.exp(-(nf - m) / lam))
        exists_core = converged
        status_bad = jnp.asarray(3)
        monotone = jnp.all(jnp.diff(lv_mid) < 0)

    safe_n = jnp.clip(n, 0, lv_mid.shape[0] - 1)
    behind_wall = n > m if wall else jnp.zeros(n.shape, bool)
    log_v = jnp.where(behind_wall, -jnp.inf, lv_mid[safe_n])
    trunc = jnp.max(jnp.where(behind_wall, 0.0, half_width[safe_n]), initial=0.0)
    trunc_tol = jnp.sqrt(jnp.finfo(dtype).eps)
    localized = tail_ok & (trunc < trunc_tol) & jnp.all(jnp.isfinite(lv_mid))
    status = jnp.where(~exists_core, status_bad, jnp.where(~localized, 2, 0))
    exists = status == 0
    if fidelity == "coupled":
        status = jnp.where(~jnp.all(ok_sym) & ~converged, 1, status)
    return CouetteProfile(log_v, phi, exists, status, trunc, residual, jnp.asarray(monotone))


_core_jit = jax.jit(_core, static_argnames=("fidelity", "m", "wall", "n_layers"))


def _is_concrete(*xs):
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def _layers_like(n) -> bool:
    """Whether ``n`` is read by NumPy as numbers (an int, a float or an array of them)."""
    if isinstance(n, (bool, np.bool_, str, bytes)) or n is None:
        return False
    try:
        kind = (n.dtype if isinstance(n, (jax.Array, np.ndarray, np.generic)) else np.asarray(n).dtype).kind
    except Exception:  # a ragged list, an object NumPy cannot read
        return False
    return kind in "iuf"


def profile(
    n,
    *,
    lam,
    lam_star,
    log_v0=0.0,
    fidelity: str = "one_sided",
    wall_at: int | None = None,
    n_layers: int | None = None,
    tail: int = _DEFAULT_TAIL,
) -> CouetteProfile:
    r"""Velocity and free-volume profile of a Couette shear cell (physics.md §1).

    Args:
        n: integer layer indices (``0`` = layer on the moving wall), any shape.
        lam: free-volume penetration depth :math:`\lambda = 1/\ln(\sigma_-/\sigma_+)` (phisol),
            in layers.
        lam_star: :math:`\lambda_* = 1/\ln(d/(\delta_*\phi_0\sigma))` (velsol), in layers.
        log_v0: :math:`\ln v_0`, the wall velocity.
        fidelity: ``"one_sided"`` (velsol), ``"symmetric"`` (vcouette1) or ``"coupled"``
            ((vcouette1) with the full (flux)); see the module docstring.
        wall_at: layer index of a stationary wall (``v = 0`` there and behind it; with
            ``coupled`` also :math:`v_{N+1} = 0`); ``None``: semi-infinite solid.
        n_layers: static number of layers ``0..n_layers-1`` computed. Defaults to
            ``max(n) + 1``; required when ``n`` is traced (under ``jit``/``vmap`` over ``n``).
        tail: most extra layers below the deepest one computed for a semi-infinite solid
            (``symmetric`` takes fewer where a bound shows that they cannot matter, see the
            module docstring); the resulting error is bounded by ``truncation_error``.

    Returns:
        :class:`CouetteProfile` with arrays shaped like ``n``.

    Raises:
        ParameterError: unknown fidelity, negative layers, non-positive ``lam``/``lam_star``.
        NoSolutionError: (eager calls only) the model has no positive decaying solution for
            these parameters. Under ``jit``/``vmap`` the result's ``exists``/``status`` say so.
    """
    if not isinstance(fidelity, str) or fidelity not in FIDELITIES:
        shown = safe(repr(fidelity), 40) if isinstance(fidelity, str) else _what(fidelity)
        raise ParameterError(f"unknown fidelity {shown}; choose one of {FIDELITIES}")
    for name, value in (("lam", lam), ("lam_star", lam_star), ("log_v0", log_v0)):
        _check_real(name, value)
    wall_at = _whole("wall_at", wall_at, allow_none=True)
    n_layers = _whole("n_layers", n_layers, 0, allow_none=True)
    tail = _whole("tail", tail)
    n_np = None if isinstance(n, jax.core.Tracer) else np.asarray(n) if _layers_like(n) else None
    if n_np is None and not isinstance(n, jax.core.Tracer):
        raise ParameterError(f"n must be integer layer indices (an int or an array of ints), got {_what(n)}.")
    if n_np is not None:
        if not np.issubdtype(n_np.dtype, np.integer):
            if np.any(n_np != np.round(n_np)):
                raise ParameterError("layer indices n must be integers")
            n_np = n_np.astype(np.int64)
        if n_layers is None:
            n_layers = int(np.max(n_np, initial=0)) + 1
        if n_np.size and n_np.min() < 0:
            raise ParameterError("layer indices n must be >= 0 (n = 0 is the moving wall layer)")
        if n_np.size and n_np.max() >= n_layers:
            raise ParameterError(f"layer index {int(n_np.max())} >= n_layers = {n_layers}")
        n = jnp.asarray(n_np, dtype=jnp.int32)
    else:
        if n_layers is None:
            raise ParameterError("n is traced: pass the static n_layers (number of layers computed)")
        if not jnp.issubdtype(n.dtype, jnp.integer):
            n = n.astype(jnp.int32)
    n_layers = int(n_layers)
    if wall_at is not None:
        wall_at = int(wall_at)
        if wall_at < 2:
            raise ParameterError(f"wall_at = {wall_at}: the stationary wall must be at layer >= 2")
        m = wall_at - 1
    else:
        if tail < 1:
            raise ParameterError(f"tail = {tail} must be >= 1")
        m = max(n_layers - 1, 1) + int(tail)
    if _is_concrete(lam, lam_star):
        for name, val in (("lam", lam), ("lam_star", lam_star)):
            if np.any(~(np.asarray(val) > 0)):
                raise ParameterError(f"{name} = {val} must be positive and finite")
    out = _core_jit(n, lam, lam_star, log_v0, fidelity=fidelity, m=m, wall=wall_at is not None,
                    n_layers=n_layers)
    if _is_concrete(out.status, lam, lam_star, log_v0):
        status = np.asarray(out.status)
        if np.any(status != 0):
            code = int(status[status != 0].flat[0])
            raise NoSolutionError(
                f"Couette {fidelity} model, lam = {np.asarray(lam)}, lam_star = "
                f"{np.asarray(lam_star)}, s = exp(-1/lam_star) = "
                f"{np.exp(-1.0 / np.asarray(lam_star, float))}: {STATUS[code]}"
            )
    return out
