"""Shared helpers of ``granjax.plot``: figure/axes handling without pyplot state, log masking."""

from __future__ import annotations

from typing import Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

#: Default size of a single-panel figure, inches (small PNGs at the default dpi).
PANEL = (5.2, 3.8)


def new_figure(nrows=1, ncols=1, *, figsize=None, **subplot_kw):
    """A fresh :class:`~matplotlib.figure.Figure` (never registered with pyplot) and its axes.

    ``constrained`` layout keeps labels, legends and colorbars from overlapping. Returns
    ``(fig, axes)`` with ``axes`` squeezed like :func:`matplotlib.pyplot.subplots`.
    """
    if figsize is None:
        figsize = (PANEL[0] * ncols ** 0.85, PANEL[1] * nrows ** 0.8)
    fig = Figure(figsize=figsize, layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=True, **subplot_kw)
    return fig, axes


def axes_list(ax, n: int, what: str) -> list[Axes]:
    """Normalise a user's ``ax`` argument (one Axes, or a sequence of ``n``) to a list."""
    if isinstance(ax, Axes):
        return [ax]
    seq = list(np.ravel(np.asarray(ax, dtype=object)))
    if not all(isinstance(a, Axes) for a in seq):
        raise TypeError(f"{what}: ax must be a matplotlib Axes or a sequence of Axes, got {ax!r}")
    if len(seq) != n:
        raise ValueError(f"{what}: expected {n} axes, got {len(seq)}")
    return seq


def as_1d(x, name: str) -> np.ndarray:
    """``x`` as a 1-D float array (a scalar becomes length 1)."""
    a = np.asarray(x, dtype=float)
    if a.ndim > 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {a.shape}")
    return np.atleast_1d(a)


def same_length(**arrays) -> int:
    """Check that every non-None array has the same length; return it."""
    sizes = {k: len(v) for k, v in arrays.items() if v is not None}
    if len(set(sizes.values())) > 1:
        raise ValueError("arrays of different lengths: " + ", ".join(f"{k}={n}" for k, n in sizes.items()))
    return next(iter(sizes.values())) if sizes else 0


def positive_mask(y) -> np.ndarray:
    """Points drawable on a log axis: finite and strictly positive."""
    y = np.asarray(y, dtype=float)
    return np.isfinite(y) & (y > 0)


def log_errorbars(y, err):
    """Asymmetric error bars for a log axis: the lower bar is cut at 1/1000 of the value.

    A bar reaching zero or below cannot be drawn on a log axis; cutting it (rather than
    dropping it) keeps the information that the point is compatible with zero.
    """
    y = np.asarray(y, float)
    err = np.asarray(err, float)
    lower = np.minimum(err, y * (1 - 1e-3))
    return np.vstack([lower, err])


def mark_off_axis(ax: Axes, x, *, label: str, color="0.35"):
    """Mark positions ``x`` whose values cannot be drawn (non-positive on a log axis).

    They are drawn as downward triangles on the bottom edge of ``ax`` (x in data coordinates,
    y in axes coordinates), so they never distort the data limits. Returns the artist (or None).
    """
    x = np.asarray(x, float)
    if x.size == 0:
        return None
    (art,) = ax.plot(x, np.full(x.shape, 0.02), linestyle="none", marker="v", markersize=6,
                     markerfacecolor="none", markeredgecolor=color,
                     transform=ax.get_xaxis_transform(), clip_on=False, label=label)
    return art


def unit_label(name: str, unit: str | None) -> str:
    """``"name (unit)"``, or ``name`` alone for a dimensionless quantity (``unit=""``)."""
    return f"{name} ({unit})" if unit else name


def angle_colors(angles_deg: Sequence[float], cmap="viridis"):
    """One colour per distinct angle (sorted), from a sequential colormap: ``{angle: rgba}``."""
    from matplotlib import colormaps

    uniq = np.unique(np.round(np.asarray(angles_deg, float), 6))
    cm = colormaps[cmap]
    if len(uniq) == 1:
        return {float(uniq[0]): cm(0.35)}
    return {float(a): cm(0.05 + 0.85 * i / (len(uniq) - 1)) for i, a in enumerate(uniq)}


def fmt_pm(value, err, unit="") -> str:
    """``"2.13 ± 0.05 unit"`` with two significant digits of the error (or the value alone)."""
    value = float(value)
    u = f" {unit}" if unit else ""
    if err is None or not np.isfinite(err) or err <= 0:
        return f"{value:.3g}{u}"
    digits = max(0, 1 - int(np.floor(np.log10(err))))
    return f"{value:.{digits}f} ± {err:.{digits}f}{u}"
