r"""Completely fluidized phase on an inclined plane: Bagnold profile, flow rule, h_stop families.

This is the avalanche half of Tkachenko & Putkaradze (docs/physics.md §2). Every function is
pure JAX: it works under ``jit``, ``vmap`` and ``grad``, in float64 and float32 (the result dtype
follows the inputs; Python numbers are weakly typed and do not promote). Angles are in radians.

Model
-----
Force-chain buckling (paper (taub)) gives a shear rate ``alpha / tau_b`` with ``alpha = d/xi``;
with ``f ~ sigma d^2`` this is the paper's (dzv)

.. math:: (\partial_z v)^2 = \sigma_{zx} d^3 / (m\,\xi^2).

**Misprint fix:** the paper prints ``xi`` (not ``xi^2``) in the denominator of (dzv). Only
``xi^2`` is dimensionally consistent, follows from the sentence before it, and reproduces
(velip) and (master) (physics.md §2). This module implements ``xi^2``.

With ``sigma_zx = rho g (h - z) sin(theta)`` and a packing factor ``c = rho d^3/m`` (absorbed in
``amplitude``) integration from the no-slip base ``v(0) = 0`` gives the Bagnold profile

.. math:: v(z) = A\,\tfrac23\,F(\theta)\,\sqrt{g}\,\bigl(h^{3/2} - (h-z)^{3/2}\bigr)/\xi,

``F = sqrt(sin theta)`` for the consistent derivation, ``sin theta`` as printed in (velip), and
``1`` as in (master). Its depth average is ``(3/5) v(h)``, so
``u_mean / sqrt(g h) = (2/5) A F(theta) h / xi``: the master curve (master). Identifying ``xi``
with Pouliquen's ``h_stop(theta)`` (same length unit) gives the flow rule
``Fr = beta h / h_stop(theta)`` (with ``F = 1`` and the ``"gh"`` convention, ``beta = 2A/5``).

h_stop families (the names of the parameters are API)
-----------------------------------------------------
=============  ====================  =====================================================
family         parameters            h_stop(theta), with t = tan(theta)
=============  ====================  =====================================================
exponential    mu_1, mu_2, A         A ln((mu_2 - mu_1)/(t - mu_1))      (Pouliquen 1999)
rational       mu_1, mu_2, L         L (mu_2 - t)/(t - mu_1)   (Forterre & Pouliquen 2003)
power          mu_0, xi_0, nu        xi_0 (t - mu_0)^(-nu)   (granular fluidity: nu = 1/2)
=============  ====================  =====================================================

``A``, ``L`` and ``xi_0`` are lengths (the unit of ``h``). The paper's jamming point ``mu_0``,
where ``xi`` diverges, is ``mu_1`` of the exponential and rational formulas. For
``t <= mu_1`` (``mu_0``) no layer flows: ``h_stop = +inf``. For ``t >= mu_2`` every layer
flows: ``h_stop = 0`` (the formulas would turn negative; no steady flow exists there, the layer
accelerates, and ``froude`` returns ``+inf``). The same families with their own parameters give
the upper, onset branch ``h_start(theta) >= h_stop(theta)`` of the hysteresis (physics.md §2).

Laws of the literature (physics.md §2.1-§2.4)
---------------------------------------------
* Offset flow rule ``Fr = beta h / h_stop - Gamma`` (Forterre & Pouliquen 2003; Weinhart et al.
  2012): :func:`froude` and :func:`collapse_residuals` take ``Gamma`` (absent or 0: the
  proportional rule, bit for bit).
* Onset curve tied to h_stop (Pouliquen & Forterre 2002): ``mu_start(h) = mu_stop(h) + mu_3 -
  mu_1`` for every family, one parameter ``mu_3 = tan delta_3``: :func:`h_start_tied`,
  :func:`tied_start_parameters`. :func:`h_start` is the free onset law (its own parameters).
* mu(I) (Jop, Forterre & Pouliquen 2005, 2006): :func:`mu_of_I`, :func:`inertial_number`,
  :func:`froude_mu_of_I`; with ``"gh_cos"`` the rational flow rule is mu(I) exactly, with
  ``I_0 = 2.5 beta d / (sqrt(phi) L)`` (:func:`i0_from_flow_rule`).
* The profile tied to the flow rule (the collapse in one fit): :func:`tied_xi`, the ``xi`` whose
  Bagnold depth average is the rule's Froude number, and :func:`tied_velocity`, that profile
  (no free amplitude).

Singular points
---------------
Every singular point is guarded with a "double where" (the unsafe argument is replaced before
the singular operation, the result selected after), so values *and* gradients are finite
everywhere: at ``tan theta -> mu_1`` (``h_stop`` diverges; ``tan theta - mu_1 = 1e-12`` is
evaluated directly), at ``h -> h_stop`` (the flow rule jumps from 0 to ``beta``, as
Pouliquen's does), at ``z -> h`` (``(h - z)^{3/2}``) and above the free surface ``z > h``.
Where a quantity jumps, the derivative returned is the one-sided derivative of the branch the
point belongs to: ``h <= h_stop`` and ``z > h`` are the non-flowing branches. The same holds for
the new laws: a clipped offset line, ``tan theta <= mu_3`` of the tied onset curve and
``tan theta <= mu_s`` or ``>= mu_2`` of mu(I) are constant branches; ``I = 0`` belongs to the
flowing branch of mu(I) (its one-sided derivative ``(mu_2 - mu_s)/I_0``).
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _config
from ._errors import ParameterError

_config.ensure()

__all__ = [
    "ANGLE_FACTORS",
    "CONVENTIONS",
    "FAMILY_PARAMETERS",
    "Collapse",
    "check_hysteresis",
    "collapse",
    "collapse_residuals",
    "flows",
    "froude",
    "froude_mu_of_I",
    "froude_number",
    "h_start",
    "h_start_tied",
    "h_stop",
    "h_stop_residuals",
    "i0_from_flow_rule",
    "inertial_number",
    "mean_velocity",
    "mu_of_I",
    "theta_stop",
    "tied_start_parameters",
    "tied_velocity",
    "tied_xi",
    "velocity",
]


# --------------------------------------------------------------------------------------------
# small guarded helpers
# --------------------------------------------------------------------------------------------


def _safe(ok, x, fill=1.0):
    """First half of a double where: ``x`` where ``ok``, a harmless ``fill`` elsewhere."""
    return jnp.where(ok, x, fill)


def _pow_three_halves(x):
    """``x^{3/2}`` for ``x > 0`` and 0 for ``x <= 0``; the gradient is ``1.5 sqrt(x)`` (0 at 0)."""
    ok = x > 0
    xs = _safe(ok, x)
    return jnp.where(ok, xs * jnp.sqrt(xs), 0.0)


def _is_concrete(*values) -> bool:
    """True when no leaf of ``values`` is a JAX tracer (so Python-level checks may run)."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(values))


