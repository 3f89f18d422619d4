r"""Inclined-plane figures: Bagnold profile, master-curve collapse, h_stop(theta) band, hysteresis.

Angles are passed in **radians** (as everywhere in :mod:`granjax.incline`) and shown in degrees,
with tan(theta) on the top axis where the h_stop families are read (``xi(tan theta)``).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .. import incline
from ._common import angle_colors, as_1d, axes_list, new_figure, same_length, unit_label
from ._fitparts import fit_parts

__all__ = ["incline_profile", "incline_collapse", "incline_h_stop", "incline_hysteresis",
           "h_stop_band"]


def _one_ax(ax, what):
    if ax is None:
        return new_figure()
    a = axes_list(ax, 1, what)[0]
    return a.figure, a


def _tan_axis(ax):
    """tan(theta) on the top axis of a plot whose x axis is theta in degrees."""
    sec = ax.secondary_xaxis(
        "top", functions=(lambda d: np.tan(np.radians(d)), lambda t: np.degrees(np.arctan(t))))
    sec.set_xlabel("tan θ", fontsize="small")
    sec.tick_params(labelsize="small")
    return sec


def incline_profile(z, v, *, h, v_err=None, model=None, label="data", length_unit="d",
                    velocity_unit=r"$\sqrt{g d}$", ax=None):
    r"""Velocity profile ``v(z)`` of a flowing layer with the Bagnold ``h^{3/2}`` law (velip).

    Height ``z`` is drawn vertically (base at 0, free surface ``h`` dashed). The law
    ``v = K (h^{3/2} - (h - z)^{3/2})`` (physics.md §2) is drawn with ``K`` from a linear least
    squares fit to the points inside the layer (``0 <= z <= h``), unless ``model=(z_grid,
    v_grid)`` is given (e.g. :func:`granjax.incline.velocity` at fitted parameters). Points
    above ``h`` (the dilute saltating top) are shown as open symbols and not fitted.
    Returns the Figure; the fitted ``K`` is stored on the line as ``line.bagnold_K``.
    """
    z = as_1d(z, "z")
    v = as_1d(v, "v")
    err = None if v_err is None else as_1d(v_err, "v_err")
    same_length(z=z, v=v, v_err=err)
    h = float(h)
    fig, ax = _one_ax(ax, "incline_profile")
    ok = np.isfinite(z) & np.isfinite(v)
    inside = ok & (z >= 0) & (z <= h)
    (pts,) = ax.plot(v[inside], z[inside], "o", ms=4, label=label, zorder=3)
    color = pts.get_color()
    if err is not None:
        ax.errorbar(v[inside], z[inside], xerr=np.nan_to_num(err[inside]), fmt="none",
                    ecolor=color, elinewidth=0.8, zorder=2)
    above = ok & ~inside
    if above.any():
        ax.plot(v[above], z[above], "o", ms=4, mfc="none", color=color, alpha=0.6, zorder=3)
    if model is None:
        shape = h ** 1.5 - np.clip(h - z[inside], 0, None) ** 1.5
        K = float(np.dot(shape, v[inside]) / np.dot(shape, shape)) if inside.sum() else math.nan
        zg = np.linspace(0, h, 200)
        vg = K * (h ** 1.5 - (h - zg) ** 1.5)
        lab = r"Bagnold $K\,(h^{3/2} - (h-z)^{3/2})$"
    else:
        zg, vg = as_1d(model[0], "model z"), as_1d(model[1], "model v")
        K = math.nan
        lab = "model"
    (line,) = ax.plot(vg, zg, "-", color=color, lw=1.4, alpha=0.9, label=lab)
    line.bagnold_K = K
    ax.axhline(h, color=color, ls="--", lw=0.8, alpha=0.7)
    ax.set_xlabel(unit_label("velocity v", velocity_unit))
    ax.set_ylabel(unit_label("height above the base z", length_unit))
    # auto=None keeps autoscaling on, so further profiles drawn on this ax widen the limits
    ax.set_ylim(bottom=0, auto=None)
    ax.set_xlim(left=min(0.0, float(np.nanmin(v[ok])) if ok.any() else 0.0), auto=None)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", loc="lower right")
    return fig


def _theta_deg(theta):
    return np.degrees(as_1d(theta, "theta"))


def incline_collapse(theta, h, u, *, family, params, beta=None, g=1.0, convention="gh",
                     u_err=None, length_unit="d", ax=None):
    r"""Master-curve collapse: ``Fr`` against ``h / h_stop(theta)``, each angle in its own colour.

    Data obeying the flow rule ``Fr = beta h / h_stop(theta)`` (physics.md §2, (master)) fall on
    one line whatever the angle. ``params``: the h_stop family's parameters (extra keys such as
    ``beta`` are ignored); ``convention``: ``"gh"`` (u/√(g h)) or ``"gh_cos"`` (u/√(g h cos θ)).
    Runs with ``u <= 0`` (stopped) are drawn as open symbols at ``Fr = 0``. ``theta`` in
    radians. Returns the Figure.
    """
    theta = as_1d(theta, "theta")
    h = as_1d(h, "h")
    u = as_1d(u, "u")
    err = None if u_err is None else as_1d(u_err, "u_err")
    same_length(theta=theta, h=h, u=u, u_err=err)
    fam = {k: float(params[k]) for k in incline.FAMILY_PARAMETERS[family]}
    fig, ax = _one_ax(ax, "incline_collapse")
    c = incline.collapse(jnp.asarray(theta), jnp.asarray(h), jnp.asarray(u), family=family,
                         g=g, convention=convention, **fam)
    x, fr = np.asarray(c.h_over_h_stop), np.asarray(c.froude)
    fr_err = None if err is None else np.asarray(
        incline.froude_number(jnp.asarray(err), jnp.asarray(h), jnp.asarray(theta), g, convention))
    deg = np.round(np.degrees(theta), 6)
    colors = angle_colors(deg[np.isfinite(deg)])
    for a, col in colors.items():
        sel = (deg == a) & np.isfinite(x) & np.isfinite(fr)
        flowing = sel & (u > 0)
        stopped = sel & ~(u > 0)
        if flowing.any():
            ax.errorbar(x[flowing], fr[flowing],
                        yerr=None if fr_err is None else np.nan_to_num(fr_err[flowing]),
                        fmt="o", ms=6, color=col, capsize=2, label=f"θ = {a:g}°", zorder=3)
        if stopped.any():
            ax.plot(x[stopped], np.zeros(stopped.sum()), "o", ms=6, mfc="none", color=col,
                    label=None if flowing.any() else f"θ = {a:g}° (stopped)", zorder=3)
    if (~(u > 0)).any():
        ax.plot([], [], "o", mfc="none", color="0.4", label="stopped (u = 0)")
    xf = x[np.isfinite(x)]
    if beta is not None and xf.size:
        xg = np.linspace(0, 1.05 * xf.max(), 50)
        ax.plot(xg, float(beta) * xg, "-", color="0.2", lw=1.3,
                label=f"flow rule Fr = β h/h_stop, β = {float(beta):.3g}", zorder=2)
    ax.axvline(1.0, color="0.5", ls=":", lw=1.0, label="h = h_stop")
    fr_name = {"gh": r"Froude number $u/\sqrt{g h}$",
               "gh_cos": r"Froude number $u/\sqrt{g h \cos\theta}$"}[convention]
    ax.set_xlabel(r"$h / h_{\rm stop}(\theta)$   (dimensionless)")
    ax.set_ylabel(fr_name)
    ax.set_xlim(left=0)
    ax.set_ylim(bottom=-0.05 * max(1e-9, np.nanmax(fr) if np.isfinite(fr).any() else 1.0))
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", loc="upper left", ncol=1 if len(colors) < 5 else 2)
    return fig


def h_stop_band(theta, fit, *, family, n_sigma=1.0):
    r"""``(h_stop, sigma)`` of a fitted family on angles ``theta`` (radians), delta method.

    ``sigma^2 = J C J^T`` with ``J = jax.jacfwd`` of :func:`granjax.incline.h_stop` with respect
    to the family's *free* parameters and ``C`` their block of the fit covariance (parameters
    held fixed, or not in the family, contribute nothing). ``fit``: anything
    :func:`granjax.plot.fit_parts` reads. Where h_stop is infinite (``tan theta <= mu_1``) both
    are returned as ``inf``/NaN. ``n_sigma`` scales sigma.
    """
    values, free, cov = fit_parts(fit)
    names = incline.FAMILY_PARAMETERS[family]
    base = {k: float(values[k]) for k in names}
    idx = [i for i, k in enumerate(free) if k in names]
    fnames = [free[i] for i in idx]
    th = jnp.asarray(as_1d(theta, "theta"))
    hs = np.asarray(incline.h_stop(th, family=family, **base))
    if not fnames:
        return hs, np.zeros_like(hs)

    def f(x):
        p = dict(base, **{k: x[j] for j, k in enumerate(fnames)})
        return incline.h_stop(th, family=family, **p)

    x0 = jnp.asarray([base[k] for k in fnames])
    jac = np.asarray(jax.jacfwd(f)(x0))
    c = cov[np.ix_(idx, idx)]
    var = np.einsum("ij,jk,ik->i", jac, c, jac)
    sd = n_sigma * np.sqrt(np.where(var >= 0, var, np.nan))
    sd = np.where(np.isfinite(hs), sd, np.nan)
    return hs, sd


def incline_h_stop(fit, *, family, theta_range=None, data=None, flowing=None, stopped=None,
                   n_sigma=1.0, label=None, length_unit="d", ax=None):
    r"""h_stop(theta) of a fitted family with its ``n_sigma`` band from the covariance.

    ``fit``: a fit result (its values must contain the family's parameters; see
    :func:`h_stop_band` for the band). ``theta_range``: ``(lo, hi)`` in radians (default: the
    span of the data given, widened a little, kept above the divergence at ``mu_1``).
    ``data``: ``(theta, h_stop[, h_stop_err])`` measured or derived points. ``flowing`` /
    ``stopped``: ``(theta, h)`` of runs that kept flowing (filled) or stopped (open): a
    consistent fit has the stopped runs below the curve. Returns the Figure.
    """
    values, _, _ = fit_parts(fit)
    names = incline.FAMILY_PARAMETERS[family]
    fig, ax = _one_ax(ax, "incline_h_stop")
    pts = [np.asarray(d[0], float) for d in (data, flowing, stopped) if d is not None]
    mu = float(values[names[0]])
    if theta_range is None:
        allt = np.concatenate(pts) if pts else np.array([math.atan(mu) + 0.02, math.atan(mu) + 0.2])
        span = np.ptp(allt) if allt.size > 1 else 0.05
        theta_range = (allt.min() - 0.15 * span, allt.max() + 0.15 * span)
    lo = max(theta_range[0], math.atan(mu) + 1e-4) if family != "power" or mu > 0 else theta_range[0]
    th = np.linspace(lo, theta_range[1], 300)
    hs, sd = h_stop_band(th, fit, family=family, n_sigma=n_sigma)
    deg = np.degrees(th)
    ok = np.isfinite(hs)
    lab = label or f"{family} family fit"
    ax.plot(deg[ok], hs[ok], "-", color="C1", lw=1.6, label=lab, zorder=2)
    band = ok & np.isfinite(sd)
    if band.any():
        ax.fill_between(deg[band], np.maximum(hs[band] - sd[band], 0), hs[band] + sd[band],
                        color="C1", alpha=0.25, lw=0, label=f"±{n_sigma:g}σ (covariance)")
    if data is not None:
        t, hd = np.asarray(data[0], float), np.asarray(data[1], float)
        e = np.asarray(data[2], float) if len(data) > 2 and data[2] is not None else None
        ax.errorbar(np.degrees(t), hd, yerr=e, fmt="s", ms=5, color="C0", capsize=2,
                    label="h_stop data", zorder=3)
    _plot_runs(ax, flowing, stopped)
    finite = hs[ok]
    top = [np.nanmax(np.asarray(d[1], float)) for d in (data, flowing, stopped) if d is not None]
    top = 1.5 * max(top) if top else (np.percentile(finite, 90) if finite.size else 1.0)
    ax.set_ylim(0, top)
    ax.set_xlim(deg[0], deg[-1])
    ax.set_xlabel("inclination θ (degrees)")
    ax.set_ylabel(unit_label(r"$h_{\rm stop}(\theta)$", length_unit))
    _tan_axis(ax)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", loc="upper right")
    return fig


def _plot_runs(ax, flowing, stopped):
    """Runs that kept flowing (filled) and runs that stopped (open), ``(theta, h)`` in radians."""
    if flowing is not None:
        ax.plot(np.degrees(np.asarray(flowing[0], float)), flowing[1], "o", ms=6, color="C2",
                label="run kept flowing", zorder=3)
    if stopped is not None:
        ax.plot(np.degrees(np.asarray(stopped[0], float)), stopped[1], "o", ms=6, mfc="none",
                mew=1.5, color="C3", label="run stopped", zorder=3)


def incline_hysteresis(*, stop, start, theta_range, flowing=None, stopped=None, length_unit="d",
                       ax=None):
    r"""The two branches of the hysteresis: h_stop(theta) < h_start(theta) (physics.md §2).

    ``stop`` / ``start``: ``{"family": name, **parameters}`` of each curve. Below h_stop no
    layer flows; above h_start every layer flows; in between (shaded) a flowing layer keeps
    flowing and a layer at rest stays at rest (``xi`` has two branches). ``flowing`` /
    ``stopped``: optional ``(theta, h)`` runs. ``theta_range`` in radians. Returns the Figure.
    """
    fig, ax = _one_ax(ax, "incline_hysteresis")
    mu = max(float(stop[incline.FAMILY_PARAMETERS[stop["family"]][0]]),
             float(start[incline.FAMILY_PARAMETERS[start["family"]][0]]))
    lo = max(theta_range[0], math.atan(mu) + 1e-4)
    th = np.linspace(lo, theta_range[1], 300)
    p_stop = {k: v for k, v in stop.items() if k != "family"}
    p_start = {k: v for k, v in start.items() if k != "family"}
    hs = np.asarray(incline.h_stop(jnp.asarray(th), family=stop["family"], **p_stop))
    hb = np.asarray(incline.h_start(jnp.asarray(th), family=start["family"], **p_start))
    deg = np.degrees(th)
    ok = np.isfinite(hs) & np.isfinite(hb)
    ax.plot(deg[ok], hs[ok], "-", color="C0", lw=1.6, label=r"$h_{\rm stop}$: a flowing layer stops below")
    ax.plot(deg[ok], hb[ok], "-", color="C3", lw=1.6, label=r"$h_{\rm start}$: a layer at rest starts above")
    ax.fill_between(deg[ok], hs[ok], hb[ok], color="0.6", alpha=0.25, lw=0,
                    label="bistable: flows only if already flowing")
    _plot_runs(ax, flowing, stopped)
    top = np.nanmax(hb[ok]) if ok.any() else 1.0
    pts = [np.nanmax(np.asarray(d[1], float)) for d in (flowing, stopped) if d is not None]
    ymax = 1.1 * max([top] + pts) if not pts else 1.25 * max(pts + [np.nanmin(hb[ok])])
    ax.set_ylim(0, ymax)
    ax.set_xlim(deg[0], deg[-1])
    ax.set_xlabel("inclination θ (degrees)")
    ax.set_ylabel(unit_label("layer thickness h", length_unit))
    _tan_axis(ax)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", loc="upper right")
    return fig
