"""Fit parameters and the smooth transforms that map bounded parameters to free internal ones.

A varying parameter ``x`` is solved for through an internal, unbounded coordinate ``u``
(MINUIT/lmfit transforms, scaled so that ``u`` is of order one at the start):

- no bounds:  ``x = s * u``
- min only:   ``x = min + s * (sqrt(u**2 + 1) - 1)``
- max only:   ``x = max - s * (sqrt(u**2 + 1) - 1)``
- both:       ``x = min + (max - min) * (sin(u) + 1) / 2``

The covariance is computed from the Jacobian with respect to ``x`` itself at the optimum, which is
the delta method through the transform (``J_u = J_x dx/du``) without its loss of precision where
``dx/du`` is small.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import ParameterError
from .._text import safe

__all__ = ["Param"]

_FREE, _LOWER, _UPPER, _BOTH = "free", "lower", "upper", "both"


def _concrete_float(value) -> float | None:
    """``float(value)`` where the value is concrete, ``None`` under a JAX trace."""
    try:
        return float(value)
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError, TypeError):
        return None


def _kind(value) -> str:
    """A short, safe description of a value's type for a message (never the value itself when it
    is long: a string or an array is named by its type and size)."""
    if isinstance(value, str):
        return f"the string {safe(repr(value), 40)}"
    if value is None:
        return "None"
    shape = getattr(value, "shape", None)
    if shape is not None and tuple(shape) != ():
        return f"an array of shape {tuple(shape)}"
    if isinstance(value, (numbers.Number, np.generic)) or shape is not None:
        return f"{safe(type(value).__name__, 40)} {safe(repr(value), 40)}"
    return f"a {safe(type(value).__name__, 40)}"


def _real_scalar(value) -> bool:
    """Whether ``value`` is one real number: a Python int or float, a NumPy/JAX scalar or 0-d
    array of an integer or float dtype, or a scalar JAX tracer of one (bools and complex numbers
    are not)."""
    if isinstance(value, bool):
        return False
    if isinstance(value, (int, float)):
        return True
    dtype, shape = getattr(value, "dtype", None), getattr(value, "shape", None)
    if dtype is None or shape is None:
        return isinstance(value, numbers.Real) and not isinstance(value, np.bool_)
    try:
        numeric = jnp.issubdtype(dtype, jnp.integer) or jnp.issubdtype(dtype, jnp.floating)
    except TypeError:
        return False
    return tuple(shape) == () and bool(numeric)


def _type_problem(value, min, max, vary) -> str | None:
    """What is wrong with the types of a Param's fields, or None (values, bounds and their order
    are checked by :meth:`Param._check`, which names the parameter)."""
    if not _real_scalar(value):
        return f"value must be a real number, got {_kind(value)}"
    for label, bound in (("min", min), ("max", max)):
        if bound is not None and (isinstance(bound, jax.core.Tracer) or not _real_scalar(bound)):
            return f"{label} must be None or a real number, got {_kind(bound)}"
    if not isinstance(vary, (bool, np.bool_)):
        return f"vary must be True or False, got {_kind(vary)}"
    return None


@dataclasses.dataclass(frozen=True)
class Param:
    """A fit parameter: start (or fixed) value, optional bounds, and whether it varies.

    ``value`` is one real number (or a scalar JAX array, also a traced one); ``min`` and ``max``
    are None or real numbers; ``vary`` is a bool. Other types raise
    :class:`~granjax.ParameterError` here; the values themselves (finite, ``min < max``, a
    varying start inside its bounds) are checked where the parameter is used, with its name."""

    value: Any
    min: float | None = dataclasses.field(default=None, kw_only=True)
    max: float | None = dataclasses.field(default=None, kw_only=True)
    vary: bool = dataclasses.field(default=True, kw_only=True)

    def __post_init__(self):
        problem = _type_problem(self.value, self.min, self.max, self.vary)
        if problem is not None:
            raise ParameterError(f"Param: {problem}.")

    def replace(self, **changes) -> Param:
        return dataclasses.replace(self, **changes)

    def _check(self, name: str) -> None:
        lo = -math.inf if self.min is None else float(self.min)
        hi = math.inf if self.max is None else float(self.max)
        if math.isnan(lo) or math.isnan(hi) or not lo < hi:
            raise ParameterError(f"parameter {safe(repr(name))}: need min < max, got min={lo}, max={hi}")
        value = _concrete_float(self.value)
        if value is None:
            return
        if not math.isfinite(value):
            raise ParameterError(f"parameter {safe(repr(name))}: value must be finite, got {value}")
        if self.vary and not lo <= value <= hi:
            raise ParameterError(
                f"parameter {safe(repr(name))}: start value {value} outside its bounds [{lo}, {hi}]"
            )


def as_params(params) -> dict[str, Param]:
    """Accept ``{name: Param | number}``; check every parameter (where values are concrete)."""
    if not isinstance(params, dict) or not params:
        got = "an empty dict" if isinstance(params, dict) else _kind(params)
        raise ParameterError(f"params must be a non-empty dict name -> Param, got {got}")
    out = {}
    for name, p in params.items():
        if not isinstance(name, str):
            raise ParameterError(f"parameter names must be strings, got {_kind(name)}")
        if not isinstance(p, Param):
            problem = _type_problem(p, None, None, True)
            if problem is not None:
                raise ParameterError(f"parameter {safe(repr(name))}: give a Param or a real number, "
                                     f"got {_kind(p)}.")
            p = Param(p)
        p._check(name)
        out[name] = p
    return out


@dataclasses.dataclass(frozen=True)
class Layout:
    """Static description of a parameter set: names, which vary, and each one's transform."""

    names: tuple[str, ...]
    free: tuple[int, ...]  # indices (into names) of the varying parameters
    kinds: tuple[str, ...]  # transform of each varying parameter
    lower: tuple[float, ...]  # bounds of each varying parameter (+-inf where absent)
    upper: tuple[float, ...]
    bounds: tuple[tuple[float | None, float | None], ...]  # (min, max) of every parameter

    @property
    def free_names(self) -> tuple[str, ...]:
        return tuple(self.names[i] for i in self.free)

    @property
    def bounded(self) -> bool:
        """Whether some varying parameter has a bound."""
        return any(k != _FREE for k in self.kinds)

    @classmethod
    def of(cls, params: dict[str, Param], hold: tuple[str, ...] = ()) -> Layout:
        names = tuple(params)
        free = tuple(i for i, n in enumerate(names) if params[n].vary and n not in hold)
        lower = tuple(-math.inf if params[names[i]].min is None else float(params[names[i]].min)
                      for i in free)
        upper = tuple(math.inf if params[names[i]].max is None else float(params[names[i]].max)
                      for i in free)
        kinds = tuple(
            {(False, False): _FREE, (True, False): _LOWER, (False, True): _UPPER,
             (True, True): _BOTH}[(math.isfinite(lo), math.isfinite(hi))]
            for lo, hi in zip(lower, upper)
        )
        return cls(names, free, kinds, lower, upper,
                   tuple((params[n].min, params[n].max) for n in names))