def _choice(table, key, what):
    """``table[key]``, or a ParameterError naming the valid choices."""
    try:
        return table[key]
    except (KeyError, TypeError):
        raise ParameterError(
            f"unknown {what} {key!r}; valid choices: {', '.join(map(repr, table))}"
        ) from None


# --------------------------------------------------------------------------------------------
# h_stop families: one table, one dispatch
# --------------------------------------------------------------------------------------------


class _Family(NamedTuple):
    names: tuple[str, ...]  # parameter names, in order
    threshold: str  # where h_stop diverges (the paper's mu_0)
    tangents: tuple[str, ...]  # the friction coefficients (shifted by the tied onset law)
    thickness: Callable  # (t, p) -> h_stop, valid for t > threshold
    tan_stop: Callable  # (h, p) -> tan(theta_stop), valid for h > 0
    tan_at_zero: Callable  # p -> tan(theta_stop(0)) (mu_2, or +inf)
    checks: tuple[tuple[str, Callable], ...]  # (message, predicate on concrete p)


_POSITIVE_MU = ("mu_2 > mu_1", lambda p: p["mu_2"] > p["mu_1"])

_FAMILIES = {
    "exponential": _Family(
        names=("mu_1", "mu_2", "A"),
        threshold="mu_1",
        tangents=("mu_1", "mu_2"),
        thickness=lambda t, p: p["A"] * jnp.log((p["mu_2"] - p["mu_1"]) / (t - p["mu_1"])),
        tan_stop=lambda h, p: p["mu_1"] + (p["mu_2"] - p["mu_1"]) * jnp.exp(-h / p["A"]),
        tan_at_zero=lambda p: p["mu_2"],
        checks=(_POSITIVE_MU, ("A > 0", lambda p: p["A"] > 0)),
    ),
    "rational": _Family(
        names=("mu_1", "mu_2", "L"),
        threshold="mu_1",
        tangents=("mu_1", "mu_2"),
        thickness=lambda t, p: p["L"] * (p["mu_2"] - t) / (t - p["mu_1"]),
        tan_stop=lambda h, p: p["mu_1"] + (p["mu_2"] - p["mu_1"]) * p["L"] / (p["L"] + h),
        tan_at_zero=lambda p: p["mu_2"],
        checks=(_POSITIVE_MU, ("L > 0", lambda p: p["L"] > 0)),
    ),
    "power": _Family(
        names=("mu_0", "xi_0", "nu"),
        threshold="mu_0",
        tangents=("mu_0",),
        thickness=lambda t, p: p["xi_0"] * jnp.exp(-p["nu"] * jnp.log(t - p["mu_0"])),
        tan_stop=lambda h, p: p["mu_0"] + jnp.exp(-jnp.log(h / p["xi_0"]) / p["nu"]),
        tan_at_zero=lambda p: jnp.inf,
        checks=(("xi_0 > 0", lambda p: p["xi_0"] > 0), ("nu > 0", lambda p: p["nu"] > 0)),
    ),
}

#: The parameter names of each h_stop family (read-only; the names are API).
FAMILY_PARAMETERS = MappingProxyType({name: fam.names for name, fam in _FAMILIES.items()})


