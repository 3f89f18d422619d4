"""Fit diagnostics: parameter correlation matrix, profile-likelihood curves, speed vs error."""

from __future__ import annotations

import math

import numpy as np

from ._common import as_1d, axes_list, new_figure
from ._fitparts import correlation_of

__all__ = ["correlation_matrix", "profile_likelihood", "speed_vs_error"]


def correlation_matrix(fit, names=None, *, ax=None):
    r"""Parameter correlation matrix as a colour map in [-1, 1] with the values written in.

    ``fit``: a :class:`granjax.fit.FitResult`, the scene engine's result, a ``result.json`` dict,
    a dict-of-dicts ``{a: {b: r}}`` or a square array with ``names``. Undefined entries (a
    parameter at a bound) are grey and marked "n/a". Returns the Figure.
    """
    corr, names = correlation_of(fit, names)
    k = len(names)
    if ax is None:
        size = 2.2 + 0.75 * max(k, 2)
        fig, ax = new_figure(figsize=(size + 1.0, size))
    else:
        ax = axes_list(ax, 1, "correlation_matrix")[0]
        fig = ax.figure
    from matplotlib import colormaps

    cmap = colormaps["RdBu_r"].with_extremes(bad="0.85")
    im = ax.imshow(np.ma.masked_invalid(corr), cmap=cmap, vmin=-1, vmax=1)
    for i in range(k):
        for j in range(k):
            r = corr[i, j]
            txt = "n/a" if not np.isfinite(r) else f"{r:+.2f}"
            ax.text(j, i, txt, ha="center", va="center", fontsize="small",
                    color="white" if np.isfinite(r) and abs(r) > 0.6 else "black")
    ax.set_xticks(range(k), names, rotation=30, ha="right")
    ax.set_yticks(range(k), names)
    ax.set_title("parameter correlation", fontsize="medium")
    fig.colorbar(im, ax=ax, shrink=0.85, label="correlation coefficient")
    return fig


def profile_likelihood(profiles, *, best=None, stderr=None, levels=(1.0, 4.0), axes=None):
    r"""Profile-likelihood curves ``Δχ²(p)`` for one or more parameters.

    ``profiles``: ``{name: (grid, chi2)}``, ``chi2`` the minimum over the other parameters with
    ``name`` held at each grid value (e.g. :func:`granjax.fit.profile_ci` or refits with
    ``Param(vary=False)``). ``Δχ² = chi2 - min(best chi2, min chi2)`` is drawn, with horizontal
    lines at ``levels`` (1: 68 %, 4: 95 % for one parameter). ``best``: ``{name: value}`` marks
    the best fit; with ``stderr`` (``{name: sigma}``) the quadratic ``((p - best)/sigma)^2`` of
    the covariance is overlaid: where the two differ the error bar is not symmetric.
    ``best`` may also hold ``"chi2"`` (the global minimum). ``axes``: None or one Axes per
    parameter. Returns the Figure.
    """
    names = list(profiles)
    if axes is None:
        fig, axs = new_figure(1, len(names), figsize=(3.6 * len(names) + 0.6, 3.4), sharey=True)
        axs = [axs] if len(names) == 1 else list(axs)
    else:
        axs = axes_list(axes, len(names), "profile_likelihood")
        fig = axs[0].figure
    best = dict(best or {})
    chi_min = best.get("chi2", math.inf)
    for a, name in zip(axs, names):
        grid, chi2 = as_1d(profiles[name][0], "grid"), as_1d(profiles[name][1], "chi2")
        ok = np.isfinite(grid) & np.isfinite(chi2)
        ref = min(chi_min, float(np.min(chi2[ok]))) if ok.any() else 0.0
        a.plot(grid[ok], chi2[ok] - ref, "-o", ms=3, color="C0", label="profile")
        if name in best and stderr and name in stderr and np.isfinite(stderr[name]):
            g = np.linspace(grid[ok].min(), grid[ok].max(), 200) if ok.any() else grid
            a.plot(g, ((g - best[name]) / stderr[name]) ** 2, "--", color="C1",
                   label="covariance (quadratic)")
        if name in best:
            a.axvline(best[name], color="0.4", lw=0.8)
        for lev in levels:
            a.axhline(lev, color="0.5", ls=":", lw=0.9)
            a.text(1.0, lev, f" {lev:g}", transform=a.get_yaxis_transform(), va="center",
                   fontsize="x-small", color="0.35", clip_on=False)
        a.set_xlabel(name)
        a.set_ylim(-0.2, max(levels) * 2)
        a.grid(True, alpha=0.3)
    axs[0].set_ylabel("Δχ²")
    axs[0].legend(fontsize="small", loc="upper center")
    return fig


def speed_vs_error(records, *, x="time_s", y="error", label="name", group=None, ax=None,
                   xlabel="wall time per call (s)", ylabel="error (relative)"):
    r"""Speed against error: one marker per method, log-log.

    ``records``: a pandas DataFrame (or dict of columns) with the columns named by ``x``, ``y``
    and ``label`` (and ``group``: markers share a shape within a group, e.g. "fidelity" or
    "optimizer"). Lower left is better. Errors of exactly zero are drawn at the bottom edge
    (they cannot be shown on the log axis). Labels go to the legend, never onto the points, so
    nothing overlaps. Returns the Figure.
    """
    import pandas as pd

    df = pd.DataFrame(records)
    fig, ax = new_figure() if ax is None else (axes_list(ax, 1, "speed_vs_error")[0].figure,
                                               axes_list(ax, 1, "speed_vs_error")[0])
    markers = "osD^vP*X"
    groups = [None] if group is None else list(dict.fromkeys(df[group]))
    pos = df[y].to_numpy(float)
    floor = np.nanmin(pos[pos > 0]) / 10 if (pos > 0).any() else 1e-16
    i = 0
    for gi, gname in enumerate(groups):
        sub = df if gname is None else df[df[group] == gname]
        for _, row in sub.iterrows():
            yy = float(row[y])
            zero = not yy > 0
            ax.plot([row[x]], [floor if zero else yy], markers[gi % len(markers)], ms=7,
                    color=f"C{i % 10}", mfc="none" if zero else None,
                    label=f"{row[label]}" + (f" [{gname}]" if gname is not None else "")
                    + (" (error 0)" if zero else ""))
            i += 1
    from matplotlib.ticker import NullFormatter

    ax.set_xscale("log")
    ax.set_yscale("log")
    for axis, vals in ((ax.xaxis, df[x].to_numpy(float)), (ax.yaxis, np.append(pos, floor))):
        axis.set_minor_formatter(NullFormatter())  # minor-tick labels of a narrow range overlap
        vals = vals[np.isfinite(vals) & (vals > 0)]
        if vals.size:  # whole decades, so that at least two labelled ticks exist
            lo, hi = np.floor(np.log10(vals.min())), np.ceil(np.log10(vals.max()))
            lim = (10 ** lo, 10 ** max(hi, lo + 1))
            (ax.set_xlim if axis is ax.xaxis else ax.set_ylim)(*lim)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(fontsize="x-small", loc="best")
    return fig
