r"""Couette (shear-cell) figures: velocity profile with residuals, regime diagnostic, density.

Log axis and non-positive data
------------------------------
Deep layers of a sheared packing creep: their measured velocities are small, noisy and can be
zero or negative. A log axis cannot show them, and ``symlog`` would distort exactly the decades
where the model's exponential/Gaussian shape is read. So the velocity figures keep a true log
axis, **mask the non-positive points**, and mark each masked layer with an open triangle on
the bottom edge, with a legend entry saying how many layers are off the axis. The residual
panel is linear and shows every point, masked ones included.
"""

from __future__ import annotations

import numpy as np
from matplotlib.axes import Axes

from ._common import (
    as_1d,
    axes_list,
    fmt_pm,
    log_errorbars,
    mark_off_axis,
    new_figure,
    positive_mask,
    same_length,
    unit_label,
)

__all__ = ["couette_velocity", "couette_regime", "couette_density"]

_LAYER = "layer n (from the moving wall)"


def _models(model):
    """Normalise ``model`` to ``{label: (n, v)}``: a (n, v) pair, or a dict of such pairs."""
    if model is None:
        return {}
    if isinstance(model, dict):
        return {str(k): (as_1d(m[0], "model n"), as_1d(m[1], "model v")) for k, m in model.items()}
    n, v = model
    return {"model": (as_1d(n, "model n"), as_1d(v, "model v"))}


def _model_at(n_grid, v_grid, n):
    """Model values at data layers ``n`` (log-linear interpolation; exact on the grid)."""
    ok = positive_mask(v_grid)
    if ok.sum() < 2:
        return np.interp(n, n_grid, v_grid)
    return np.exp(np.interp(n, n_grid[ok], np.log(v_grid[ok]), left=np.nan, right=np.nan))


def couette_velocity(n, v, *, v_err=None, model=None, residuals=True, label="data",
                     fitted=None, v_unit="data units", ax=None):
    r"""Velocity profile ``v_n`` against layer ``n`` on a log axis, with a residual panel.

    Parameters
    ----------
    n, v : data layers and velocities (1-D, NaN allowed: such points are skipped).
    v_err : 1-sigma errors of ``v`` (drawn as error bars; residuals are then ``(v - m)/v_err``).
    model : ``(n_grid, v_grid)`` or ``{label: (n_grid, v_grid)}`` (e.g. one curve per fidelity);
        the first entry is the fitted model used for the residuals.
    residuals : draw the residual panel (needs ``model``).
    fitted : boolean mask of the points that entered the fit; the others are drawn grey
        ("not fitted"), e.g. a creep floor the model does not describe.
    ax : None (a new figure: profile above, residuals below), one Axes (profile only), or a
        pair of Axes ``(profile, residual)``.

    Non-positive velocities cannot be drawn on the log axis: they are masked and marked by open
    triangles on the bottom edge, counted in the legend (module docstring). Returns the Figure.
    """
    n = as_1d(n, "n")
    v = as_1d(v, "v")
    err = None if v_err is None else as_1d(v_err, "v_err")
    same_length(n=n, v=v, v_err=err)
    models = _models(model)
    want_res = residuals and bool(models)

    if ax is None:
        if want_res:
            fig, (ax_v, ax_r) = new_figure(2, 1, figsize=(5.6, 4.8), sharex=True,
                                           gridspec_kw={"height_ratios": (3, 1.2)})
        else:
            fig, ax_v = new_figure()
            ax_r = None
    else:
        if isinstance(ax, Axes):
            ax_v, ax_r = ax, None
        else:
            ax_v, ax_r = axes_list(ax, 2, "couette_velocity")
        fig = ax_v.figure

    finite = np.isfinite(n) & np.isfinite(v)
    pos = finite & positive_mask(v)
    off = finite & ~pos
    used = np.ones(n.shape, bool) if fitted is None else np.asarray(fitted, bool)
    ax_v.set_yscale("log")
    for sel, color, lab, mfc in ((pos & used, "C0", label, None),
                                 (pos & ~used, "0.55", "not fitted", "none")):
        if not sel.any():
            continue
        if err is not None:
            yerr = log_errorbars(v[sel], np.nan_to_num(err[sel], nan=0.0))
            ax_v.errorbar(n[sel], v[sel], yerr=yerr, fmt="o", ms=4.5, capsize=2, color=color,
                          mfc=mfc, ecolor=color, elinewidth=0.9, label=lab, zorder=3)
        else:
            ax_v.plot(n[sel], v[sel], "o", ms=4.5, color=color, mfc=mfc, label=lab, zorder=3)
    if off.any():
        k = int(off.sum())
        mark_off_axis(ax_v, n[off], label=f"v ≤ 0: {k} layer{'s' if k > 1 else ''} (off the log axis)")

    styles = ["-", "--", ":", "-."]
    for i, (name, (ng, vg)) in enumerate(models.items()):
        okg = positive_mask(vg) & np.isfinite(ng)
        ax_v.plot(ng[okg], vg[okg], styles[i % 4], color=f"C{i + 1}", lw=1.6, label=name, zorder=2)

    ax_v.set_ylabel(unit_label("velocity v", v_unit))
    if pos.any():  # the limits follow the data, not a model that plunges decades below them
        lo, hi = np.min(v[pos]), np.max(v[pos])
        ax_v.set_ylim(lo / 4, hi * 3)
    ax_v.legend(fontsize="small", loc="upper right")
    ax_v.grid(True, which="major", alpha=0.3)

    if ax_r is not None and models:
        ng, vg = next(iter(models.values()))
        m = _model_at(ng, vg, n)
        if err is not None:
            with np.errstate(divide="ignore", invalid="ignore"):
                r = (v - m) / err
            ax_r.set_ylabel("(v − model)/σ")
            ax_r.axhspan(-1, 1, color="0.88", zorder=0, lw=0)
        else:
            r = v - m
            ax_r.set_ylabel(unit_label("v − model", v_unit))
        ok = np.isfinite(r)
        ax_r.axhline(0, color="0.3", lw=0.8)
        ax_r.plot(n[ok & pos & used], r[ok & pos & used], "o", ms=4, color="C0")
        ax_r.plot(n[ok & pos & ~used], r[ok & pos & ~used], "o", ms=4, color="0.55", mfc="none")
        ax_r.plot(n[ok & off], r[ok & off], "v", ms=5, mfc="none", color="0.35")
        ax_r.set_xlabel(_LAYER)
        ax_r.grid(True, alpha=0.3)
    else:
        ax_v.set_xlabel(_LAYER)
    return fig