def _family(family: str, params: dict) -> tuple[_Family, dict]:
    """Look up a family and validate its parameter names (and, when concrete, values)."""
    fam = _choice(_FAMILIES, family, "family")
    if set(params) != set(fam.names):
        raise ParameterError(
            f"family {family!r} takes parameters {', '.join(fam.names)}; got "
            f"{', '.join(sorted(params)) or 'none'}"
        )
    if _is_concrete(params):
        for message, predicate in fam.checks:
            if not np.all(np.asarray(predicate(params))):
                raise ParameterError(f"family {family!r} needs {message}; got {dict(params)}")
    return fam, params


def _thickness(theta, family: str, params: dict):
    """Guarded h_stop formula: +inf for tan theta <= threshold, clamped at 0 above mu_2."""
    fam, p = _family(family, params)
    t = jnp.tan(theta)
    mu = p[fam.threshold]
    above = t > mu
    raw = fam.thickness(_safe(above, t, mu + 1.0), p)
    hs = jnp.where(above, raw, jnp.inf)
    return jnp.where(hs > 0, hs, 0.0)


def h_stop(theta, *, family: str, **params):
    r"""Pouliquen's h_stop(theta): the thinnest layer that keeps flowing (physics.md §2).

    ``xi(tan theta)`` of (dzv)/(master) in the same length unit. With ``t = tan(theta)``:

    * ``"exponential"`` (mu_1, mu_2, A): ``h_stop = A ln((mu_2 - mu_1)/(t - mu_1))``
    * ``"rational"`` (mu_1, mu_2, L): ``h_stop = L (mu_2 - t)/(t - mu_1)``
    * ``"power"`` (mu_0, xi_0, nu): ``h_stop = xi_0 (t - mu_0)^(-nu)``

    The paper's mu_0 (jamming point, where xi diverges) is mu_1 of the first two families.
    Returns ``+inf`` for ``t <= mu_1`` (no layer flows) and ``0`` for ``t >= mu_2`` (every layer
    flows), with zero gradient there; at ``t = mu_1 + 1e-12`` value and gradient are finite.
    The divergence is ill-conditioned in ``theta`` itself: a relative rounding of tan(theta) by
    ``eps`` moves ``h_stop`` by ``eps t / (t - mu_1)``.

    Unknown ``family`` or parameter names, or (concrete) ``mu_2 <= mu_1``, non-positive
    ``A``/``L``/``xi_0``/``nu``: :class:`~granjax.ParameterError`.
    """
    return _thickness(theta, family, params)


def h_start(theta, *, family: str, **params):
    r"""The onset branch h_start(theta) of the hysteresis (physics.md §2, Daerr & Douady 1999).

    A layer at rest starts to flow only above h_start(theta) >= h_stop(theta); between the two
    curves ``xi`` has two branches (infinite at rest, finite when flowing). Same families and
    formulas as :func:`h_stop`, with the onset curve's own, free parameters (the ``"free"`` onset
    law: three parameters of its own). For the onset curve tied to h_stop (Pouliquen & Forterre
    2002: one parameter of its own) see :func:`h_start_tied`. Use :func:`check_hysteresis` to
    reject pairs with h_start < h_stop.
    """
    return _thickness(theta, family, params)


def tied_start_parameters(family: str, *, mu_3, **stop_params) -> dict:
    r"""The free-law parameters of the onset curve tied to h_stop (physics.md §2.2).

    Pouliquen & Forterre (2002), J. Fluid Mech. 453, 133 (their mu_stop and mu_start): the
    onset curve is the stopping curve shifted in friction, with the same length and span,

    .. math:: \mu_\mathrm{start}(h) = \mu_\mathrm{stop}(h) + \mu_3 - \mu_1,

    ``mu_3 = tan(delta_3)`` and ``mu_1`` the family's threshold (``mu_0`` for the power law).
    Every friction coefficient of the family moves by ``mu_3 - mu_1``; the threshold becomes
    ``mu_3`` exactly, lengths and exponents stay. So the tied law *is* the free law at these
    parameters (``h_start(theta, family=family, **tied_start_parameters(...))``,
    ``theta_stop(h, ...)`` with them is the onset angle theta_start(h)):

    * exponential, rational: ``{mu_1: mu_3, mu_2: mu_2 + mu_3 - mu_1, A or L}``
    * power: ``{mu_0: mu_3, xi_0, nu}``

    ``stop_params`` are the h_stop family's parameters. Concrete ``mu_3 < mu_1`` (an onset curve
    below the stopping curve) raises :class:`~granjax.ParameterError`.
    """
    fam, p = _family(family, stop_params)
    threshold = p[fam.threshold]
    if _is_concrete(mu_3, threshold) and not np.all(np.asarray(mu_3 >= threshold)):
        raise ParameterError(
            f"the tied h_start law needs mu_3 >= {fam.threshold} (h_start >= h_stop); got "
            f"mu_3={mu_3}, {fam.threshold}={threshold}"
        )
    shift = mu_3 - threshold
    return {
        k: mu_3 if k == fam.threshold else (v + shift if k in fam.tangents else v)
        for k, v in p.items()
    }


