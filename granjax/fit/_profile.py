"""Profile-likelihood confidence intervals and multi-start fits, each one batched solve."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import FitError, ParameterError
from ._least_squares import _core, fit_options, prepare
from ._params import Param
from ._result import FitResult
from ._stats import quantile, sigma_level

__all__ = ["MultistartResult", "ProfileCI", "multistart", "profile_ci"]


def _index(tree, i):
    return jax.tree_util.tree_map(lambda a: a[i], tree)


def _batched_core(residuals, layout, opts, x0_batch, args):
    """``_core`` vmapped over start values: one compile for the whole batch."""
    return jax.vmap(lambda x0: _core(residuals, layout, opts, x0, args, None))(x0_batch)


def _params_of(result: FitResult) -> dict[str, Param]:
    """The fit's parameters (bounds, vary) started at its best-fit values."""
    return {n: Param(float(result.values[n]), min=lo, max=hi, vary=n in result.param_names)
            for n, (lo, hi) in zip(result.names, result.bounds)}


@dataclasses.dataclass(frozen=True)
class ProfileCI:
    """Profile-likelihood intervals: ``intervals[name][sigma] = (lower, upper)`` (NaN where the
    profile does not reach ``sigma`` inside the scanned range); ``grid``/``delta_chi2`` hold
    the scanned held values and the profile's rise in chi2 (in units of the reduced chi2 where
    the fit had ``absolute_sigma=False``); ``rule`` how the crossing levels were set: ``sigma**2``
    with known error bars, the ``F(1, dof)`` quantile of the same coverage (``t**2``) where the
    error scale was estimated."""

    best: dict
    intervals: dict
    grid: dict
    delta_chi2: dict
    rule: str = "delta chi2 = sigma**2 (error bars given)"

    def report(self) -> str:
        lines = ["[[Profile-likelihood intervals]]"]
        for name, by_sigma in self.intervals.items():
            parts = [f"{s}σ: [{lo:.6g}, {hi:.6g}]" for s, (lo, hi) in by_sigma.items()]
            lines.append(f"    {name} = {self.best[name]:.8g}   " + "   ".join(parts))
        return "\n".join(lines)


def _crossing(grid, z, best, sigma, side):
    """Where the signed root ``z`` of delta-chi2 crosses ``side * sigma`` (linear in z)."""
    order = np.argsort(side * (grid - best))
    g, zz = grid[order], side * z[order]
    g, zz = g[side * (g - best) >= 0], zz[side * (g - best) >= 0]
    above = np.nonzero(zz >= sigma)[0]
    if above.size == 0 or above[0] == 0:
        return np.nan
    k = above[0]
    return float(np.interp(sigma, [zz[k - 1], zz[k]], [g[k - 1], g[k]]))


def profile_ci(residuals, result: FitResult, names, *, sigmas=(1, 2), args=(), n_points=10,
               span=None, **options) -> ProfileCI:
    """Profile-likelihood intervals of ``names``, asymmetric where the likelihood is.

    For each name the parameter is held on a grid of ``2 * n_points + 1`` values spanning
    ``span`` (default ``max(sigmas) + 1.5``) standard errors either side of the best fit
    (clipped to its bounds; the largest crossing level + 1.5 where they are t quantiles), the others are refitted there in one vmapped batch, and the
    crossing of ``delta chi2 = sigma**2`` is interpolated on the signed root of the profile.
    Where the fit estimated its error scale (``absolute_sigma=False``) the profile is in units
    of the reduced chi2 and the crossing is at the ``F(1, dof)`` quantile of the coverage of
    ``sigma`` (68.27 % for 1, 95.45 % for 2): Student's ``t**2``, not ``sigma**2``.
    """
    names = [names] if isinstance(names, str) else list(names)
    params = _params_of(result)
    best = {n: float(result.values[n]) for n in result.names}
    chi2_min = float(result.chi2)
    unit = 1.0 if result.absolute_sigma else float(result.redchi)
    options = {"absolute_sigma": result.absolute_sigma, **options}
    if result.absolute_sigma:
        level, rule = {s: float(s) for s in sigmas}, "delta chi2 = sigma**2 (error bars given)"
    else:
        dof = int(result.dof)
        level = {s: quantile(sigma_level(float(s)), dof) for s in sigmas}
        rule = (f"delta chi2 / (chi2/dof) = F(1, {dof}) quantile of the coverage of sigma "
                "(error scale estimated)")
    span = max(level.values()) + 1.5 if span is None else float(span)
    intervals, grids, deltas = {}, {}, {}
    for name in names:
        if name not in result.param_names:
            raise ParameterError(f"profile_ci: {name!r} is not a varying parameter of the fit")
        p, step = params[name], float(result.stderr[name])
        if not np.isfinite(step) or step <= 0:
            step = 0.1 * abs(best[name]) or 0.1
        lo = -np.inf if p.min is None else p.min
        hi = np.inf if p.max is None else p.max
        grid = np.clip(best[name] + step * np.linspace(-span, span, 2 * n_points + 1), lo, hi)
        chi2 = _profile_chi2(residuals, params, name, grid, args, options)
        delta = np.maximum((chi2 - chi2_min) / unit, 0.0)
        z = np.sign(grid - best[name]) * np.sqrt(delta)
        intervals[name] = {s: (_crossing(grid, z, best[name], level[s], -1),
                               _crossing(grid, z, best[name], level[s], +1)) for s in sigmas}
        grids[name], deltas[name] = grid, delta
    return ProfileCI({n: best[n] for n in names}, intervals, grids, deltas, rule)