def _line_fit(x, y):
    """Least-squares straight line and its rms residual."""
    coef = np.polyfit(x, y, 1)
    rms = float(np.sqrt(np.mean((np.polyval(coef, x) - y) ** 2)))
    return coef, rms


def couette_regime(n, v, *, lam=None, lam_star=None, log_v0=None, ax=None):
    r"""Exponential-to-Gaussian diagnostic: ``ln v`` against ``n`` and against ``n^2``.

    An exponential profile (weak coupling, ``lam_star << lam``) is a straight line in the left
    panel, a Gaussian (strong coupling, ``lam_star ~ lam``) in the right one (physics.md §1,
    (velsol)). Each panel shows the best straight line through the positive data with its rms
    deviation. With the fitted ``lam``, ``lam_star`` (and ``log_v0``) the one-sided model
    ``ln v = ln v0 - n/lam_star - n(n+1)/(2 lam)`` is drawn too, and the crossover layer
    ``n_c = 2 lam/lam_star - 1`` (where the Gaussian term overtakes the exponential one) is
    marked: data with ``n_max < n_c`` are in the exponential regime, data well beyond it in the
    Gaussian one. Non-positive velocities are dropped (counted in the title).

    ``ax``: None or a pair of Axes. Returns the Figure.
    """
    n = as_1d(n, "n")
    v = as_1d(v, "v")
    same_length(n=n, v=v)
    if ax is None:
        fig, axes = new_figure(1, 2, figsize=(9.0, 3.8), sharey=True)
    else:
        axes = axes_list(ax, 2, "couette_regime")
        fig = axes[0].figure
    ok = np.isfinite(n) & positive_mask(v)
    x, y = n[ok], np.log(v[ok])
    have_model = lam is not None and lam_star is not None
    n_c = 2.0 * lam / lam_star - 1.0 if have_model else None
    verdict = ""
    if have_model:
        nmax = float(np.max(x)) if x.size else 0.0
        if n_c > nmax:
            verdict = f"exponential regime: data end at n = {nmax:g} < n_c = {n_c:.3g}"
        elif n_c < 1:
            verdict = f"Gaussian regime: n_c = {n_c:.2g} < 1"
        else:
            verdict = f"crossover inside the data: n_c = {n_c:.3g}"

    for a, power, name in ((axes[0], 1, "n"), (axes[1], 2, "n²")):
        xp = x ** power
        a.plot(xp, y, "o", ms=4.5, color="C0", label="data")
        if x.size >= 2:
            coef, rms = _line_fit(xp, y)
            grid = np.linspace(0, xp.max(), 100)
            a.plot(grid, np.polyval(coef, grid), "--", color="C3", lw=1.3,
                   label=f"straight line in {name}: rms {rms:.2g}")
        if have_model:
            ng = np.linspace(0, max(x.max() if x.size else 1.0, 1.0), 200)
            lv0 = float(np.max(y)) if log_v0 is None else float(log_v0)
            lv = lv0 - ng / lam_star - ng * (ng + 1) / (2 * lam)
            a.plot(ng ** power, lv, "-", color="C1", lw=1.4, label="one-sided model")
            if 0 < n_c <= ng.max():
                a.axvline(n_c ** power, color="0.4", ls=":", lw=1.2, label=f"n_c = {n_c:.3g}")
        a.set_xlabel(f"{name}   ({'layers' if power == 1 else 'layers²'})")
        a.grid(True, alpha=0.3)
        a.legend(fontsize="small", loc="upper right")
    if y.size:  # limits follow the data; the model may plunge far below them
        pad = 0.15 * max(np.ptp(y), 1.0)
        axes[0].set_ylim(y.min() - pad, y.max() + pad)
    axes[0].set_ylabel("ln v   (v in data units)")
    axes[0].set_title("exponential: straight here", fontsize="medium")
    axes[1].set_title("Gaussian: straight here", fontsize="medium")
    dropped = int((np.isfinite(v) & ~positive_mask(v)).sum())
    sup = verdict + (f"  ({dropped} layers with v ≤ 0 not shown)" if dropped else "")
    if sup:
        fig.suptitle(sup, fontsize="medium")
    return fig