def h_start_tied(theta, *, family: str, mu_3, **stop_params):
    r"""h_start(theta) tied to h_stop by one parameter ``mu_3 = tan(delta_3)`` (physics.md §2.2).

    Pouliquen & Forterre (2002): ``mu_start(h) = mu_stop(h) + mu_3 - mu_1``, i.e. a layer at
    rest starts at ``tan theta = tan theta_stop(h) + tan delta_3 - tan delta_1``. Inverting,

    .. math:: h_\mathrm{start}(\theta) = h_\mathrm{stop}\bigl(\tan\theta - (\mu_3 - \mu_1)\bigr),

    the h_stop family (``stop_params``: its parameters) evaluated at the shifted friction: e.g.
    exponential ``A ln((mu_2 - mu_1)/(tan theta - mu_3))``, rational
    ``L (mu_2 + mu_3 - mu_1 - tan theta)/(tan theta - mu_3)``, power
    ``xi_0 (tan theta - mu_3)^(-nu)``. ``+inf`` for ``tan theta <= mu_3``, ``0`` for
    ``tan theta >= mu_2 + mu_3 - mu_1``; same guards as :func:`h_stop`. Computed as
    :func:`h_start` at :func:`tied_start_parameters` (so that ``tan theta - mu_3`` is formed
    directly, well conditioned at the divergence).
    """
    return _thickness(theta, family, tied_start_parameters(family, mu_3=mu_3, **stop_params))


def theta_stop(h, *, family: str, **params):
    r"""The inverse of :func:`h_stop`: the angle at which a layer of thickness ``h`` stops.

    * ``"exponential"``: ``tan theta_stop = mu_1 + (mu_2 - mu_1) exp(-h/A)``
    * ``"rational"``: ``tan theta_stop = mu_1 + (mu_2 - mu_1) / (1 + h/L)``
    * ``"power"``: ``tan theta_stop = mu_0 + (h/xi_0)^(-1/nu)``

    For ``h <= 0`` the value at ``h = 0`` is returned (``arctan mu_2``, or ``pi/2`` for the
    power law) with zero gradient. physics.md §2.
    """
    fam, p = _family(family, params)
    positive = h > 0
    tan_theta = jnp.where(positive, fam.tan_stop(_safe(positive, h), p), fam.tan_at_zero(p))
    return jnp.arctan(tan_theta)


def check_hysteresis(theta, *, stop: dict, start: dict, points: int = 257) -> None:
    """Raise ParameterError if h_start < h_stop anywhere in the range of ``theta`` (concrete).

    ``stop`` and ``start`` are dicts ``{"family": ..., <that family's parameters>}``. The two
    curves are compared at the given angles and on ``points`` angles spanning their range (the
    fitted range). Does nothing for traced values (inside ``jit``/``vmap``/``grad``).
    """
    if not _is_concrete(theta, stop, start):
        return
    theta = np.asarray(theta, dtype=float).ravel()
    grid = np.concatenate([theta, np.linspace(theta.min(), theta.max(), points)])
    bad = np.asarray(h_start(grid, **start) < h_stop(grid, **stop))
    if bad.any():
        raise ParameterError(
            f"h_start < h_stop at theta = {np.degrees(grid[bad][0]):.6g} deg (inside the "
            f"range {np.degrees(theta.min()):.6g}..{np.degrees(theta.max()):.6g} deg): "
            f"stop={stop}, start={start}"
        )


def flows(theta, h, *, was_flowing, stop: dict, start: dict):
    """Whether a layer of thickness ``h`` at angle ``theta`` flows, given its history.

    Hysteresis (physics.md §2): a flowing layer keeps flowing while ``h > h_stop(theta)``; a
    layer at rest starts only when ``h > h_start(theta)``. ``stop`` and ``start`` are dicts
    ``{"family": name, **parameters}`` (e.g. ``{"family": "rational", "mu_1": ..., "mu_2": ...,
    "L": ...}``), passed to :func:`h_stop` and :func:`h_start`. Returns a boolean array
    (broadcast of ``theta``, ``h``, ``was_flowing``). With concrete inputs, a parameter pair with
    h_start < h_stop at these angles raises ParameterError (see :func:`check_hysteresis`).
    """
    check_hysteresis(theta, stop=stop, start=start)
    return jnp.where(was_flowing, h > h_stop(theta, **stop), h > h_start(theta, **start))


# --------------------------------------------------------------------------------------------
# Bagnold profile (dzv), (velip) and its depth average (master)
# --------------------------------------------------------------------------------------------

ANGLE_FACTORS = MappingProxyType(
    {
        "sqrt_sin": lambda s: jnp.sqrt(s),  # consistent derivation of (dzv)
        "sin": lambda s: s,  # as printed in (velip)
        "none": lambda s: jnp.ones_like(s),  # as in (master)
    }
)


def _surface_scale(h, theta, xi, amplitude, angle_factor, g):
    """``amplitude F(theta) sqrt(g) h^{3/2} / xi`` and the mask of flowing layers."""
    factor = _choice(ANGLE_FACTORS, angle_factor, "angle_factor")
    s = jnp.sin(theta)
    flowing = (s > 0) & (h > 0) & (xi > 0) & jnp.isfinite(xi) & (h > xi)
    xi_safe = _safe(flowing, xi)
    scale = amplitude * factor(_safe(flowing, s)) * jnp.sqrt(g) / xi_safe
    return scale, flowing