def start_values(params: dict[str, Param], dtype) -> jax.Array:
    """All parameter values (start or fixed) as one array.

    Concrete values are stacked in NumPy (no eager JAX dispatch on the per-call path); traced
    ones (a ``vmap`` over start values) with ``jnp``."""
    values = [p.value for p in params.values()]
    if any(isinstance(v, jax.core.Tracer) for v in values):
        return jnp.stack([jnp.asarray(v, dtype) for v in values])
    return np.stack([np.asarray(v, dtype) for v in values])


def scales(layout: Layout, x0: jax.Array) -> jax.Array:
    """Per-varying-parameter scale ``s`` of the transforms (order of the start value)."""
    out = []
    for k, i in enumerate(layout.free):
        lo, hi = layout.lower[k], layout.upper[k]
        ref = {_FREE: 0.0, _LOWER: lo, _UPPER: hi, _BOTH: lo}[layout.kinds[k]]
        dist = jnp.abs(x0[i] - ref) if layout.kinds[k] != _BOTH else jnp.asarray(hi - lo, x0.dtype)
        fallback = max(abs(ref), 1.0) if math.isfinite(ref) else 1.0
        out.append(jnp.where(dist > 0, dist, fallback))
    return jnp.stack(out).astype(x0.dtype)


# A start exactly at a bound is a stationary point of the transform: step off it slightly.
_NUDGE = 1e-3


def to_internal(layout: Layout, x0: jax.Array, scale: jax.Array) -> jax.Array:
    u = []
    for k, i in enumerate(layout.free):
        kind, x, s = layout.kinds[k], x0[i], scale[k]
        if kind == _FREE:
            u.append(x / s)
        elif kind == _BOTH:
            z = jnp.clip(2 * (x - layout.lower[k]) / s - 1, -1.0, 1.0)
            u.append(jnp.clip(jnp.arcsin(z), -jnp.pi / 2 + _NUDGE, jnp.pi / 2 - _NUDGE))
        else:
            dist = (x - layout.lower[k]) if kind == _LOWER else (layout.upper[k] - x)
            u.append(jnp.maximum(jnp.sqrt(jnp.square(dist / s + 1) - 1), _NUDGE))
    return jnp.stack(u)


def to_user(layout: Layout, u: jax.Array, scale: jax.Array) -> jax.Array:
    """The varying parameters' values from the internal coordinates."""
    x = []
    for k in range(len(layout.free)):
        kind, uk, s = layout.kinds[k], u[k], scale[k]
        if kind == _FREE:
            x.append(s * uk)
        elif kind == _BOTH:
            x.append(layout.lower[k] + s * (jnp.sin(uk) + 1) / 2)
        else:
            bump = s * (jnp.sqrt(uk * uk + 1) - 1)
            x.append(layout.lower[k] + bump if kind == _LOWER else layout.upper[k] - bump)
    return jnp.stack(x)


# Internal coordinates this close to a transform's stationary point sit on the bound (the user
# value is within ~ s * _EDGE**2 / 2 of it).
_EDGE = 1e-4


def edges(layout: Layout, u: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(near, u_edge)``: which internal coordinates sit at a bound, and the bound's coordinate.

    The bounded transforms reach a bound at a stationary point (``u = 0`` for a one-sided
    bound, ``u = pi/2 + k pi`` for two), where ``dx/du = 0``: a parameter the data push beyond
    its bound creeps towards it geometrically. The solver treats a coordinate within ``_EDGE``
    of that point, with the cost falling towards it, as converged there (the KKT condition) and
    snaps it onto the bound.
    """
    near, target = [], []
    for k in range(len(layout.free)):
        kind, uk = layout.kinds[k], u[k]
        if kind == _FREE:
            near.append(jnp.asarray(False))
            target.append(uk)
            continue
        if kind == _BOTH:
            ue = jnp.pi / 2 + jnp.pi * jnp.round((uk - jnp.pi / 2) / jnp.pi)
        else:
            ue = jnp.zeros_like(uk)
        near.append(jnp.abs(uk - ue) < _EDGE)
        target.append(ue)
    return jnp.stack(near), jnp.stack(target)


def as_dict(names, x: jax.Array) -> dict[str, jax.Array]:
    return {n: x[..., i] for i, n in enumerate(names)}