def couette_density(n, rho, *, rho_err=None, model=None, rho_cp=None, lam=None, lam_err=None,
                    rho_unit="", rho_name="density ρ", shared=True, ax=None):
    r"""Density (solid-fraction) profile ``rho_n`` with its fit ``rho_cp (1 - a exp(-n/lam))``.

    ``model``: ``(n_grid, rho_grid)``; ``rho_cp`` draws the bulk (close-packed) level;
    ``lam``/``lam_err`` put the decay length in the legend, labelled "shared with the velocity
    fit" when ``shared`` (a joint fit: the paper's prediction, physics.md §1). ``rho_unit=""``
    for a dimensionless solid fraction. Returns the Figure.
    """
    n = as_1d(n, "n")
    rho = as_1d(rho, "rho")
    err = None if rho_err is None else as_1d(rho_err, "rho_err")
    same_length(n=n, rho=rho, rho_err=err)
    if ax is None:
        fig, ax = new_figure()
    else:
        ax = axes_list(ax, 1, "couette_density")[0]
        fig = ax.figure
    ok = np.isfinite(n) & np.isfinite(rho)
    if err is not None:
        ax.errorbar(n[ok], rho[ok], yerr=np.nan_to_num(err[ok]), fmt="o", ms=4.5, capsize=2,
                    color="C0", elinewidth=0.9, label="data", zorder=3)
    else:
        ax.plot(n[ok], rho[ok], "o", ms=4.5, color="C0", label="data", zorder=3)
    if model is not None:
        ng, rg = as_1d(model[0], "model n"), as_1d(model[1], "model rho")
        lab = "fit ρ_cp (1 − a e^(−n/λ))"
        if lam is not None:
            lab += f"\nλ = {fmt_pm(lam, lam_err, 'layers')}" + (" (shared with v)" if shared else "")
        g = np.isfinite(ng) & np.isfinite(rg)
        ax.plot(ng[g], rg[g], "-", color="C1", lw=1.6, label=lab, zorder=2)
    if rho_cp is not None:
        ax.axhline(float(rho_cp), color="0.4", ls="--", lw=1.0, label=f"ρ_cp = {float(rho_cp):.3g}")
    if ok.any():  # headroom for the legend above the data
        lo, hi = float(np.min(rho[ok])), float(np.max(rho[ok]))
        span = max(hi - lo, 1e-3 * max(abs(hi), 1.0))
        e = float(np.nanmax(err[ok])) if err is not None and np.isfinite(err[ok]).any() else 0.0
        ax.set_ylim(lo - e - 0.08 * span, hi + e + 0.55 * span)
    ax.set_xlabel(_LAYER)
    ax.set_ylabel(unit_label(rho_name, rho_unit))
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", loc="upper right", ncol=2 if model is not None else 1)
    return fig