def _layer_shape(z, h):
    """``h^{3/2} - (h - z)^{3/2}`` and the mask ``0 <= z <= h`` of points inside the layer."""
    return (z >= 0) & (z <= h), _pow_three_halves(h) - _pow_three_halves(h - z)


def velocity(z, *, h, theta, xi, amplitude=1.0, angle_factor="sqrt_sin", g=1.0):
    r"""Bagnold velocity profile of a fully fluidized layer, paper (dzv)/(velip), physics.md §2.

    .. math:: v(z) = \mathrm{amplitude}\,\tfrac23\,F(\theta)\sqrt{g}\,
              \bigl(h^{3/2} - (h - z)^{3/2}\bigr)/\xi

    integrated from (dzv) **with xi^2** in the denominator (the paper prints xi: a misprint,
    physics.md §2), with ``sigma_zx = rho g (h - z) sin(theta)`` and the packing factor in
    ``amplitude``. ``angle_factor``: ``"sqrt_sin"`` F = sqrt(sin theta) (consistent
    derivation), ``"sin"`` F = sin theta (as printed in (velip)), ``"none"`` F = 1 (as in
    (master)). ``z`` is the height above the base (no slip at z = 0), ``h`` the thickness,
    ``xi`` the coherence length (= h_stop(theta) in the same unit, e.g. from :func:`h_stop`).

    Zero above the free surface (z > h), below the base (z < 0), and for a layer that does not
    flow: ``h <= xi``, ``xi`` infinite or non-positive, ``sin theta <= 0``. Values and gradients
    are finite everywhere; at ``z = h`` the gradient is that of the profile inside the layer.
    """
    scale, flowing = _surface_scale(h, theta, xi, amplitude, angle_factor, g)
    in_layer, shape = _layer_shape(z, h)
    return jnp.where(flowing & in_layer, (2.0 / 3.0) * scale * shape, 0.0)


def mean_velocity(*, h, theta, xi, amplitude=1.0, angle_factor="sqrt_sin", g=1.0):
    r"""Depth-averaged velocity of :func:`velocity`: (3/5) of the surface value (physics.md §2).

    .. math:: \bar u = \frac1h\int_0^h v\,dz = \mathrm{amplitude}\,\tfrac25\,F(\theta)\sqrt{g}\,
              h^{3/2}/\xi

    so ``u_mean / sqrt(g h) = (2/5) amplitude F(theta) h / xi``: the master curve (master).
    Zero for a layer that does not flow (same conditions and options as :func:`velocity`).
    """
    scale, flowing = _surface_scale(h, theta, xi, amplitude, angle_factor, g)
    return jnp.where(flowing, 0.4 * scale * _pow_three_halves(h), 0.0)


# --------------------------------------------------------------------------------------------
# Froude numbers, flow rule and master-curve collapse
# --------------------------------------------------------------------------------------------

CONVENTIONS = MappingProxyType(
    {
        "gh": lambda theta: jnp.ones_like(theta),  # Pouliquen 1999: sqrt(g h)
        "gh_cos": jnp.cos,  # Forterre & Pouliquen 2003: sqrt(g h cos theta)
    }
)


def froude_number(u, h, theta, g, convention):
    r"""Froude number of a measured depth-mean velocity ``u`` (physics.md §2).

    ``convention="gh"``: ``Fr = u / sqrt(g h)`` (Pouliquen 1999); ``"gh_cos"``:
    ``Fr = u / sqrt(g h cos theta)`` (Forterre & Pouliquen 2003). ``u``, ``h``, ``g`` in
    consistent units (e.g. m/s, m, m/s^2), ``h > 0``. Linear in ``u``, so it also converts a
    velocity uncertainty into a Froude-number uncertainty.
    """
    factor = _choice(CONVENTIONS, convention, "convention")
    return u / jnp.sqrt(g * h * factor(theta))


def _flow_line(h, theta, beta, family, params):
    """``beta h / h_stop(theta)`` without the h > h_stop cut; 0 where h_stop = inf, inf at 0."""
    hs = _thickness(theta, family, params)
    ok = jnp.isfinite(hs) & (hs > 0)
    line = beta * h / _safe(ok, hs)
    return jnp.where(ok, line, jnp.where(hs > 0, 0.0, jnp.inf)), hs


def froude(h, theta, *, beta, family: str, Gamma=0.0, **params):
    r"""Pouliquen's flow rule, with the offset of Forterre & Pouliquen (physics.md §2, §2.1).

    .. math:: \mathrm{Fr} = \beta\,h/h_\mathrm{stop}(\theta) - \Gamma
              \quad (h > h_\mathrm{stop}),\qquad 0 \text{ otherwise}

    (paper (master) for ``Gamma = 0``; the offset rule of Forterre & Pouliquen 2003, J. Fluid
    Mech. 486, 21, fitted to DEM chute flows by Weinhart et al. 2012, Granular Matter 14, 531).
    ``h_stop`` from :func:`h_stop` with ``family`` and ``params`` (``xi`` of (master) up to the
    constant ``beta``). Zero where the layer does not flow (``h <= h_stop``, including
    ``tan theta <= mu_1``), with zero gradient; the rule jumps from 0 to ``beta - Gamma`` at
    ``h = h_stop``. Where the offset line is negative (``beta h/h_stop < Gamma``: possible just
    above h_stop when ``Gamma > beta``) the rule predicts no flow and returns 0 (zero gradient)
    instead of a negative Froude number; for the published constants (``Gamma < beta``) the line
    is positive on the whole flowing branch. ``+inf`` for ``tan theta >= mu_2`` (no steady flow:
    the layer accelerates). Which Froude convention ``beta`` and ``Gamma`` belong to is the
    data's (see :func:`froude_number`). With ``Gamma = 0`` (and ``beta >= 0``) the values are
    those of the proportional rule bit for bit.
    """
    line, hs = _flow_line(h, theta, beta, family, params)
    fr = line - Gamma
    return jnp.where((h > hs) & ~(fr < 0), fr, 0.0)