def _profile_chi2(residuals, params, name, grid, args, options):
    try:
        _, args, layout, opts, x0 = prepare(params, args, hold=(name,), **fit_options(options))
    except FitError:  # the held parameter was the only varying one: no refit needed
        _, args, layout, opts, x0 = prepare(params, args, **fit_options(options))
        i = layout.names.index(name)

        def chi2_at(v):
            x = x0.at[i].set(v)
            r = residuals({n: x[k] for k, n in enumerate(layout.names)}, *args)
            return jnp.sum(jnp.square(r))

        return np.asarray(jax.vmap(chi2_at)(jnp.asarray(grid, x0.dtype)))
    i = layout.names.index(name)
    # one call of the single fit's program per held value, not one vmapped batch (as the scene
    # driver fits its starts): the program is least_squares' own with the parameter held, which
    # traces in a third of the time vmap takes to batch the Levenberg-Marquardt loop, and a loop
    # of 2 * n_points + 1 fits of a millisecond each costs no more than the batch
    # (benchmarks/DESIGN.md, "Profile points in a loop")
    starts = np.tile(np.asarray(x0), (grid.size, 1))
    starts[:, i] = grid
    return np.array([float(_core(residuals, layout, opts, x, args, None).chi2) for x in starts])


@dataclasses.dataclass(frozen=True)
class MultistartResult:
    """``best``: the best fit (:func:`better_start`: converged fits first, then the lowest chi2);
    ``fits``: all of them
    (a batched FitResult); ``spread``: per varying parameter, the standard deviation of the
    converged fits' values; ``n_converged`` and ``n_at_best`` (fits within 1e-6 relative of the
    best chi2) tell how many starts agree."""

    best: FitResult
    fits: FitResult
    spread: dict
    n_converged: int
    n_at_best: int


#: a later start replaces the best one only where its chi2 is lower by more than this (relative):
#: of two starts at the same optimum the earlier is kept, so the choice does not turn on the last
#: bits of the optimiser's stopping point
TIE = 1e-12


def better_start(chi2, converged, best_chi2=None, best_converged=False) -> bool:
    """Whether a fit (its ``chi2``, whether it ``converged``) replaces the best one so far
    (``best_chi2`` None: there is none yet): the rule of :func:`multistart` and of every scene
    fit. A fit needs a finite chi2; a converged fit beats one that did not converge; otherwise a
    chi2 lower by more than :data:`TIE` relative."""
    if not np.isfinite(chi2):
        return False
    if best_chi2 is None:
        return True
    if bool(converged) != bool(best_converged):
        return bool(converged)
    return bool(chi2 < best_chi2 * (1 - TIE))


def best_start(chi2, converged) -> int:
    """The index of the fit that :func:`better_start` keeps among fits taken in order (0 where
    no fit has a finite chi2)."""
    k = None
    for i, (c, ok) in enumerate(zip(np.asarray(chi2, float).ravel(), np.asarray(converged, bool).ravel())):
        if better_start(c, ok, *(() if k is None else (best, best_ok))):
            k, best, best_ok = i, c, ok
    return 0 if k is None else k


def multistart(residuals, params, starts, *, args=(), **options) -> MultistartResult:
    """Fit a batch of starting points at once (one vmapped compile), keep the best.

    ``starts`` maps parameter names to 1-D arrays of start values (all of one length); the
    other parameters start at their ``Param`` value.
    """
    params, _, layout, _, x0 = prepare(params, args, **fit_options(options))
    sizes = {np.shape(v) for v in starts.values()}
    if len(sizes) != 1 or len(next(iter(sizes))) != 1:
        raise ParameterError(f"multistart: starts must be 1-D arrays of one length, got {sizes}")
    columns = {}
    for name, values in starts.items():
        if name not in params:
            raise ParameterError(f"multistart: unknown parameter {name!r}")
        for v in np.asarray(values, float):
            params[name].replace(value=float(v))._check(name)
        columns[layout.names.index(name)] = jnp.asarray(values, x0.dtype)
    (count,) = next(iter(sizes))
    x0_batch = jnp.tile(x0, (count, 1))
    for i, col in columns.items():
        x0_batch = x0_batch.at[:, i].set(col)
    _, args, layout, opts, _ = prepare(params, args, **fit_options(options))
    fits = _batched_core(residuals, layout, opts, x0_batch, args)
    chi2 = np.asarray(fits.chi2)
    converged = np.asarray(fits.converged)
    k = best_start(chi2, converged)
    n_at_best = int(np.sum(converged & (chi2 <= chi2[k] * (1 + 1e-6) + 1e-300)))
    spread = {n: float(np.std(np.asarray(fits.values[n])[converged])) if converged.any()
              else float("nan") for n in layout.free_names}
    return MultistartResult(_index(fits, k), fits, spread, int(converged.sum()), n_at_best)