def _split_beta(values: dict) -> tuple:
    """``beta``, ``Gamma`` (None when absent) and the family's parameters of ``values``."""
    if "beta" not in values:
        raise ParameterError(f"values need 'beta' and the family parameters; got {sorted(values)}")
    rest = {k: v for k, v in values.items() if k not in ("beta", "Gamma")}
    return values["beta"], values.get("Gamma"), rest


def collapse_residuals(values: dict, theta, h, u, u_err, *, family: str, g, convention: str):
    r"""Normalized residuals of the master-curve collapse, for the fit engine (physics.md §2).

    ``(Fr_measured - beta h / h_stop(theta)) / sigma_Fr`` with ``Fr_measured =
    froude_number(u, h, theta, g, convention)`` and ``sigma_Fr`` the same conversion of
    ``u_err`` (the uncertainty of ``h`` is neglected). ``values`` holds ``beta`` and the
    family's parameters (shared by all points), e.g. ``{"beta", "mu_1", "mu_2", "L"}``, and
    optionally the offset ``Gamma`` of the offset flow rule (physics.md §2.1): the model is then
    ``beta h / h_stop - Gamma``; without ``Gamma`` it is the proportional rule, bit for bit.

    Every point is a flowing layer, so the line ``beta h / h_stop - Gamma`` is used without the
    ``h > h_stop`` cut and the clip at 0 of :func:`froude` (a smooth objective when h_stop
    crosses a data point). A point at ``tan theta <= mu_1`` gets the model value ``-Gamma``;
    one at ``tan theta >= mu_2`` gets ``+inf`` (the residual is ``-inf``: keep mu_2 above the
    data's tan theta). Pure and differentiable in ``values``.
    """
    beta, gamma, params = _split_beta(values)
    measured = froude_number(u, h, theta, g, convention)
    sigma = froude_number(u_err, h, theta, g, convention)
    line, _ = _flow_line(h, theta, beta, family, params)
    if gamma is not None:
        line = line - gamma
    return (measured - line) / sigma


def h_stop_residuals(values: dict, theta, h_stop_data, h_err, *, family: str):
    r"""Normalized residuals ``(h_stop_data - h_stop(theta)) / h_err`` of an h_stop curve fit.

    ``values`` holds the family's parameters (see :data:`FAMILY_PARAMETERS`). A point at
    ``tan theta <= mu_1`` gets the model value ``+inf`` (residual ``-inf``). physics.md §2.
    """
    return (h_stop_data - h_stop(theta, family=family, **values)) / h_err


class Collapse(NamedTuple):
    """Collapsed coordinates of flow-rule data (see :func:`collapse`)."""

    h_over_h_stop: jax.Array  #: x = h / h_stop(theta)
    froude: jax.Array  #: y = measured Froude number
    model: jax.Array | None  #: the line beta * x - Gamma, or None when no beta was given


def collapse(theta, h, u, *, family: str, g, convention: str, beta=None, Gamma=0.0,
             **params) -> Collapse:
    r"""Master-curve coordinates for plotting: ``x = h / h_stop(theta)``, ``y = Fr`` (master).

    Data that obey the flow rule fall on the line ``y = beta x - Gamma`` (physics.md §2, §2.1;
    ``Gamma = 0``: the proportional rule). ``family`` and ``params`` give h_stop
    (:func:`h_stop`); ``g`` and ``convention`` the Froude number (:func:`froude_number`). With
    ``beta`` the model line is returned too (unclipped, as in :func:`collapse_residuals`). Points
    with ``tan theta <= mu_1`` get ``x = 0``.
    """
    x = _flow_line(h, theta, 1.0, family, params)[0]
    fr = froude_number(u, h, theta, g, convention)
    return Collapse(x, fr, None if beta is None else beta * x - Gamma)


# --------------------------------------------------------------------------------------------
# mu(I) rheology on an incline: the rational flow rule is its depth average (physics.md §2.3)
# --------------------------------------------------------------------------------------------


def _check_mu_of_i(mu_s, mu_2, I_0) -> None:
    if _is_concrete(mu_s, mu_2, I_0):
        if not np.all(np.asarray(mu_2 > mu_s)):
            raise ParameterError(f"mu(I) needs mu_2 > mu_s; got mu_s={mu_s}, mu_2={mu_2}")
        if not np.all(np.asarray(I_0 > 0)):
            raise ParameterError(f"mu(I) needs I_0 > 0; got I_0={I_0}")


def mu_of_I(I, *, mu_s, mu_2, I_0):
    r"""The local friction law mu(I) of Jop, Forterre & Pouliquen (2006), physics.md §2.3.

    .. math:: \mu(I) = \mu_s + \frac{\mu_2 - \mu_s}{1 + I_0/I}
              = \mu_s + (\mu_2 - \mu_s)\,\frac{I}{I + I_0}

    (Nature 441, 727, eq. 2; Jop, Forterre & Pouliquen 2005, J. Fluid Mech. 541, 167), ``I`` the
    inertial number. Evaluated in the second form, exact at ``I = 0`` (``mu_s``, with the
    one-sided derivative ``(mu_2 - mu_s)/I_0``); ``mu_2`` at ``I = +inf``; ``I < 0`` (no shear)
    gives ``mu_s`` with zero gradient. Concrete ``mu_2 <= mu_s`` or ``I_0 <= 0``:
    :class:`~granjax.ParameterError`.
    """
    _check_mu_of_i(mu_s, mu_2, I_0)
    ok = (I >= 0) & (I < jnp.inf)
    i = _safe(ok, I)
    value = mu_s + (mu_2 - mu_s) * (i / (i + I_0))
    return jnp.where(ok, value, jnp.where(I > 0, mu_2, mu_s))


def inertial_number(theta, *, mu_s, mu_2, I_0):
    r"""The inertial number of a steady uniform mu(I) flow at slope ``theta`` (physics.md §2.3).

    On an incline the stress ratio is ``tan theta`` at every depth, so ``mu(I) = tan theta``
    fixes one ``I`` for the whole layer, the inverse of :func:`mu_of_I`:

    .. math:: I(\theta) = I_0\,\frac{\tan\theta - \mu_s}{\mu_2 - \tan\theta}.

    ``0`` for ``tan theta <= mu_s`` (no flow), ``+inf`` for ``tan theta >= mu_2`` (no steady
    flow: the layer accelerates), both with zero gradient; guarded with a double where, so
    values and gradients are finite next to both points.
    """
    _check_mu_of_i(mu_s, mu_2, I_0)
    t = jnp.tan(theta)
    flowing = (t > mu_s) & (t < mu_2)
    ts = _safe(flowing, t, 0.5 * (mu_s + mu_2))
    value = I_0 * (ts - mu_s) / (mu_2 - ts)
    return jnp.where(flowing, value, jnp.where(t >= mu_2, jnp.inf, 0.0))


def _check_grains(d, solid_fraction) -> None:
    if _is_concrete(d, solid_fraction):
        if not np.all(np.asarray(d > 0)):
            raise ParameterError(f"the bead diameter d must be > 0; got d={d}")
        if not np.all((np.asarray(solid_fraction) > 0) & (np.asarray(solid_fraction) <= 1)):
            raise ParameterError(f"the solid fraction must lie in (0, 1]; got {solid_fraction}")


def froude_mu_of_I(h, theta, *, mu_s, mu_2, I_0, d=1.0, solid_fraction=0.6):
    r"""Depth-averaged Froude number of a steady uniform mu(I) flow (physics.md §2.3).

    Hydrostatic pressure ``p = phi rho_p g cos(theta) (h - z)``, ``I = gamma_dot d /
    sqrt(p/rho_p)`` constant (:func:`inertial_number`) and no slip at the base give the Bagnold
    profile ``v(z) = (2/3)(I/d) sqrt(phi g cos theta)(h^{3/2} - (h - z)^{3/2})``, whose depth
    average is

    .. math:: \mathrm{Fr} = \frac{\bar u}{\sqrt{g h\cos\theta}}
              = \tfrac25\,\sqrt{\phi}\,I(\theta)\,\frac{h}{d}

    (the ``"gh_cos"`` convention; ``d`` in the unit of ``h``, ``phi = solid_fraction``, uniform).
    No h_stop: mu(I) lets every thickness flow for ``mu_s < tan theta < mu_2``. It equals the
    rational flow rule :func:`froude` with ``mu_1 = mu_s``, the same ``mu_2`` and
    ``beta / L = 0.4 sqrt(phi) I_0 / d`` on its flowing branch (see :func:`i0_from_flow_rule`).
    """
    _check_grains(d, solid_fraction)
    return 0.4 * jnp.sqrt(solid_fraction) * inertial_number(
        theta, mu_s=mu_s, mu_2=mu_2, I_0=I_0) * (h / d)


def i0_from_flow_rule(beta, L, *, d=1.0, solid_fraction=0.6):
    r"""``I_0`` of the mu(I) law that the rational flow rule is (physics.md §2.3).

    With the ``"gh_cos"`` convention the rational family ``h_stop = L (mu_2 - t)/(t - mu_1)``
    gives ``L / h_stop = (t - mu_1)/(mu_2 - t) = I(theta)/I_0`` (``mu_s = mu_1``), so the flow
    rule ``beta h/h_stop`` is :func:`froude_mu_of_I` exactly when ``beta/L = 0.4 sqrt(phi)
    I_0/d``:

    .. math:: I_0 = \frac{5}{2}\,\frac{\beta\,d}{\sqrt{\phi}\,L}

    (derived in physics.md §2.3; Jop, Forterre & Pouliquen 2005, J. Fluid Mech. 541, 167 relate
    their mu(I) constants to Forterre & Pouliquen's flow rule). ``L`` and ``d`` in one length
    unit (``d = 1``: lengths in bead diameters); ``solid_fraction`` phi in (0, 1], uniform
    through the depth. Differentiable, so a fit's error on ``I_0`` follows by the delta method
    (``FitResult.derive``). Concrete ``d <= 0`` or phi outside (0, 1]:
    :class:`~granjax.ParameterError`.
    """
    _check_grains(d, solid_fraction)
    return 2.5 * beta * d / (jnp.sqrt(solid_fraction) * L)


# --------------------------------------------------------------------------------------------
# the profile tied to the flow rule: Pouliquen's collapse, xi proportional to h_stop (§2.4)
# --------------------------------------------------------------------------------------------


def tied_xi(h, theta, *, beta, family: str, Gamma=0.0, angle_factor="sqrt_sin",
            convention="gh", **params):
    r"""The coherence length that makes the Bagnold profile obey the flow rule (physics.md §2.4).

    :func:`mean_velocity` is ``(2/5) F(theta) sqrt(g) h^{3/2} / xi``; the flow rule says
    ``u_mean = Fr_rule sqrt(g h c(theta))`` with ``Fr_rule`` = :func:`froude` (same family
    parameters, ``beta``, ``Gamma``) and ``c = 1`` (``"gh"``) or ``cos theta`` (``"gh_cos"``).
    Equal depth averages at ``(theta, h)`` give

    .. math:: \xi = \frac{2}{5}\,\frac{F(\theta)\,h}{\mathrm{Fr_{rule}}(h, \theta)\sqrt{c(\theta)}},

    ``g`` cancels. With ``Gamma = 0`` this is ``0.4 F h_stop/(beta sqrt c)``: xi proportional
    to h_stop(theta) (with ``F = 1`` and ``"gh"``: ``0.4 h_stop / beta``), the paper's
    identification; with an offset it depends on ``h`` too. ``+inf`` where the rule predicts
    no flow (``h <= h_stop``, or a non-positive offset line), ``0`` where it gives ``+inf``
    (``tan theta >= mu_2``). ``angle_factor`` as in :func:`velocity`.

    The tied profile has no free amplitude. :func:`velocity` with this ``xi`` keeps its own cut
    ``h > xi`` (the untied model's "thinner than xi does not flow"), which differs from the
    rule's ``h > h_stop`` when ``xi != h_stop``; :func:`tied_velocity` is the tied profile with
    the rule's cut, equal to ``velocity(z, ..., xi=tied_xi(...))`` wherever ``h > xi``.
    """
    factor = _choice(ANGLE_FACTORS, angle_factor, "angle_factor")
    c = _choice(CONVENTIONS, convention, "convention")(theta)
    fr = froude(h, theta, beta=beta, family=family, Gamma=Gamma, **params)
    flowing = (fr > 0) & jnp.isfinite(fr)
    xi = 0.4 * factor(_safe(flowing, jnp.sin(theta))) * h / (_safe(flowing, fr) * jnp.sqrt(c))
    return jnp.where(flowing, xi, jnp.where(fr > 0, 0.0, jnp.inf))


def tied_velocity(z, *, h, theta, beta, family: str, Gamma=0.0, convention="gh", g=1.0,
                  **params):
    r"""The Bagnold profile tied to the flow rule, no free amplitude (physics.md §2.4).

    :func:`velocity` with ``xi`` = :func:`tied_xi`: the angle factor ``F(theta)`` cancels, and

    .. math:: v(z) = \tfrac53\,\mathrm{Fr_{rule}}(h,\theta)\,\sqrt{g\,c(\theta)}\;
              \frac{h^{3/2} - (h - z)^{3/2}}{h},

    whose depth average is ``Fr_rule sqrt(g h c)`` (c as in :func:`tied_xi`) and whose surface
    value is 5/3 of it. ``Fr_rule`` = :func:`froude` (same ``family`` parameters, ``beta``,
    ``Gamma``): the profile flows exactly where the rule does (``h > h_stop``), zero elsewhere,
    below the base and above the surface; ``+inf`` inside the layer (``0 < z <= h``) where the
    rule gives ``+inf`` (``tan theta >= mu_2``). ``g`` in the units of ``z``, ``h`` and the
    velocity (e.g. 9810 mm/s^2 for mm and mm/s). Values and gradients are finite wherever the
    value is; at ``z = h`` the gradient is that of the profile inside the layer.
    """
    c = _choice(CONVENTIONS, convention, "convention")(theta)
    fr = froude(h, theta, beta=beta, family=family, Gamma=Gamma, **params)
    flowing = (fr > 0) & jnp.isfinite(fr)
    in_layer, shape = _layer_shape(z, h)
    scale = (5.0 / 3.0) * _safe(flowing, fr) * jnp.sqrt(g * c) / _safe(flowing, h)
    steady = jnp.where(flowing & in_layer, scale * shape, 0.0)
    return jnp.where((fr > 0) & ~flowing & in_layer & (z > 0), jnp.inf, steady)
